"""Informative priors between training stages (paper Sec. III-C, eq. 2-4; Sec. III-D).

A :class:`Prior` is what one stage leaves for the next: the GP output weights ``beta~ [K, D]``
(row c is the paper's ``theta~_gc``), the GP precision ``Sigma~^{-1} [D, D]`` accumulated in the
stage's selected (best) epoch (already including ``gamma * P`` of any earlier prior), the fixed
RFF ``W [D, m]`` and ``b [D]`` (``beta~`` only means something with the same random features),
the feature-extractor state dict ``theta~_NN`` (parameters and BN buffers), the whole head
state, the model config, the data hashes, and the chain of tasks that produced it.

On disk (``Prior.save(dir)``): ``prior.pt`` (``torch.save`` of the tensors, loaded with
``weights_only=True``) and ``prior.json`` (header: format version, config and its sha256, data
hashes, tasks, tensor sha256, shapes), written atomically, header last. ``Prior.load`` checks
the tensor hash, the config hash and, if given, the expected config/data hashes, and names the
mismatch and the fix.

:class:`PriorPenalty` is the regulariser added to the *per-sample* data loss:

    ``R(theta) = lambda_GP/(2N) sum_c (beta_c - beta~_c)^T Sigma~^{-1} (beta_c - beta~_c)``
    ``         + lambda_NN/(2N) ||theta_NN - theta~_NN||^2``

(``= lambda_GP/(2N) tr(Delta Sigma~^{-1} Delta^T)`` with ``Delta = beta - beta~``), N the
training-set size: eq. 2 and 4 divided by N, a quadratic (the reference's ``ModeRegularizer``
squares Delta elementwise first: quartic). Its gradient in beta is ``lambda_GP/N (beta - beta~)
Sigma~^{-1}``. No prior on the heteroscedastic parameters ``theta_u`` (paper).
``nn_scope="all"`` (default) binds every parameter of the feature extractor (the paper's
``theta_NN``), ``"weights"`` only the conv / linear kernels (what the reference regularised).

:func:`init_from_prior` prepares the next stage: copies the RFF (always), sets the posterior
precision start ``gamma_GP Sigma~^{-1}`` (eq. 3), and by default initialises theta_NN and the
head parameters the head maps to the prior (``Head.prior_modules``: beta and the GP LayerNorm)
from the prior mode (``init_weights=False``: from scratch, the reference's behaviour, as an
ablation). Chained priors: stage t uses ``init_from_prior(model, prior_{t-1})``
and ``PriorPenalty(prior_{t-1})``, then ``Prior.from_model(model, tasks=prior_{t-1}.tasks +
[task])``; the precision then holds ``gamma P_{t-1} + sum phi phi^T``.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import nn

from model.runtime import atomic_save, atomic_write_text, first_line

__all__ = ["Prior", "PriorError", "PriorPenalty", "init_from_prior", "config_sha256", "PRIOR_FORMAT_VERSION"]

PRIOR_FORMAT_VERSION = 1
HEADER_NAME, TENSORS_NAME = "prior.json", "prior.pt"


class PriorError(ValueError):
    """A prior that cannot be used: missing, corrupt, or made for another config/data."""


def _canonical(obj: Any) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), default=str)


def config_sha256(config: Mapping[str, Any]) -> str:
    """The full sha256 (64 hex) of the canonical JSON of a config dict: a prior header's
    ``config_hash`` (not ``model.config.config_hash``, 12 hex for cache keys)."""
    return hashlib.sha256(_canonical(config).encode()).hexdigest()


def _sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _gp(model: nn.Module):
    head = getattr(model, "head", None)
    return None if head is None else head.gp


@dataclass
class Prior:
    beta: torch.Tensor
    precision: torch.Tensor
    rff_weight: torch.Tensor
    rff_bias: torch.Tensor
    feature_extractor: dict[str, torch.Tensor]
    head_state: dict[str, torch.Tensor]
    config: dict[str, Any]
    data_hashes: dict[str, str] = field(default_factory=dict)
    tasks: list[str] = field(default_factory=list)
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def config_hash(self) -> str:
        """The header's ``config_hash``: :func:`config_sha256` of the model config."""
        return config_sha256(self.config)

    @classmethod
    def from_model(
        cls,
        model: nn.Module,
        *,
        tasks: list[str],
        data_hashes: Mapping[str, str] | None = None,
        config: Mapping[str, Any] | None = None,
        meta: Mapping[str, Any] | None = None,
    ) -> Prior:
        """Snapshot an ``AnchorClassifier`` with a GP head after a stage (its current precision:
        after ``fit``, the one accumulated over the stage's selected (best) epoch, from best.pt)."""
        gp = _gp(model)
        if gp is None:
            raise PriorError("a prior needs a GP head ('sngp' or 'hetsngp'); this model's head has no GP layer")
        if int(gp.n_accumulated) == 0:
            raise PriorError("the GP precision holds no data (reset and never updated): run one epoch in training mode, "
                             "or model.update_precision(...) over the training set, before saving a prior")

        def clone(sd):
            return {k: v.detach().cpu().clone() for k, v in sd.items()}

        return cls(
            beta=gp.beta.weight.detach().cpu().clone(),
            precision=gp.precision.detach().cpu().clone(),
            rff_weight=gp.rff_weight.detach().cpu().clone(),
            rff_bias=gp.rff_bias.detach().cpu().clone(),
            feature_extractor=clone(model.feature_extractor.state_dict()),
            head_state=clone(model.head.state_dict()),
            config=dict(config if config is not None else getattr(model, "config", {})),
            data_hashes=dict(data_hashes or {}),
            tasks=list(tasks),
            meta={**(meta or {}), "n_accumulated": int(gp.n_accumulated)},
        )

    # --- persistence ------------------------------------------------------------------------
    def save(self, directory: str | os.PathLike) -> Path:
        d = Path(directory)
        d.mkdir(parents=True, exist_ok=True)
        tensors = {
            "beta": self.beta, "precision": self.precision, "rff_weight": self.rff_weight, "rff_bias": self.rff_bias,
            "feature_extractor": self.feature_extractor, "head_state": self.head_state,
        }
        # temp file + fsync + rename: a failed write is one model.runtime.WriteError line, no partial file
        atomic_save(tensors, d / TENSORS_NAME)
        header = {
            "format_version": PRIOR_FORMAT_VERSION,
            "tasks": self.tasks,
            "config": self.config,
            "config_hash": self.config_hash,
            "data_hashes": self.data_hashes,
            "meta": self.meta,
            "tensors_file": TENSORS_NAME,
            "tensors_sha256": _sha256_file(d / TENSORS_NAME),
            "shapes": {"beta": list(self.beta.shape), "precision": list(self.precision.shape),
                       "rff_weight": list(self.rff_weight.shape)},
        }
        atomic_write_text(d / HEADER_NAME, json.dumps(header, indent=2, sort_keys=True, default=str))
        return d

    @classmethod
    def load(
        cls,
        directory: str | os.PathLike,
        *,
        expected_config_hash: str | None = None,
        expected_data_hashes: Mapping[str, str] | None = None,
    ) -> Prior:
        d = Path(directory)
        hp, tp = d / HEADER_NAME, d / TENSORS_NAME
        if not hp.is_file() or not tp.is_file():
            raise PriorError(f"no prior at {d}: expected {HEADER_NAME} and {TENSORS_NAME} (the stage that writes it "
                             "did not finish; re-run the prior stage)")
        try:
            header = json.loads(hp.read_text())
        except json.JSONDecodeError as e:
            raise PriorError(f"{hp} is not valid JSON ({e}); delete {d} and re-run the prior stage") from None
        if header.get("format_version") != PRIOR_FORMAT_VERSION:
            raise PriorError(f"{hp}: prior format {header.get('format_version')} != supported {PRIOR_FORMAT_VERSION}; "
                             "re-run the prior stage with this version")
        digest = _sha256_file(tp)
        if digest != header.get("tensors_sha256"):
            raise PriorError(f"{tp} does not match its header (sha256 {digest[:12]} != {str(header.get('tensors_sha256'))[:12]}): "
                             f"the file is corrupt or was replaced; delete {d} and re-run the prior stage")
        if config_sha256(header["config"]) != header.get("config_hash"):
            raise PriorError(f"{hp}: config hash does not match its config (edited by hand?); delete {d} and re-run "
                             "the prior stage")
        if expected_config_hash is not None and header["config_hash"] != expected_config_hash:
            raise PriorError(f"prior at {d} was made with config {header['config_hash'][:12]}, expected "
                             f"{expected_config_hash[:12]}: use the matching prior or re-run the prior stage")
        for key, want in (expected_data_hashes or {}).items():
            have = header.get("data_hashes", {}).get(key)
            if have != want:
                raise PriorError(f"prior at {d} was trained on data {key}={str(have)[:12]}, expected {want[:12]}: "
                                 "re-run the prior stage on this dataset")
        try:
            t = torch.load(tp, map_location="cpu", weights_only=True)
            missing = [k for k in ("beta", "precision", "rff_weight", "rff_bias", "feature_extractor", "head_state")
                       if k not in t]
        except Exception as e:  # noqa: BLE001 - any unreadable tensor file is the same problem
            raise PriorError(f"{tp} cannot be loaded ({type(e).__name__}: {first_line(e)}); delete {d} and re-run "
                             "the prior stage") from None
        if missing:
            raise PriorError(f"{tp} lacks the tensors {missing}; delete {d} and re-run the prior stage")
        return cls(
            beta=t["beta"], precision=t["precision"], rff_weight=t["rff_weight"], rff_bias=t["rff_bias"],
            feature_extractor=t["feature_extractor"], head_state=t["head_state"], config=header["config"],
            data_hashes=header.get("data_hashes", {}), tasks=header.get("tasks", []), meta=header.get("meta", {}),
        )


