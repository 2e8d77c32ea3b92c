"""Figures: the reliability diagram and the qualitative bird's-eye view (paper Fig. 1 and 5).

matplotlib with the Agg backend (no display needed); every function writes one PNG atomically
and returns its path.

BEV geometry: the raster covers `meters_left`/`meters_right` across and `meters_behind`/
`meters_ahead` along the agent's heading (ARTIFACTS.md `raster`); the agent frame has x to the
right and y forward, so `imshow(extent=[-left, right, -behind, ahead])` draws the raster in metres
and trajectories are plotted without any pixel arithmetic.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from model.runtime import tmp_beside  # noqa: E402

__all__ = ["bev_figure", "reliability_diagram"]


def _save(fig, path: Path) -> Path:
    path = Path(path)
    tmp = tmp_beside(path, ".png")  # named before it exists, so an interrupt cannot orphan it
    try:
        fig.savefig(tmp, dpi=120, bbox_inches="tight")
        os.replace(tmp, path)
    finally:
        plt.close(fig)
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


def reliability_diagram(reliability: dict[str, np.ndarray], path: Path, title: str = "",
                        ece: float | None = None) -> Path:
    """Accuracy vs confidence per bin (bars) against the diagonal, bin counts below.

    `reliability` is `model.metrics.ECE.reliability()`: edges [n+1], count, confidence,
    accuracy [n] (NaN for empty bins).
    """
    edges, count = reliability["edges"], reliability["count"]
    acc, conf = reliability["accuracy"], reliability["confidence"]
    centers, width = (edges[:-1] + edges[1:]) / 2, np.diff(edges)
    fig, (ax, axc) = plt.subplots(2, 1, figsize=(4.2, 5.0), sharex=True,
                                  gridspec_kw={"height_ratios": [3, 1]})
    ok = count > 0
    a, c = np.nan_to_num(acc[ok]), np.nan_to_num(conf[ok])
    ax.bar(centers[ok], a, width=width[ok], edgecolor="k", color="#4c72b0", label="accuracy")
    # the gap |accuracy - confidence| of each bin, drawn between the two (above the diagonal
    # where the model is under-confident, below where it is over-confident)
    ax.bar(centers[ok], np.abs(a - c), bottom=np.minimum(a, c), width=width[ok], color="#d62728",
           alpha=0.35, edgecolor="#d62728", label="gap to confidence", zorder=3)
    ax.plot([0, 1], [0, 1], "k--", lw=1)
    ax.set_ylabel("accuracy of top-1 anchor")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.legend(loc="upper left", fontsize=8)
    head = title + (f"  (ECE {ece:.3f})" if ece is not None else "")
    ax.set_title(head.strip(), fontsize=9)
    axc.bar(centers, count, width=width, color="grey", edgecolor="k")
    axc.set_xlabel("confidence (max probability)")
    axc.set_ylabel("samples")
    return _save(fig, path)


def bev_figure(image: np.ndarray, raster: dict, anchors: np.ndarray, future: np.ndarray,
               posterior_probs: np.ndarray, path: Path, *, prior_probs: np.ndarray | None = None,
               epistemic: float | None = None, aleatoric: float | None = None, top: int = 5,
               title: str = "", max_epistemic: float | None = None) -> Path:
    """Raster, ground truth, top anchors of the posterior (and the prior), uncertainty shading.

    Args:
        image: [H, W, 3] uint8 raster of the sample.
        raster: the manifest's raster dict (meters_left/right/ahead/behind).
        anchors: [K, T, 2] agent-frame anchors.
        future: [T, 2] ground truth.
        posterior_probs, prior_probs: [K] class probabilities (prior: rule-compliance scores).
        epistemic, aleatoric: the sample's uncertainties, shown as a shaded frame (epistemic,
            scaled by `max_epistemic`) and in the legend.
    """
    left, right = raster.get("meters_left", 24), raster.get("meters_right", 24)
    ahead, behind = raster.get("meters_ahead", 39), raster.get("meters_behind", 9)
    fig, ax = plt.subplots(figsize=(4.6, 4.6 * (ahead + behind) / (left + right)))
    ax.imshow(image, extent=[-left, right, -behind, ahead], origin="upper")

    def draw(probs: np.ndarray, color: str, name: str, ls: str) -> None:
        order = np.argsort(-probs, kind="stable")[:top]
        pmax = probs[order[0]] if probs[order[0]] > 0 else 1.0
        for rank, k in enumerate(order):
            a = anchors[k]
            ax.plot(np.r_[0, a[:, 0]], np.r_[0, a[:, 1]], ls, color=color,
                    alpha=0.35 + 0.65 * float(probs[k] / pmax), lw=2.2 if rank == 0 else 1.3,
                    label=f"{name} top-{top}" if rank == 0 else None)

    if prior_probs is not None:
        draw(prior_probs, "#ffb000", "prior", "--")
    draw(posterior_probs, "#00c8ff", "posterior", "-")
    ax.plot(np.r_[0, future[:, 0]], np.r_[0, future[:, 1]], "-o", color="#ff3030", ms=2.5, lw=2,
            label="ground truth")
    ax.plot([0], [0], "s", color="k", ms=6)
    if epistemic is not None:
        level = float(np.clip(epistemic / max_epistemic, 0, 1)) if max_epistemic else 0.5
        for side in ax.spines.values():
            side.set_edgecolor(plt.cm.magma(level))
            side.set_linewidth(6)
    notes = []
    if epistemic is not None:
        notes.append(f"epistemic {epistemic:.3g}")
    if aleatoric is not None:
        notes.append(f"aleatoric {aleatoric:.3g}")
    ax.set_title((title + ("\n" if title and notes else "") + ", ".join(notes)).strip(), fontsize=8)
    ax.set_xlim(-left, right)
    ax.set_ylim(-behind, ahead)
    ax.set_xlabel("x (m, right)")
    ax.set_ylabel("y (m, forward)")
    ax.legend(loc="lower right", fontsize=7, framealpha=0.8)
    return _save(fig, path)


def choose_samples(n_total: int, n: int) -> Sequence[int]:
    """Evenly spread, deterministic sample positions for the qualitative figures."""
    if n <= 0 or n_total == 0:
        return []
    return sorted({int(i) for i in np.linspace(0, n_total - 1, min(n, n_total))})
