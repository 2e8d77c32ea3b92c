"""Soft spectral bound ``W <- W * min(1, c / sigma_hat)`` on every conv and linear layer.

This is the edward2 semantics that the SHIFT reference code actually runs (``kumarmanas/SHIFT``;
the paper, Sec. III-B, says only that the extractor is spectral-normalised), written as a
projection rather than as ``torch.nn.utils.spectral_norm`` (which always divides by sigma and
differentiates through it):

* ``sigma_hat`` comes from power iteration with persistent vectors (``n_power_iterations`` per
  weight update; the reference does one per forward pass).
* If ``sigma_hat > c`` the weight *parameter itself* is rescaled in place, under ``no_grad``
  (projected gradient descent onto ``{W : ||W||_2 <= c}``). The state dict therefore holds
  the bounded weights, inference costs nothing, and the prior penalty of stage 2 acts on the
  weights the network really uses.
* Power iteration lags behind a changing weight, so ``sigma_hat`` slightly underestimates the
  true norm: with one iteration per step the exact norms of convs sit a few per cent above c
  (measured on resnet-micro: <= 8 %; <= 3 % with ``n_power_iterations=4``; linear layers are
  tight). This is the reference's (edward2's) approximation too; raise ``n_power_iterations``
  for a tighter bound at ``2 n`` single-image conv passes per layer and step.
* The projection runs in a forward pre-hook whenever the weight changed since its last
  projection (tracked by the tensor version counter, so an evaluation pass never touches the
  weights again), and, with :func:`register_projection_hook`, right after every optimiser
  step, so that ``||W||_2 <= c`` holds whenever the weights can be observed.

Which norm for a convolution (``conv_norm``):
    ``"operator"`` (default): the norm of the linear map the conv layer computes on its actual
    input size (zero padding, stride), estimated by power iteration with ``conv2d`` and its
    exact adjoint ``conv2d_input``; this is the quantity that bounds the layer's Lipschitz
    constant (Gouk et al. 2021, cited by the paper; edward2's SpectralNormalizationConv2D).
    The vectors are shaped like one input image and are created at the first forward pass
    (re-created if the input size changes).
    ``"kernel"``: the norm of the kernel reshaped to ``[C_out, C_in*k*k]`` (Miyato et al.;
    torch's spectral_norm). Cheaper, input-size-free, but it bounds the operator norm only up
    to a factor ``sqrt(k_h*k_w)``; offered for comparison.

BatchNorm (``batchnorm``), a deliberate choice:
    ``"plain"`` (default): BatchNorm is left unconstrained. This is what the reference ran
    (its "spectral-normalised BN" never executes: Keras picks the fused kernel for 4-D inputs),
    so the paper's numbers come from plain BN.
    ``"clamp"``: BN layers become :class:`LipschitzBatchNorm2d`, whose inference-time map
    ``x -> gamma (x - mu)/sqrt(var+eps) + beta`` has Lipschitz constant
    ``L = max_c |gamma_c|/sqrt(running_var_c+eps)``; gamma is scaled by ``min(1, c/L)``
    (the formula the reference intended; its ``(|gamma*var+eps|)^-0.05`` was wrong).

Checkpoints: the power-iteration vectors are non-persistent buffers (not in the state dict); a
resumed run must continue from the same vectors to be bit-identical, so the trainer saves
:func:`power_iteration_state` beside the weights and restores it with
:func:`load_power_iteration_state`.

API: :class:`SpectralNormConfig`, :func:`apply_spectral_norm`, :func:`project_`,
:func:`register_projection_hook`, :func:`spectral_norm_estimate`, :func:`bounded_layers`,
:func:`power_iteration_state`, :func:`load_power_iteration_state`.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn.functional as F
from torch import nn

__all__ = [
    "SpectralNormConfig",
    "LipschitzBatchNorm2d",
    "apply_spectral_norm",
    "project_",
    "register_projection_hook",
    "spectral_norm_estimate",
    "bounded_layers",
    "power_iteration_state",
    "load_power_iteration_state",
]

_WARMUP_ITERS = 20  # power iterations when the vectors are (re)created


@dataclass(frozen=True)
class SpectralNormConfig:
    """Settings of the soft spectral bound (paper: c = 2.65 in stage 2, 1.9375 in stage 1)."""

    bound: float = 2.65
    n_power_iterations: int = 1
    conv_norm: Literal["operator", "kernel"] = "operator"
    batchnorm: Literal["plain", "clamp"] = "plain"
    eps: float = 1e-12

    def __post_init__(self) -> None:
        if self.bound <= 0:
            raise ValueError(f"spectral bound must be > 0, got {self.bound}")
        if self.conv_norm not in ("operator", "kernel"):
            raise ValueError(f"conv_norm must be 'operator' or 'kernel', got {self.conv_norm!r}")
        if self.batchnorm not in ("plain", "clamp"):
            raise ValueError(f"batchnorm must be 'plain' or 'clamp', got {self.batchnorm!r}")


class LipschitzBatchNorm2d(nn.BatchNorm2d):
    """BatchNorm2d whose inference map has Lipschitz constant <= ``bound``.

    ``gamma_eff = gamma * min(1, bound / max_c(|gamma_c| / sqrt(running_var_c + eps)))``; the
    factor is computed from the running variance in both modes (in training the batch variance
    normalises, as in any BN), and gradients flow through gamma but not through the factor.
    """

    def __init__(self, num_features: int, bound: float, **kwargs):
        super().__init__(num_features, **kwargs)
        self.bound = float(bound)

    def lipschitz(self) -> torch.Tensor:
        return (self.weight.abs() / torch.sqrt(self.running_var + self.eps)).max()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            factor = torch.clamp(self.bound / self.lipschitz(), max=1.0)
        momentum = 0.0 if self.momentum is None else self.momentum
        if self.training and self.num_batches_tracked is not None:
            self.num_batches_tracked.add_(1)
        return F.batch_norm(
            x,
            self.running_mean,
            self.running_var,
            self.weight * factor,
            self.bias,
            self.training or not self.track_running_stats,
            momentum,
            self.eps,
        )


def _normalize(x: torch.Tensor, eps: float) -> torch.Tensor:
    return x / (x.norm() + eps)


class _Bound:
    """Forward pre-hook + projection state of one conv/linear layer (buffers live on the layer)."""

    def __init__(self, cfg: SpectralNormConfig):
        self.cfg = cfg

    # --- the linear operator A and its adjoint A^T for this layer --------------------------
    @staticmethod
    def _is_operator_conv(m: nn.Module, cfg: SpectralNormConfig) -> bool:
        return isinstance(m, nn.Conv2d) and cfg.conv_norm == "operator"

    @staticmethod
    def _mat(w: torch.Tensor) -> torch.Tensor:
        return w.reshape(w.shape[0], -1)

    def _apply(self, m: nn.Module, w: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        if self._is_operator_conv(m, self.cfg):
            return F.conv2d(v, w, None, m.stride, m.padding, m.dilation, m.groups)
        return self._mat(w) @ v

    def _adjoint(self, m: nn.Module, w: torch.Tensor, u: torch.Tensor, v_shape) -> torch.Tensor:
        if self._is_operator_conv(m, self.cfg):
            return torch.nn.grad.conv2d_input(v_shape, w, u, m.stride, m.padding, m.dilation, m.groups)
        return self._mat(w).t() @ u

    def init_vectors(self, m: nn.Module, w: torch.Tensor, input_shape, n_iter: int | None = None):
        """Fresh random (u, v) for weight ``w`` after ``n_iter`` power iterations (None if the
        operator norm is asked for and no input size is known yet)."""
        if self._is_operator_conv(m, self.cfg):
            if input_shape is None:
                return None
            v = torch.randn((1, *input_shape[1:]), dtype=w.dtype, device=w.device)
        else:
            v = torch.randn(self._mat(w).shape[1], dtype=w.dtype, device=w.device)
        v = _normalize(v, self.cfg.eps)
        u = _normalize(self._apply(m, w, v), self.cfg.eps)
        return self.iterate(m, w, u, v, _WARMUP_ITERS if n_iter is None else n_iter)

    def iterate(self, m: nn.Module, w: torch.Tensor, u: torch.Tensor, v: torch.Tensor, n: int):
        eps = self.cfg.eps
        for _ in range(n):
            v = _normalize(self._adjoint(m, w, u, v.shape), eps)
            u = _normalize(self._apply(m, w, v), eps)
        return u, v

    def sigma(self, m: nn.Module, w: torch.Tensor, u: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        return (u * self._apply(m, w, v)).sum()

    @torch.no_grad()
    def project(self, m: nn.Module, input_shape=None) -> None:
        """Power-iterate and rescale ``m.weight`` in place if it changed since the last call."""
        w = m.weight
        needs_init = m.sn_v.numel() == 0 or (
            self._is_operator_conv(m, self.cfg)
            and input_shape is not None
            and tuple(input_shape[1:]) != m._sn_input_shape
        )
        if needs_init:
            uv = self.init_vectors(m, w, input_shape)
            if uv is None:
                return
            m.sn_u, m.sn_v = uv
            m._sn_input_shape = None if input_shape is None else tuple(input_shape[1:])
        elif w._version == m._sn_version:
            return
        else:
            m.sn_u, m.sn_v = self.iterate(m, w, m.sn_u, m.sn_v, self.cfg.n_power_iterations)
        sigma = self.sigma(m, w, m.sn_u, m.sn_v)
        if sigma > self.cfg.bound:
            w.mul_(self.cfg.bound / sigma)
        m._sn_version = w._version

    def __call__(self, m: nn.Module, args: tuple) -> None:
        with torch.autocast(m.weight.device.type, enabled=False):  # power iteration in weight dtype
            self.project(m, args[0].shape if isinstance(m, nn.Conv2d) else None)


def _convert_batchnorm(module: nn.Module, bound: float) -> None:
    for name, child in module.named_children():
        if isinstance(child, nn.BatchNorm2d) and not isinstance(child, LipschitzBatchNorm2d):
            new = LipschitzBatchNorm2d(
                child.num_features, bound, eps=child.eps, momentum=child.momentum,
                affine=child.affine, track_running_stats=child.track_running_stats,
            ).to(device=child.weight.device, dtype=child.weight.dtype)
            new.load_state_dict(child.state_dict())
            setattr(module, name, new)
        else:
            _convert_batchnorm(child, bound)


def apply_spectral_norm(module: nn.Module, config: SpectralNormConfig | None = None) -> int:
    """Bound every ``nn.Conv2d`` and ``nn.Linear`` inside ``module``; returns how many.

    Adds non-persistent buffers ``sn_u``, ``sn_v`` (so state dicts are unchanged) and a forward
    pre-hook. With ``config.batchnorm == "clamp"`` BatchNorm2d layers are replaced in place.
    """
    cfg = config or SpectralNormConfig()
    if cfg.batchnorm == "clamp":
        _convert_batchnorm(module, cfg.bound)
    n = 0
    for m in module.modules():
        if isinstance(m, nn.Conv2d | nn.Linear) and not hasattr(m, "_sn_bound"):
            hook = _Bound(cfg)
            m.register_buffer("sn_u", torch.empty(0, dtype=m.weight.dtype, device=m.weight.device), persistent=False)
            m.register_buffer("sn_v", torch.empty(0, dtype=m.weight.dtype, device=m.weight.device), persistent=False)
            m._sn_version = -1
            m._sn_input_shape = None
            m._sn_bound = hook
            m.register_forward_pre_hook(hook)
            n += 1
    return n


def bounded_layers(module: nn.Module) -> Iterator[tuple[str, nn.Module]]:
    """``(name, layer)`` for every layer carrying a spectral bound."""
    for name, m in module.named_modules():
        if hasattr(m, "_sn_bound"):
            yield name, m


def power_iteration_state(module: nn.Module) -> dict[str, tuple[torch.Tensor, torch.Tensor, tuple | None]]:
    """``{layer name: (u, v, input shape)}`` of every bounded layer in ``module`` (copies): what a
    checkpoint needs beside the state dict to continue the power iteration exactly."""
    return {name: (m.sn_u.clone(), m.sn_v.clone(), m._sn_input_shape) for name, m in bounded_layers(module)}


def load_power_iteration_state(module: nn.Module, state: dict[str, tuple]) -> None:
    """Restore :func:`power_iteration_state` into the bounded layers of ``module`` (layers missing
    from ``state`` are left as they are). The loaded weights count as already projected."""
    for name, m in bounded_layers(module):
        if name in state:
            u, v, shape = state[name]
            m.sn_u, m.sn_v, m._sn_input_shape = u.to(m.weight.device), v.to(m.weight.device), shape
            m._sn_version = m.weight._version  # the loaded weights are already projected


@torch.no_grad()
def project_(module: nn.Module) -> None:
    """Project every bounded layer whose weight changed (call after an optimiser step)."""
    for _, m in bounded_layers(module):
        m._sn_bound.project(m, None if m._sn_input_shape is None else (1, *m._sn_input_shape))


def register_projection_hook(optimizer: torch.optim.Optimizer, module: nn.Module):
    """Run :func:`project_` after every ``optimizer.step()``; returns the removable handle."""
    return optimizer.register_step_post_hook(lambda opt, args, kwargs: project_(module))


@torch.no_grad()
def spectral_norm_estimate(layer: nn.Module, n_iter: int = 500, seed: int = 0) -> float:
    """A converged norm (float64, ``n_iter`` power iterations from fresh vectors) of a bounded
    layer, in the norm it is bounded in (operator norm on its last input size for convs in
    ``"operator"`` mode); for reports and tests. Leaves the layer and the global RNG untouched."""
    hook: _Bound = layer._sn_bound
    w = layer.weight.detach().double()
    shape = None if layer._sn_input_shape is None else (1, *layer._sn_input_shape)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        uv = hook.init_vectors(layer, w, shape, n_iter)
    if uv is None:
        raise ValueError("operator norm of a conv needs one forward pass first (input size unknown)")
    return float(hook.sigma(layer, w, *uv))