def _check_rff(gp, prior: Prior) -> None:
    if gp.rff_weight.shape != prior.rff_weight.shape or not torch.equal(gp.rff_weight.cpu(), prior.rff_weight) \
            or not torch.equal(gp.rff_bias.cpu(), prior.rff_bias):
        raise PriorError("the model's random Fourier features differ from the prior's: beta~ and Sigma~ are only "
                         "meaningful with the same W and b; call init_from_prior(model, prior) first")


@torch.no_grad()
def init_from_prior(
    model: nn.Module,
    prior: Prior,
    *,
    gamma_gp: float = 1.0,
    init_weights: bool = True,
    include_het: bool = False,
) -> None:
    """Prepare ``model`` for a stage regularised by ``prior``.

    Always: copy the RFF ``W, b``; start the posterior precision at ``gamma_gp * Sigma~^{-1}``.
    ``init_weights`` (default): load ``theta~_NN`` (feature extractor incl. BN statistics) and the
    head parameters the head maps to the prior (its ``prior_modules``: for the GP heads the GP
    layer's ``beta~`` and LayerNorm). ``include_het``: also its ``noise_modules`` (HetSNGP's
    heteroscedastic layers; off by default: they carry no prior and model the noise of another
    likelihood).
    """
    gp = _gp(model)
    if gp is not None:
        if gp.rff_weight.shape != prior.rff_weight.shape:
            raise PriorError(f"prior RFF shape {tuple(prior.rff_weight.shape)} != model {tuple(gp.rff_weight.shape)}: "
                             "same hidden_dim and num_features are required")
        gp.rff_weight.copy_(prior.rff_weight)
        gp.rff_bias.copy_(prior.rff_bias)
        gp.set_prior_precision(prior.precision, gamma_gp)
    if not init_weights:
        return
    model.feature_extractor.load_state_dict(prior.feature_extractor)
    if gp is None:
        return
    keep = model.head.prior_prefixes(include_noise=include_het)  # what the head maps to the prior
    own = model.head.state_dict()
    for k, v in prior.head_state.items():
        if k.startswith(keep):
            if k not in own or own[k].shape != v.shape:
                raise PriorError(f"prior head tensor {k} {tuple(v.shape)} does not fit the model's head")
            own[k].copy_(v)


