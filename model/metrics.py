"""Streaming evaluation metrics for anchor classifiers (torch-uncertainty style update/compute).

Every metric is an object with `update(...)`, `compute() -> dict[str, float]` and `reset()`; its
state is a handful of running sums (or, for AUROC, the per-sample scores), so a whole test split is
evaluated batch by batch without keeping the [N, K] probability matrix.

Shapes: B batch, K anchors, T = 12 future steps, R rules.
- probs: [B, K] predictive class probabilities (rows sum to 1).
- trajectories: [K, T, 2] anchors shared by the batch (agent frame), or [B, K, T, 2] per sample.
- future: [B, T, 2] ground truth in the same frame as `trajectories`.
- gt_class: [B] index of the anchor closest to the future by mean point-wise L2 (ARTIFACTS.md).

Ranking follows the devkit (`rank_metric_over_top_k_modes`): modes sorted by descending
probability; ties are broken by the lower anchor index (a stable sort), which the devkit leaves to
numpy's unstable argsort. Distances are computed in float64 so that the values agree with
`nuscenes.eval.prediction.metrics` to float64 rounding (tests/model/test_devkit_parity.py).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch

__all__ = [
    "ECE",
    "MetricSuite",
    "MinADE",
    "MinFDE",
    "MissRate",
    "NLL",
    "NLL_EPS",
    "Rank",
    "RuleViolation",
    "UncertaintyStats",
    "sort_modes",
]

NLL_EPS = 1e-7  # probability floor, as the reference (Keras sparse CE on probabilities)


def sort_modes(probs: torch.Tensor, k: int | None = None) -> torch.Tensor:
    """Indices [B, k] of the k most probable anchors, descending, ties -> lower index first."""
    order = torch.argsort(probs, dim=-1, descending=True, stable=True)
    return order if k is None else order[:, :k]


def _gather_modes(trajectories: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """[K,T,2] or [B,K,T,2] trajectories, idx [B,k] -> [B,k,T,2] (float64)."""
    traj = trajectories.to(torch.float64)
    if traj.dim() == 3:
        return traj[idx]
    batch = torch.arange(idx.shape[0], device=idx.device)[:, None]
    return traj[batch, idx]


def _pointwise_dist(modes: torch.Tensor, future: torch.Tensor) -> torch.Tensor:
    """[B,k,T,2] modes, [B,T,2] future -> [B,k,T] L2 distances (float64)."""
    return torch.linalg.vector_norm(modes - future.to(torch.float64)[:, None], dim=-1)


class _Mean:
    """A running mean over samples; subclasses supply per-sample values."""

    name: str

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self._sum = 0.0
        self._n = 0

    def _add(self, values: torch.Tensor) -> None:
        self._sum += float(values.to(torch.float64).sum())
        self._n += int(values.numel())

    def compute(self) -> dict[str, float]:
        return {self.name: self._sum / self._n if self._n else math.nan}


class MinADE(_Mean):
    """minADE_k = min over the k most probable anchors of (1/T) Σ_t ‖a_t − y_t‖₂ (paper Sec. IV-B)."""

    def __init__(self, k: int) -> None:
        self.k = k
        self.name = f"minADE_{k}"
        super().__init__()

    def update(self, probs: torch.Tensor, trajectories: torch.Tensor, future: torch.Tensor) -> None:
        modes = _gather_modes(trajectories, sort_modes(probs, self.k))
        self._add(_pointwise_dist(modes, future).mean(-1).amin(-1))


class MinFDE(_Mean):
    """minFDE_k = min over the k most probable anchors of ‖a_T − y_T‖₂."""

    def __init__(self, k: int) -> None:
        self.k = k
        self.name = f"minFDE_{k}"
        super().__init__()

    def update(self, probs: torch.Tensor, trajectories: torch.Tensor, future: torch.Tensor) -> None:
        modes = _gather_modes(trajectories, sort_modes(probs, self.k))
        self._add(_pointwise_dist(modes[:, :, -1:], future[:, -1:]).squeeze(-1).amin(-1))


class MissRate(_Mean):
    """MissRate_k@tol: 1 iff every one of the top-k anchors has max_t ‖a_t − y_t‖₂ ≥ tol.

    The devkit's max-point-wise definition (`miss_max_distances`: a miss is `max >= tolerance`),
    not the final-point miss of Argoverse.
    """

    def __init__(self, k: int, tolerance: float = 2.0) -> None:
        self.k = k
        self.tolerance = tolerance
        self.name = f"MissRate_{k}@{tolerance:g}m"
        super().__init__()

    def update(self, probs: torch.Tensor, trajectories: torch.Tensor, future: torch.Tensor) -> None:
        modes = _gather_modes(trajectories, sort_modes(probs, self.k))
        miss = _pointwise_dist(modes, future).amax(-1) >= self.tolerance  # [B,k]
        self._add(miss.all(-1).to(torch.float64))


class NLL(_Mean):
    """NLL = −log max(p_{y*}, 1e-7), y* the ground-truth anchor (the early-stopping metric)."""

    name = "NLL"

    def update(self, probs: torch.Tensor, gt_class: torch.Tensor) -> None:
        p = probs.to(torch.float64).gather(1, gt_class.long()[:, None]).squeeze(1)
        self._add(-torch.log(p.clamp_min(NLL_EPS)))


class Rank(_Mean):
    """RNK: 1-based rank of the ground-truth anchor in the descending (stable) probability order.

    rank = 1 + #{k : p_k > p_y} + #{k < y : p_k = p_y}, i.e. its position in `sort_modes`.
    """

    name = "RNK"

    def update(self, probs: torch.Tensor, gt_class: torch.Tensor) -> None:
        y = gt_class.long()[:, None]
        p_y = probs.gather(1, y)
        idx = torch.arange(probs.shape[1], device=probs.device)[None]
        before = (probs > p_y) | ((probs == p_y) & (idx < y))
        self._add(1.0 + before.sum(1).to(torch.float64))


class ECE:
    """Expected calibration error of the top-1 prediction (Guo et al. 2017, "On calibration of
    modern neural networks", ICML, Sec. 2), ``n_bins`` = M = 15 equal-width bins.

    ECE = Σ_m (|B_m| / N) |acc(B_m) − conf(B_m)|, conf = max_k p_k, acc = 1[argmax = y*] (ties to
    the lower anchor index), empty bins skipped. Bin m (0-based) holds conf ∈ (m/M, (m+1)/M],
    right-closed: Guo et al.'s I_m, as in the authors' code (gpleiss/temperature_scaling
    ``_ECELoss``: ``conf > lower & conf <= upper``) and torchmetrics <= 0.10
    (``bucketize(conf, edges, right=False)``). The edges are the floating-point numbers nearest
    to m/M in the confidence's dtype (float32 or float64; m/M computed in float64, then rounded),
    and the confidence is compared in its own dtype, so a confidence that *is* an edge (0.2,
    0.6, 1/15 as written) goes to the lower bin for every edge; ``conf = 1.0`` to the last bin;
    ``conf = 0`` (impossible for a top-1 probability; the reference drops it) to the first;
    anything above 1 (rounding) to the last. The authors' float32 ``torch.linspace(0, 1, 16)``
    edges differ from m/M by one ulp at m = 3, 6, ..., 10, so their code puts e.g. a float32 0.6
    in bin 9 where this one (and the definition) says 8; no other confidence bins differently.
    Not the current torchmetrics (>= 0.11: ``right=True``, left-closed bins with p = 1 in an
    extra bin) nor robustness_metrics (floor binning, left-closed). The per-bin sums are
    accumulated in float64, so streaming updates and one big update agree.
    """

    def __init__(self, n_bins: int = 15) -> None:
        self.n_bins = n_bins
        self.reset()

    def reset(self) -> None:
        self.count = np.zeros(self.n_bins, dtype=np.int64)
        self.conf_sum = np.zeros(self.n_bins, dtype=np.float64)
        self.acc_sum = np.zeros(self.n_bins, dtype=np.float64)

    @staticmethod
    def bin_edges(n_bins: int, dtype: torch.dtype = torch.float64, device=None) -> torch.Tensor:
        """The M + 1 bin edges m/M, computed in float64 and rounded to ``dtype``."""
        return (torch.arange(n_bins + 1, dtype=torch.float64) / n_bins).to(device=device, dtype=dtype)

    @staticmethod
    def bin_index(conf: torch.Tensor, n_bins: int) -> torch.Tensor:
        """0-based bin of each confidence: m with e_m < conf <= e_{m+1} (in conf's dtype), clamped."""
        c = conf if conf.dtype in (torch.float32, torch.float64) else conf.float()
        edges = ECE.bin_edges(n_bins, c.dtype, c.device)
        return (torch.bucketize(c, edges, right=False) - 1).clamp(0, n_bins - 1)

    def update(self, probs: torch.Tensor, gt_class: torch.Tensor) -> None:
        acc = sort_modes(probs, 1).squeeze(1) == gt_class.long()
        self.update_top1(probs.amax(1), acc)

    def update_top1(self, conf: torch.Tensor, correct: torch.Tensor) -> None:
        """Add samples given their top-1 confidence ``conf [B]`` (binned in its own dtype) and
        correctness ``correct [B]`` (bool or 0/1)."""
        b = self.bin_index(conf, self.n_bins)
        self.count += torch.bincount(b, minlength=self.n_bins).cpu().numpy()
        self.conf_sum += torch.bincount(b, weights=conf.to(torch.float64), minlength=self.n_bins).cpu().numpy()
        self.acc_sum += torch.bincount(b, weights=correct.to(torch.float64), minlength=self.n_bins).cpu().numpy()

    def reliability(self) -> dict[str, np.ndarray]:
        """Per-bin count, mean confidence and accuracy (NaN where empty), for the diagram."""
        with np.errstate(invalid="ignore", divide="ignore"):
            return {
                "edges": np.linspace(0.0, 1.0, self.n_bins + 1),
                "count": self.count.copy(),
                "confidence": self.conf_sum / self.count,
                "accuracy": self.acc_sum / self.count,
            }

    def compute(self) -> dict[str, float]:
        n = self.count.sum()
        if n == 0:
            return {"ECE": math.nan}
        nz = self.count > 0
        gap = np.abs(self.acc_sum[nz] - self.conf_sum[nz]) / self.count[nz]
        return {"ECE": float((self.count[nz] / n * gap).sum())}


class RuleViolation:
    """Rule-violation rate of the prediction, per rule and for the AND of all rules ("all").

    For each rule r (compliance labels c[b, r, k]):
    - `viol_top1/<r>`: mean over samples of 1[top-1 anchor violates r];
    - `viol_top5/<r>`: mean over samples of the fraction of the top-5 anchors that violate r;
    - `viol_mass/<r>`: mean over samples of Σ_k p_k 1[anchor k violates r];
    - `active/<r>`: fraction of samples where r was active (inactive rules are all-compliant).
    """

    def __init__(self, rule_names: Sequence[str], k: int = 5) -> None:
        self.rule_names = list(rule_names)
        self.k = k
        self.reset()

    def reset(self) -> None:
        r = len(self.rule_names) + 1
        self._top1 = np.zeros(r)
        self._topk = np.zeros(r)
        self._mass = np.zeros(r)
        self._active = np.zeros(r)
        self._n = 0

    def update(self, probs: torch.Tensor, rule_labels: torch.Tensor) -> None:
        """rule_labels: [B, R, K] bool, True = anchor complies."""
        if rule_labels.shape[1] != len(self.rule_names):
            raise ValueError(
                f"rule_labels has {rule_labels.shape[1]} rules, expected {len(self.rule_names)}"
            )
        comp = torch.cat([rule_labels, rule_labels.all(1, keepdim=True)], 1).bool()  # [B,R+1,K]
        viol = (~comp).to(torch.float64)
        top = sort_modes(probs, self.k)  # [B,k]
        idx = top[:, None, :].expand(-1, viol.shape[1], -1)
        v_top = viol.gather(2, idx)  # [B,R+1,k]
        self._top1 += v_top[:, :, 0].sum(0).cpu().numpy()
        self._topk += v_top.mean(2).sum(0).cpu().numpy()
        self._mass += (viol * probs.to(torch.float64)[:, None]).sum(2).sum(0).cpu().numpy()
        self._active += (~comp).any(2).to(torch.float64).sum(0).cpu().numpy()
        self._n += probs.shape[0]

    def compute(self) -> dict[str, float]:
        out: dict[str, float] = {}
        n = self._n if self._n else math.nan
        for i, name in enumerate([*self.rule_names, "all"]):
            out[f"viol_top1/{name}"] = self._top1[i] / n
            out[f"viol_top{self.k}/{name}"] = self._topk[i] / n
            out[f"viol_mass/{name}"] = self._mass[i] / n
            out[f"active/{name}"] = self._active[i] / n
        return {k: float(v) for k, v in out.items()}


class UncertaintyStats:
    """Mean epistemic/aleatoric uncertainty and their AUROC for in- vs out-of-distribution.

    `ood` [B] bool marks samples from the city the model was *not* trained on; the AUROC is the
    probability that an OOD sample gets a higher uncertainty than an ID one (ties count ½), via
    sklearn's `roc_auc_score`. NaN when only one class is present (e.g. trained on both cities).
    """

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self._epi: list[np.ndarray] = []
        self._ale: list[np.ndarray] = []
        self._ood: list[np.ndarray] = []

    def update(self, epistemic: torch.Tensor, aleatoric: torch.Tensor, ood: torch.Tensor) -> None:
        self._epi.append(epistemic.detach().to(torch.float64).cpu().numpy().ravel())
        self._ale.append(aleatoric.detach().to(torch.float64).cpu().numpy().ravel())
        self._ood.append(ood.detach().cpu().numpy().astype(bool).ravel())

    def compute(self) -> dict[str, float]:
        if not self._epi:
            return {"epistemic": math.nan, "aleatoric": math.nan,
                    "auroc_epistemic": math.nan, "auroc_aleatoric": math.nan}
        from sklearn.metrics import roc_auc_score

        epi, ale, ood = (np.concatenate(x) for x in (self._epi, self._ale, self._ood))
        both = 0 < ood.sum() < ood.size
        return {
            "epistemic": float(epi.mean()),
            "aleatoric": float(ale.mean()),
            "auroc_epistemic": float(roc_auc_score(ood, epi)) if both else math.nan,
            "auroc_aleatoric": float(roc_auc_score(ood, ale)) if both else math.nan,
        }


class MetricSuite:
    """All metrics of the paper's tables plus rule violations, updated from one batch at a time."""

    def __init__(self, anchors: torch.Tensor, rule_names: Sequence[str] = (),
                 miss_tolerance: float = 2.0, ece_bins: int = 15) -> None:
        self.anchors = anchors  # [K, T, 2] agent frame
        self.traj_metrics = [MinADE(1), MinADE(5), MinFDE(1), MinFDE(5),
                             MissRate(1, miss_tolerance), MissRate(5, miss_tolerance)]
        self.nll, self.rank, self.ece = NLL(), Rank(), ECE(ece_bins)
        self.rules = RuleViolation(rule_names) if rule_names else None
        self.uncertainty = UncertaintyStats()

    def reset(self) -> None:
        for m in self._all():
            m.reset()

    def _all(self) -> list:
        ms = [*self.traj_metrics, self.nll, self.rank, self.ece, self.uncertainty]
        return ms + ([self.rules] if self.rules is not None else [])

    @torch.no_grad()
    def update(self, probs: torch.Tensor, future: torch.Tensor, gt_class: torch.Tensor,
               rule_labels: torch.Tensor | None = None, epistemic: torch.Tensor | None = None,
               aleatoric: torch.Tensor | None = None, ood: torch.Tensor | None = None) -> None:
        probs = probs.detach().float()
        anchors = self.anchors.to(probs.device)
        for m in self.traj_metrics:
            m.update(probs, anchors, future)
        self.nll.update(probs, gt_class)
        self.rank.update(probs, gt_class)
        self.ece.update(probs, gt_class)
        if self.rules is not None and rule_labels is not None and rule_labels.shape[1] > 0:
            self.rules.update(probs, rule_labels)
        if epistemic is not None and aleatoric is not None:
            if ood is None:
                ood = torch.zeros_like(epistemic, dtype=torch.bool)
            self.uncertainty.update(epistemic, aleatoric, ood)

    def compute(self) -> dict[str, float]:
        out: dict[str, float] = {}
        for m in self._all():
            out.update(m.compute())
        return out
