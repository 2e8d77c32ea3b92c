"""Adding a head is one file plus a registration: the head below is defined in this file alone
(one class, one ``register_head`` call, nothing else in the repository edited) and is
configured (its own ``model.*`` key, default and range), built, trained through both stages
(one of its models uses a rule prior), initialised from the prior by its own mapping, and
evaluated end to end on the tiny artifacts."""

import json
import math

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from model.api import ModelOutput
from model.config import ConfigError, ConfigKey, load_config
from model.heads.base import GP_KEYS, GPHead, binary_entropy, check_task, entropy, map_probs
from model.heads.gp import RandomFeatureGP
from model.heads.predictive import Prediction

from .training.helpers import TINY


class OffsetGPHead(GPHead):
    """GP logits plus a linear offset of the features: ``logits = (mu + gain * offset(h)) / T``."""

    config_keys = {**GP_KEYS, "offset_gain": ConfigKey(0.5, arg="gain", check=lambda v: v >= 0, want=">= 0")}
    prior_modules = (*GPHead.prior_modules, "offset")  # a prior initialises the offset too

    def __init__(self, in_dim: int, num_classes: int, *, gain: float = 1.0, temperature: float = 1.0, **gp_kwargs):
        super().__init__()
        self.in_dim, self.num_classes, self.gain, self.temperature = in_dim, num_classes, gain, temperature
        self.gp_layer = RandomFeatureGP(in_dim, num_classes, **gp_kwargs)
        self.offset = nn.Linear(in_dim, num_classes)

    def forward(self, h: torch.Tensor, task: str = "multiclass") -> ModelOutput:
        check_task(task)
        phi, mu = self.gp_layer(h)
        logits = mu + self.gain * self.offset(h)
        if self.training:
            self.gp_layer.update_precision(phi.detach(), map_probs(logits.detach(), task), task)
            var = torch.zeros_like(logits[:, 0])
        else:
            var = self.gp_layer.variance(phi)
        logits = logits / self.temperature
        if task == "multiclass":
            log_p = F.log_softmax(logits, -1)
            return ModelOutput(logits, log_p.exp(), var, entropy(log_p))
        ale = binary_entropy(F.logsigmoid(logits), F.logsigmoid(-logits)).mean(-1)
        return ModelOutput(logits, torch.sigmoid(logits), var, ale)

    def predict(self, h: torch.Tensor, *, task: str = "multiclass", num_samples=None, seed=None, **_) -> Prediction:
        out = self.forward(h, task)
        zeros = torch.zeros_like(out.aleatoric)
        return Prediction(probs=out.probs, logits=out.logits, mean_logits=out.logits, total=out.aleatoric,
                          aleatoric=out.aleatoric, mutual_information=zeros, epistemic=out.epistemic,
                          gp_variance=out.epistemic, task=task, estimator="exact",
                          seed=seed if isinstance(seed, int) else None)


@pytest.fixture(scope="module")
def offset_head():
    from model.heads import register_head, unregister_head

    register_head("offset-gp", models={"offset": {"uses_prior": False, "label": "Offset GP"},
                                       "offset-rules": {"uses_prior": True, "label": "Offset GP (with rules)"}}
                  )(OffsetGPHead)
    yield OffsetGPHead
    unregister_head("offset-gp")  # the registry is global: later tests see the built-in heads only


def _cfg(art, *extra):
    return load_config("cpu-small", [*TINY, f"data.artifacts={art}", *extra])


def test_the_config_takes_the_heads_key_default_and_range(offset_head, tiny_artifacts):
    from model.builders import build_model
    from model.config import MODELS
    from model.train import check_ranges

    assert MODELS["offset-rules"].head == "offset-gp" and MODELS["offset-rules"].uses_prior
    cfg = _cfg(tiny_artifacts, "model.name=offset")
    assert cfg.model.offset_gain == 0.5 and cfg.to_dict()["model"]["offset_gain"] == 0.5  # flat, the head's default
    cfg = _cfg(tiny_artifacts, "model.name=offset", "model.offset_gain=0.25")
    head = build_model(cfg, 6).head
    assert isinstance(head, OffsetGPHead) and head.gain == 0.25 and head.gp_layer.num_features == cfg.model.rff_dim
    with pytest.raises(ConfigError, match=r"model.offset_gain must be >= 0, got -1.0"):
        check_ranges(_cfg(tiny_artifacts, "model.name=offset", "model.offset_gain=-1"))
    with pytest.raises(ConfigError, match="expected float"):
        _cfg(tiny_artifacts, "model.offset_gain=yes")


def test_a_registered_head_trains_through_both_stages_and_evaluates(offset_head, tiny_artifacts, tmp_path):
    from model.builders import build_model
    from model.evaluate import evaluate_run, read_per_sample
    from model.priors import Prior, init_from_prior
    from model.train import load_trained, run_full

    cfg = _cfg(tiny_artifacts, "model.name=offset-rules", "model.offset_gain=0.25")
    res, prior_dir = run_full(cfg, tmp_path / "run")
    assert prior_dir is not None and math.isfinite(res.best_value)
    assert json.loads((tmp_path / "run" / "config.json").read_text())["model"]["offset_gain"] == 0.25

    # the head's own prior mapping: its offset comes from the prior, as the GP output weights do
    prior = Prior.load(prior_dir)
    fresh = build_model(cfg, 6)
    init_from_prior(fresh, prior)
    for key in ("offset.weight", "offset.bias", "gp_layer.beta.weight"):
        assert torch.equal(fresh.head.state_dict()[key], prior.head_state[key])

    model = load_trained(cfg, tmp_path / "run", torch.device("cpu"), 6)
    assert isinstance(model.head, OffsetGPHead) and model.head.gain == 0.25
    metrics = evaluate_run(tmp_path / "run")
    assert math.isfinite(metrics["NLL"]) and metrics["n_samples"] > 0
    cols = read_per_sample(tmp_path / "run" / "eval" / "per_sample.parquet")
    assert len(cols["NLL"]) == metrics["n_samples"]
    assert (cols["epistemic"] > 0).all()  # the GP variance of its Laplace posterior
