"""Figures: the reliability diagram and the qualitative bird's-eye view (paper Fig. 1 and 5).

matplotlib with the Agg backend (no display needed); every function writes one PNG atomically
and returns its path (``draw_*`` build the same figure unsaved, for inspection).

BEV geometry: the raster covers `meters_left`/`meters_right` across and `meters_behind`/
`meters_ahead` along the agent's heading (ARTIFACTS.md `raster`); the agent frame has x to the
right and y forward, so `imshow(extent=[-left, right, -behind, ahead])` draws the raster in metres
and trajectories are plotted without any pixel arithmetic.

BEV marks (each named in the figure's legend): the raster dimmed towards white; the ground truth
as a thin black dashed line with hollow dots, drawn over the predictions (they show through); the posterior's top anchors in
blue (solid) and the stage-1 prior's top anchors (rule-compliance scores q, runs with a prior) in
orange (dashed), line width and opacity growing with the probability / score, each end labelled
with it; a red X at the end of a drawn anchor that violates a rule of the sample's labels; the
frame coloured by the sample's epistemic uncertainty (its percentile among the evaluated
samples, plasma colour map: dark = low, yellow = high). A side table lists the drawn anchors,
their probabilities and the rules they violate.

Which samples get a figure: :func:`choose_samples` (highest epistemic uncertainty, an active
rule, the largest prior-to-posterior change, random ones; deterministic for a seed).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.patheffects as pe  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402
from matplotlib.patches import Patch  # noqa: E402

from model.runtime import atomic_write  # noqa: E402

__all__ = ["REASONS", "Pick", "bev_figure", "choose_samples", "draw_bev", "draw_reliability",
           "legend_labels", "prior_change", "reliability_diagram", "reliability_title", "save_figure"]

POSTERIOR_COLOR, PRIOR_COLOR, GT_COLOR, VIOLATION_COLOR = "#0b3fd6", "#e66100", "k", "#d0001b"
FRAME_CMAP = "plasma"


def save_figure(fig, path: Path) -> Path:
    """Write ``fig`` to ``path`` (format from its suffix, PNG by default; 120 dpi, tight box)
    through :func:`model.runtime.atomic_write` (temp file, fsync, rename), close it, return
    ``path``."""
    path = Path(path)
    fmt = path.suffix[1:].lower() or "png"
    try:
        atomic_write(path, lambda f: fig.savefig(f, format=fmt, dpi=120, bbox_inches="tight"))
    finally:
        plt.close(fig)
    return path


def legend_labels(fig) -> list[str]:
    """The texts of every legend of ``fig`` (figure- and axes-level), in drawing order."""
    legends = list(fig.legends) + [ax.get_legend() for ax in fig.axes if ax.get_legend() is not None]
    return [t.get_text() for lg in legends for t in lg.get_texts()]


# ----------------------------------------------------------------------------- reliability

def reliability_title(title: str = "", *, n_bins: int, ece: float | None = None,
                      temperature: float | None = None) -> str:
    """Two lines: ``title`` and whether the probabilities are raw or after the validation-fitted
    temperature ``temperature`` (None = raw); then the ECE and the binning."""
    state = (f"after temperature scaling, T = {temperature:.2f} (fitted on val)" if temperature is not None
             else "raw (no temperature scaling)")
    head = f"{title}: {state}" if title else state.capitalize()
    tail = (f"ECE {ece:.3f}, " if ece is not None else "") + f"{n_bins} equal-width bins (Guo et al. 2017)"
    return f"{head}\n{tail}"


def draw_reliability(reliability: dict[str, np.ndarray], title: str = "", ece: float | None = None,
                     temperature: float | None = None):
    """The figure of :func:`reliability_diagram`, unsaved."""
    edges, count = reliability["edges"], reliability["count"]
    acc, conf = reliability["accuracy"], reliability["confidence"]
    centers, width = (edges[:-1] + edges[1:]) / 2, np.diff(edges)
    fig, (ax, axc) = plt.subplots(2, 1, figsize=(4.6, 5.2), sharex=True,
                                  gridspec_kw={"height_ratios": [3, 1]})
    ok = count > 0
    a, c = np.nan_to_num(acc[ok]), np.nan_to_num(conf[ok])
    ax.bar(centers[ok], a, width=width[ok], edgecolor="k", color="#4c72b0", label="accuracy")
    # the gap |accuracy - confidence| of each bin, drawn between the two (above the diagonal
    # where the model is under-confident, below where it is over-confident)
    ax.bar(centers[ok], np.abs(a - c), bottom=np.minimum(a, c), width=width[ok], color="none",
           edgecolor="#d62728", hatch="////", lw=0.8, label="gap to mean confidence", zorder=3)
    ax.plot([0, 1], [0, 1], "k--", lw=1, label="perfect calibration")
    ax.set_ylabel("accuracy of top-1 anchor")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.legend(loc="upper left", fontsize=8)
    ax.set_title(reliability_title(title, n_bins=len(edges) - 1, ece=ece, temperature=temperature), fontsize=8.5)
    axc.bar(centers, count, width=width, color="grey", edgecolor="k")
    axc.set_xlabel("confidence (top-1 probability)")
    axc.set_ylabel("samples")
    return fig


def reliability_diagram(reliability: dict[str, np.ndarray], path: Path, title: str = "",
                        ece: float | None = None, temperature: float | None = None) -> Path:
    """Accuracy vs confidence per bin (bars) against the diagonal, bin counts below; the title
    says whether the probabilities are raw (``temperature`` None) or after the post-hoc
    temperature, the ECE and the binning.

    `reliability` is `model.metrics.ECE.reliability()`: edges [n+1], count, confidence,
    accuracy [n] (NaN for empty bins).
    """
    return save_figure(draw_reliability(reliability, title, ece, temperature), path)


# ----------------------------------------------------------------------------- sample choice

#: Why a sample got a figure (the key is in the file name, the text in the title).
REASONS = {
    "epistemic": "highest epistemic uncertainty",
    "rule": "rule active (some anchor violates one)",
    "prior_change": "largest prior-to-posterior change",
    "random": "random",
}


@dataclass(frozen=True)
class Pick:
    """One chosen sample: its position in the evaluated dataset, the key of :data:`REASONS`,
    and a line for the title (rank and value)."""

    position: int
    reason: str
    detail: str


def prior_change(prior_scores: np.ndarray, posterior: np.ndarray) -> np.ndarray:
    """Total variation ½ Σ_k |q_k / Σq − p_k| between the prior's compliance scores q [B, K]
    (normalised to a distribution) and the posterior p [B, K]; [B], NaN where Σq = 0."""
    q = np.asarray(prior_scores, dtype=np.float64)
    s = q.sum(-1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        tv = 0.5 * np.abs(q / s - np.asarray(posterior, dtype=np.float64)).sum(-1)
    return np.where(s[..., 0] > 0, tv, np.nan)


def _ranked(score: np.ndarray | None, keep: np.ndarray | None = None) -> np.ndarray:
    """Positions by descending finite score (ties: lower position first), restricted to ``keep``."""
    if score is None:
        return np.zeros(0, dtype=np.int64)
    s = np.asarray(score, dtype=np.float64)
    ok = np.isfinite(s) if keep is None else (np.isfinite(s) & np.asarray(keep, dtype=bool))
    idx = np.flatnonzero(ok)
    return idx[np.argsort(-s[idx], kind="stable")]


def choose_samples(n: int, *, n_total: int | None = None, epistemic: np.ndarray | None = None,
                   rule_active: np.ndarray | None = None, rule_mass: np.ndarray | None = None,
                   prior_change: np.ndarray | None = None, seed: int = 0) -> list[Pick]:
    """At most ``n`` distinct samples for the qualitative figures, each with the reason it was
    chosen. The reasons take turns, in this order, until ``n`` are chosen (or every sample is):

    1. ``epistemic``: the highest epistemic uncertainty (skipped when it is constant, e.g. 0 for
       CoverNet);
    2. ``rule``: a sample where a rule is active (``rule_active``: some anchor violates a rule),
       the one where the posterior puts the most mass on violating anchors (``rule_mass``) first;
    3. ``prior_change``: the largest total variation between the prior's normalised compliance
       scores and the posterior (:func:`prior_change`; runs with a prior);
    4. ``random``: uniformly at random from the rest, from ``np.random.default_rng(seed)``.

    A reason with no (further) candidates drops out; a sample is never chosen twice. The result
    is a function of the arrays and the seed (ties: the lower position first).
    """
    given = [a for a in (epistemic, rule_active, rule_mass, prior_change) if a is not None]
    total = int(n_total if n_total is not None else (len(given[0]) if given else 0))
    if n <= 0 or total <= 0:
        return []
    rng = np.random.default_rng(seed)
    order: list[tuple[str, np.ndarray, np.ndarray | None]] = []
    if epistemic is not None:
        e = np.asarray(epistemic, dtype=np.float64)
        fin = e[np.isfinite(e)]
        if fin.size and fin.max() > fin.min():
            order.append(("epistemic", _ranked(e), e))
    if rule_active is not None:
        act = np.asarray(rule_active).astype(bool)
        if rule_mass is not None:
            mass = np.asarray(rule_mass, dtype=np.float64)
            ranked = _ranked(np.nan_to_num(mass, nan=-1.0), act)
        else:
            mass, perm = None, rng.permutation(total)
            ranked = perm[act[perm]]
        order.append(("rule", ranked, mass))
    if prior_change is not None:
        tv = np.asarray(prior_change, dtype=np.float64)
        order.append(("prior_change", _ranked(tv), tv))
    order.append(("random", np.random.default_rng(seed).permutation(total), None))

    target = min(int(n), total)
    picks: list[Pick] = []
    used: set[int] = set()
    cursor = {name: 0 for name, _, _ in order}
    rank = {name: 0 for name, _, _ in order}
    while len(picks) < target:
        progressed = False
        for name, ranked, value in order:
            if len(picks) >= target:
                break
            while cursor[name] < len(ranked) and int(ranked[cursor[name]]) in used:
                cursor[name] += 1
            if cursor[name] >= len(ranked):
                continue
            pos = int(ranked[cursor[name]])
            cursor[name] += 1
            rank[name] += 1
            used.add(pos)
            picks.append(Pick(pos, name, _detail(name, rank[name], None if value is None else value[pos])))
            progressed = True
        if not progressed:
            break
    return picks


def _detail(reason: str, rank: int, value: float | None) -> str:
    text = REASONS[reason] + (f" (#{rank})" if reason != "random" else " (seeded)")
    if value is None or not np.isfinite(value):
        return text
    unit = {"epistemic": "epistemic {:.3g}", "rule": "posterior mass on violators {:.2f}",
            "prior_change": "total variation {:.2f}"}[reason]
    return f"{text}: {unit.format(float(value))}"


# ----------------------------------------------------------------------------- BEV

def _dim(image: np.ndarray, keep: float = 0.42) -> np.ndarray:
    """The raster half desaturated and blended towards white (``keep`` of its contrast)."""
    img = np.asarray(image, dtype=np.float64)
    img = img / 255.0 if img.max() > 1.0 else img
    gray = img.mean(-1, keepdims=True)
    img = 0.5 * img + 0.5 * gray
    return 1.0 - keep * (1.0 - img)


def _violations(rule_labels: np.ndarray | None, rule_names: Sequence[str], K: int) -> list[list[str]] | None:
    """Per anchor, the names of the rules it violates; None without rule labels."""
    if rule_labels is None:
        return None
    lab = np.asarray(rule_labels).astype(bool).reshape(-1, K)
    if lab.shape[0] == 0:
        return None
    names = list(rule_names) + [f"rule {j}" for j in range(len(rule_names), lab.shape[0])]
    return [[names[j] for j in np.flatnonzero(~lab[:, k])] for k in range(K)]


def draw_bev(image: np.ndarray, raster: dict, anchors: np.ndarray, future: np.ndarray,
             posterior_probs: np.ndarray, *, prior_probs: np.ndarray | None = None,
             rule_labels: np.ndarray | None = None, rule_names: Sequence[str] = (),
             epistemic: float | None = None, aleatoric: float | None = None,
             epistemic_quantile: float | None = None, max_epistemic: float | None = None,
             top: int = 5, title: str = "", reason: str = ""):
    """The figure of :func:`bev_figure`, unsaved."""
    left, right = raster.get("meters_left", 24), raster.get("meters_right", 24)
    ahead, behind = raster.get("meters_ahead", 39), raster.get("meters_behind", 9)
    anchors = np.asarray(anchors, dtype=np.float64)
    K = anchors.shape[0]
    # geometry in inches: the BEV box keeps the raster's aspect, the side panel holds legend + table
    height = 5.0
    width = height * (left + right) / (ahead + behind)
    ml, mb, mt, gap, sw = 0.6, 0.5, 0.62, 0.25, 4.4
    fw, fh = ml + width + gap + sw, mb + height + mt
    fig = plt.figure(figsize=(fw, fh))
    ax = fig.add_axes((ml / fw, mb / fh, width / fw, height / fh))
    side = fig.add_axes(((ml + width + gap) / fw, mb / fh, sw / fw, height / fh))
    side.axis("off")
    ax.imshow(_dim(image), extent=[-left, right, -behind, ahead], origin="upper", zorder=0)
    ax.set_xlim(-left, right)
    ax.set_ylim(-behind, ahead)
    viol = _violations(rule_labels, rule_names, K)
    halo = [pe.withStroke(linewidth=2.2, foreground="white")]
    handles: list = []
    placed: list[np.ndarray] = []  # display positions of the probability labels, to stack clashes

    def label_at(xy: np.ndarray, text: str, color: str, offset: tuple[float, float], z: float) -> None:
        """A small label near ``xy``, moved along its offset's side until it clears the others."""
        scale = fig.dpi / 72.0
        base = ax.transData.transform(xy)
        dx, dy = offset
        for _ in range(12):
            here = base + np.array([dx, dy]) * scale
            if all(abs(here[0] - p[0]) > 24 * scale or abs(here[1] - p[1]) > 7.5 * scale for p in placed):
                break
            dy += 7.5 if offset[1] >= 0 else -7.5
        placed.append(here)
        moved = dy != offset[1]  # stacked away from its end: a thin leader line back to it
        ax.annotate(text, xy, xytext=(dx, dy), textcoords="offset points", fontsize=6.5, color=color,
                    ha="left" if dx >= 0 else "right", va="center", zorder=z, path_effects=halo,
                    annotation_clip=True,
                    arrowprops={"arrowstyle": "-", "color": color, "lw": 0.5, "alpha": 0.7,
                                "shrinkA": 0, "shrinkB": 1} if moved else None)

    def end(k: int) -> np.ndarray:
        return anchors[k, -1]

    def draw(probs: np.ndarray, color: str, ls: str, z: float, offset: tuple[int, int]) -> list[int]:
        order = list(np.argsort(-np.asarray(probs, dtype=np.float64), kind="stable")[:top])
        pmax = float(probs[order[0]]) if probs[order[0]] > 0 else 1.0
        for k in order:
            w = float(np.clip(probs[k] / pmax, 0, 1))
            a = anchors[k]
            ax.plot(np.r_[0, a[:, 0]], np.r_[0, a[:, 1]], ls, color=color, alpha=0.45 + 0.55 * w,
                    lw=0.9 + 2.6 * w, zorder=z, solid_capstyle="round")
            label_at(end(k), f"{probs[k]:.2f}", color, offset, z + 3)
        return order

    # the ground truth on top, thin and dashed with hollow dots: a prediction under it shows through
    ax.plot(np.r_[0, future[:, 0]], np.r_[0, future[:, 1]], "--", color=GT_COLOR, lw=1.3, zorder=6.5,
            marker="o", ms=3.4, mfc="white", mec=GT_COLOR, mew=0.9, dashes=(3, 2.2))
    handles.append((Line2D([], [], ls="--", color=GT_COLOR, marker="o", mfc="white", ms=3.4, lw=1.3),
                    "ground truth (future, drawn on top)"))
    post_order = draw(np.asarray(posterior_probs), POSTERIOR_COLOR, "-", 5, (4, 5))
    handles.append((Line2D([], [], color=POSTERIOR_COLOR, lw=2.6),
                    f"posterior top-{top}: width, opacity, label = probability"))
    prior_order: list[int] = []
    if prior_probs is not None:
        prior_order = draw(np.asarray(prior_probs), PRIOR_COLOR, "--", 4, (-4, -5))
        handles.append((Line2D([], [], color=PRIOR_COLOR, lw=2.2, ls="--"),
                        f"prior top-{top}: width, opacity, label = rule-compliance score q"))
    if viol is not None:
        bad = sorted({k for k in (*post_order, *prior_order) if viol[k]})
        if bad:
            pts = np.array([end(k) for k in bad])
            ax.scatter(pts[:, 0], pts[:, 1], marker="X", s=58, color=VIOLATION_COLOR, edgecolor="white",
                       linewidth=0.8, zorder=7)
        handles.append((Line2D([], [], ls="none", marker="X", ms=7.5, color=VIOLATION_COLOR, mec="white"),
                        "drawn anchor violates a rule (labels)" + ("" if bad else ": none here")))
    ax.plot([0], [0], marker=(3, 0, 0), color="k", ms=9, zorder=8, ls="none", mec="white")
    handles.append((Line2D([], [], ls="none", marker=(3, 0, 0), color="k", ms=8, mec="white"),
                    "agent now (heading up)"))
    if epistemic is not None and (epistemic_quantile is not None or max_epistemic):
        if epistemic_quantile is not None:
            level, what = float(np.clip(epistemic_quantile, 0, 1)), f"{100 * epistemic_quantile:.0f}th percentile"
        else:
            level, what = float(np.clip(epistemic / max_epistemic, 0, 1)), f"{100 * epistemic / max_epistemic:.0f}% of the max"
        color = plt.get_cmap(FRAME_CMAP)(level)
        for s in ax.spines.values():
            s.set_edgecolor(color)
            s.set_linewidth(6)
        handles.append((Patch(facecolor="none", edgecolor=color, lw=3),
                        f"frame colour: epistemic uncertainty,\n{what} of evaluated samples "
                        "(dark = low, yellow = high)"))
    ax.set_xlabel("x (m, right of heading)")
    ax.set_ylabel("y (m, ahead)")

    notes = []
    if epistemic is not None:
        notes.append(f"epistemic {epistemic:.3g}")
    if aleatoric is not None:
        notes.append(f"aleatoric {aleatoric:.3g}")
    lines = [t for t in (title, f"chosen: {reason}" if reason else "", ", ".join(notes)) if t]
    fig.text(ml / fw, 1 - 0.06 / fh, "\n".join(lines), fontsize=8.5, ha="left", va="top")

    side.legend([h for h, _ in handles], [lab for _, lab in handles], loc="upper left", fontsize=7,
                frameon=False, bbox_to_anchor=(0.0, 1.0), borderaxespad=0.0, handlelength=2.4)
    side.text(0.0, 0.47, _table(np.asarray(posterior_probs), None if prior_probs is None else np.asarray(prior_probs),
                               post_order, prior_order, viol, K),
              family="monospace", fontsize=6.6, va="top", ha="left", transform=side.transAxes)
    return fig


