"""Output heads behind one interface (:class:`Head`), in one registry (:data:`HEADS`).

    from model.heads import build_head, HEADS
    head = build_head("hetsngp", in_dim=4096, num_classes=415, num_factors=10)
    out = head(h, task="multiclass")        # -> model.api.ModelOutput
    pred = head.predict(h, task="multiclass", seed=0)   # eval: -> model.heads.Prediction

Registered: ``"softmax"`` (CoverNet baseline), ``"sngp"`` (random-feature GP + Laplace),
``"hetsngp"`` (SNGP location + low-rank heteroscedastic noise; SHIFT's head). GP heads
accumulate their Laplace precision in every training-mode forward; call
``head.reset_precision()`` at the start of each epoch.
"""

from model.heads.base import HEADS, TASKS, Head, Task, build_head, register_head
from model.heads.gp import RandomFeatureGP
from model.heads.hetsngp import HetSNGPHead
from model.heads.predictive import Prediction, mc_noise
from model.heads.sngp import SNGPHead
from model.heads.softmax import SoftmaxHead

__all__ = [
    "HEADS", "TASKS", "Head", "Task", "build_head", "register_head",
    "RandomFeatureGP", "SoftmaxHead", "SNGPHead", "HetSNGPHead", "Prediction", "mc_noise",
]