class PriorPenalty(nn.Module):
    """``lambda_GP/(2N) tr(Delta Sigma~^{-1} Delta^T) + lambda_NN/(2N) ||theta_NN - theta~_NN||^2``.

    ``forward(model) -> scalar``; :meth:`terms` returns both parts. Prior tensors are buffers
    (``.to(device)`` moves them).
    """

    def __init__(self, prior: Prior, *, lambda_gp: float, lambda_nn: float, n_train: int, nn_scope: str = "all"):
        super().__init__()
        if n_train <= 0:
            raise ValueError(f"n_train must be the (positive) training-set size, got {n_train}")
        if nn_scope not in ("all", "weights"):
            raise ValueError(f"nn_scope must be 'all' or 'weights', got {nn_scope!r}")
        self.prior = prior
        self.lambda_gp, self.lambda_nn, self.n_train, self.nn_scope = float(lambda_gp), float(lambda_nn), int(n_train), nn_scope
        self.register_buffer("beta_prior", prior.beta.clone())
        self.register_buffer("precision_prior", prior.precision.clone())
        self._nn_keys: list[str] = []
        self._rff_ok: tuple[int, int] | None = None  # (id, version) of the RFF buffer last checked
        for i, (k, v) in enumerate(sorted(prior.feature_extractor.items())):
            self.register_buffer(f"nn_{i}", v.clone(), persistent=False)
            self._nn_keys.append(k)

    def _nn_term(self, model: nn.Module) -> torch.Tensor:
        params = dict(model.feature_extractor.named_parameters())
        total = None
        for i, k in enumerate(self._nn_keys):
            p = params.get(k)
            if p is None:
                continue  # a buffer (BN statistics): not a parameter, not penalised
            if self.nn_scope == "weights" and (not k.endswith("weight") or p.dim() < 2):
                continue  # the reference binds only conv/linear kernels
            ref = getattr(self, f"nn_{i}")
            if ref.shape != p.shape:
                raise PriorError(f"prior tensor {k} has shape {tuple(ref.shape)}, model {tuple(p.shape)}")
            sq = (p.float() - ref.float()).square().sum()
            total = sq if total is None else total + sq
        missing = [k for k in params if k not in set(self._nn_keys)]
        if missing:
            raise PriorError(f"feature-extractor parameters without a prior: {missing[:3]}...; the prior was made "
                             "for another architecture")
        return total if total is not None else next(iter(params.values())).new_zeros(())

    def _gp_term(self, model: nn.Module) -> torch.Tensor:
        gp = _gp(model)
        if gp is None:
            raise PriorError("lambda_gp > 0 needs a GP head ('sngp' or 'hetsngp')")
        key = (id(gp.rff_weight), gp.rff_weight._version)
        if self._rff_ok != key:  # checked once per RFF version, not every step
            _check_rff(gp, self.prior)
            self._rff_ok = key
        delta = gp.beta.weight.float() - self.beta_prior.float()  # [K, D]
        return ((delta @ self.precision_prior.float()) * delta).sum()

    def terms(self, model: nn.Module) -> dict[str, torch.Tensor]:
        ref = next(model.parameters())
        zero = ref.new_zeros((), dtype=torch.float32)
        scale = 0.5 / self.n_train
        # computed in float32 outside autocast: a quadratic form of a large precision in fp16 overflows
        with torch.autocast(ref.device.type, enabled=False):
            gp = scale * self.lambda_gp * self._gp_term(model) if self.lambda_gp else zero
            nn_ = scale * self.lambda_nn * self._nn_term(model) if self.lambda_nn else zero
        return {"gp": gp, "nn": nn_}

    def forward(self, model: nn.Module) -> torch.Tensor:
        t = self.terms(model)
        return t["gp"] + t["nn"]