def _table(post: np.ndarray, prior: np.ndarray | None, post_order: list[int], prior_order: list[int],
           viol: list[list[str]] | None, K: int) -> str:
    def rules(k: int) -> str:
        if viol is None:
            return ""
        return ("X " + ",".join(viol[k]))[:30] if viol[k] else "ok"

    rows = ["posterior top anchors:", "  anchor      p" + ("    q" if prior is not None else "") +
            ("  rules" if viol is not None else "")]
    for k in post_order:
        rows.append(f"  #{k:<6d} {post[k]:6.3f}" + (f" {prior[k]:4.2f}" if prior is not None else "") +
                    (f"  {rules(k)}" if viol is not None else ""))
    if prior is not None:
        rows += ["prior top anchors (rule compliance q):", "  anchor      q      p" + ("  rules" if viol is not None else "")]
        for k in prior_order:
            rows.append(f"  #{k:<6d} {prior[k]:6.3f} {post[k]:6.3f}" + (f"  {rules(k)}" if viol is not None else ""))
    if viol is None:
        rows.append("no rule labels for this sample")
    else:
        bad = np.array([bool(v) for v in viol])
        rows.append(f"{int(bad.sum())} of {K} anchors violate a rule;")
        rows.append(f"posterior mass on them {float(post[bad].sum()):.3f}")
    return "\n".join(rows)


