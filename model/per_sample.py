"""The per-sample table of an evaluation (``eval/per_sample.parquet``): one row per test sample,
the columns of :data:`PER_SAMPLE_DOC`, whose means are the metrics (the input of the paired
statistics of ``model.stats`` / ``model.experiments``); :func:`city_summary` averages them over a
subset (``metrics.json``'s ``by_city``).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch

from model.metrics import NLL_EPS, sort_modes
from model.runtime import atomic_write

__all__ = ["PER_SAMPLE_DOC", "city_summary", "nll_conf", "per_sample_metrics", "read_per_sample", "write_per_sample"]

PER_SAMPLE_DOC = {
    "sample_idx": "row of samples.parquet",
    "scene": "scene name (the bootstrap resamples scenes)",
    "city": "boston | singapore",
    "velocity": "agent speed at the current sample (m/s, samples.parquet), NaN where unknown (state_nan_mask)",
    "gt_class": "index of the ground-truth anchor",
    "top1": "index of the most probable anchor",
    "minADE_1": "ADE of the top-1 anchor (m)", "minADE_5": "min ADE over the top-5 anchors (m)",
    "minFDE_1": "FDE of the top-1 anchor (m)", "minFDE_5": "min FDE over the top-5 anchors (m)",
    "MissRate_5@2m": "1 iff every top-5 anchor is >= 2 m from the future at some step",
    "NLL": "-log max(p_gt, 1e-7), after the post-hoc temperature (if any)",
    "NLL_raw": "the same before the temperature",
    "RNK": "1-based rank of the ground-truth anchor",
    "conf": "top-1 probability after the temperature (float32)", "conf_raw": "before it",
    "NLL_motionT": "NLL after one temperature per motion state (standstill / moving / unknown speed), "
                   "each fitted on its validation samples (eval.calibrate = temperature only)",
    "conf_motionT": "top-1 probability after that per-motion-state temperature",
    "correct": "1 iff top1 == gt_class",
    "epistemic": "head's epistemic uncertainty (GP variance; 0 for CoverNet)",
    "aleatoric": "head's aleatoric uncertainty (expected entropy)",
    "mutual_information": "total minus aleatoric entropy (heads that report it)",
    "ood": "sample from the city the model was not trained on",
    "viol_top1/<r>": "1 iff the top-1 anchor violates rule r ('all' = any rule)",
    "viol_top5/<r>": "share of the top-5 anchors violating r",
    "viol_mass/<r>": "probability mass on anchors violating r",
    "active/<r>": "1 iff some anchor of the sample violates r (the rule constrains it)",
}


def nll_conf(probs: torch.Tensor, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(NLL = -log max(p_y, 1e-7) in float64, top-1 confidence)`` of float32 ``probs [B, K]``;
    the confidence stays float32, as model.metrics.ECE bins it (in the confidence's own dtype)."""
    nll = -torch.log(probs.to(torch.float64).gather(1, y[:, None]).squeeze(1).clamp_min(NLL_EPS))
    return nll, probs.amax(1)


@torch.no_grad()
def per_sample_metrics(probs: torch.Tensor, anchors: torch.Tensor, future: torch.Tensor,
                       gt_class: torch.Tensor, rule_labels: torch.Tensor | None = None,
                       rule_names: list[str] | tuple[str, ...] = (), k: int = 5,
                       miss_tolerance: float = 2.0) -> dict[str, np.ndarray]:
    """Per-sample values whose means are `model.metrics.MetricSuite`'s metrics (same ranking,
    ties and float64 distances): probs [B, K], anchors [K, T, 2], future [B, T, 2], gt_class [B],
    rule_labels [B, R, K] bool (True = complies) for ``rule_names``; ``conf``/``correct`` feed the
    ECE. Returns numpy arrays of length B (see :data:`PER_SAMPLE_DOC`)."""
    probs = probs.detach().float()
    y = gt_class.long()
    nll, conf = nll_conf(probs, y)
    order = sort_modes(probs, k)  # [B, k]
    modes = anchors.to(probs.device, torch.float64)[order]  # [B, k, T, 2]
    d = torch.linalg.vector_norm(modes - future.to(torch.float64)[:, None], dim=-1)  # [B, k, T]
    ade, fde = d.mean(-1), d[..., -1]
    p64 = probs.to(torch.float64)
    p_y = probs.gather(1, y[:, None])
    idx = torch.arange(probs.shape[1], device=probs.device)[None]
    before = (probs > p_y) | ((probs == p_y) & (idx < y[:, None]))
    top1 = sort_modes(p64, 1).squeeze(1)
    out = {
        "gt_class": y, "top1": order[:, 0],
        "minADE_1": ade[:, 0], f"minADE_{k}": ade.amin(-1), "minFDE_1": fde[:, 0], f"minFDE_{k}": fde.amin(-1),
        f"MissRate_{k}@{miss_tolerance:g}m": (d.amax(-1) >= miss_tolerance).all(-1).to(torch.float64),
        "NLL": nll, "RNK": 1.0 + before.sum(1).to(torch.float64),
        "conf": conf, "correct": (top1 == y).to(torch.float64),
    }
    if rule_labels is not None and rule_labels.shape[1] > 0:
        comp = torch.cat([rule_labels, rule_labels.all(1, keepdim=True)], 1).bool()  # [B, R+1, K]
        viol = (~comp).to(torch.float64)
        v_top = viol.gather(2, order[:, None, :].expand(-1, viol.shape[1], -1))  # [B, R+1, k]
        mass = (viol * p64[:, None]).sum(2)
        active = (~comp).any(2).to(torch.float64)
        for j, name in enumerate([*rule_names, "all"]):
            out[f"viol_top1/{name}"] = v_top[:, j, 0]
            out[f"viol_top{k}/{name}"] = v_top[:, j].mean(1)
            out[f"viol_mass/{name}"] = mass[:, j]
            out[f"active/{name}"] = active[:, j]
    return {key: v.cpu().numpy() for key, v in out.items()}


def write_per_sample(path: Path, columns: dict[str, np.ndarray]) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pa.table({k: pa.array(v) for k, v in columns.items()})
    atomic_write(path, lambda f: pq.write_table(table, f))


def read_per_sample(path: Path) -> dict[str, np.ndarray]:
    """`eval/per_sample.parquet` (or a run directory) as {column: numpy array}."""
    import pyarrow.parquet as pq

    path = Path(path)
    if path.is_dir():
        path = path / "eval" / "per_sample.parquet"
    table = pq.read_table(path)
    return {name: table[name].to_numpy(zero_copy_only=False) for name in table.column_names}


def city_summary(cols: dict[str, np.ndarray], keep: np.ndarray | None = None) -> dict[str, float]:
    """Means of the per-sample table metrics (and the ECE) over the rows ``keep`` (default all)."""
    from model.stats import ece

    keep = np.ones(len(cols["NLL"]), dtype=bool) if keep is None else keep
    out: dict[str, float] = {"n_samples": int(keep.sum())}
    for key in ("minADE_1", "minADE_5", "minFDE_1", "NLL", "NLL_raw", "RNK", "viol_top1/all"):
        if key in cols:
            out[key] = float(np.mean(cols[key][keep])) if keep.any() else math.nan
    sub = {k: cols[k][keep] for k in ("conf", "conf_raw", "correct")}
    out["ECE"], out["ECE_raw"] = ece(sub, "conf"), ece(sub, "conf_raw")
    return out
