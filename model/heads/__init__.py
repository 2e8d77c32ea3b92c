"""Output heads behind one interface (:class:`Head`), in one registry (:data:`HEADS`).

    from model.heads import build_head, HEADS
    head = build_head("hetsngp", in_dim=4096, num_classes=415, num_factors=10)
    out = head(h, task="multiclass")        # -> model.api.ModelOutput
    pred = head.predict(h, task="multiclass", seed=0)   # eval: -> model.heads.Prediction

Registered: ``"softmax"`` (CoverNet baseline), ``"sngp"`` (random-feature GP + Laplace),
``"hetsngp"`` (SNGP location + low-rank heteroscedastic noise; SHIFT's head). GP heads
accumulate their Laplace precision in every training-mode forward; call
``head.reset_precision()`` at the start of each epoch.

A head declares its ``model.*`` keys, what a stage-1 prior initialises in it and the models it
backs (``model.heads.base``). Adding one is its file (the class under
``@register_head(name, models=...)``) and, for a built-in head, its import below; the config,
the builders and the trainer then take it as they take these (tests/model/test_head_registry.py
registers one in the test file alone).
"""

from model.heads.base import HEADS, TASKS, Head, Task, build_head, register_head, unregister_head
from model.heads.gp import RandomFeatureGP
from model.heads.predictive import Prediction, mc_noise

# the import order is the registration order, and so the order of model.config.MODELS
# isort: off
from model.heads.softmax import SoftmaxHead
from model.heads.sngp import SNGPHead
from model.heads.hetsngp import HetSNGPHead
# isort: on

__all__ = [
    "HEADS", "TASKS", "Head", "Task", "build_head", "register_head", "unregister_head",
    "RandomFeatureGP", "SoftmaxHead", "SNGPHead", "HetSNGPHead", "Prediction", "mc_noise",
]