def bev_figure(image: np.ndarray, raster: dict, anchors: np.ndarray, future: np.ndarray,
               posterior_probs: np.ndarray, path: Path, *, prior_probs: np.ndarray | None = None,
               rule_labels: np.ndarray | None = None, rule_names: Sequence[str] = (),
               epistemic: float | None = None, aleatoric: float | None = None,
               epistemic_quantile: float | None = None, max_epistemic: float | None = None,
               top: int = 5, title: str = "", reason: str = "") -> Path:
    """Dimmed raster, ground truth, top anchors of the posterior (and the prior) with their
    probabilities, rule violations and the epistemic frame, with a legend of every mark.

    Args:
        image: [H, W, 3] uint8 raster of the sample.
        raster: the manifest's raster dict (meters_left/right/ahead/behind).
        anchors: [K, T, 2] agent-frame anchors.
        future: [T, 2] ground truth.
        posterior_probs, prior_probs: [K] class probabilities (prior: rule-compliance scores).
        rule_labels: [R, K] bool compliance (True = complies) of ``rule_names``; drawn anchors
            that violate one are marked.
        epistemic, aleatoric: the sample's uncertainties (title); the frame is coloured by
            ``epistemic_quantile`` (its percentile among the evaluated samples, in [0, 1]), else
            by ``epistemic / max_epistemic``; no frame without either (e.g. a constant epistemic).
        reason: why the sample was chosen (:func:`choose_samples`), shown under the title.
    """
    return save_figure(draw_bev(image, raster, anchors, future, posterior_probs, prior_probs=prior_probs,
                                rule_labels=rule_labels, rule_names=rule_names, epistemic=epistemic,
                                aleatoric=aleatoric, epistemic_quantile=epistemic_quantile,
                                max_epistemic=max_epistemic, top=top, title=title, reason=reason), path)
