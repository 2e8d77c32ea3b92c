"""CoverNet anchor sets: greedy set cover over training futures, with epsilon found by bisection.

CoverNet (Phan-Minh et al., 2020, Sec. 3.3) builds a *fixed* trajectory set by greedy set cover:
every training future (12 points at 0.5 s spacing, agent frame, [12, 2]) is both a candidate and
an element to cover; candidate ``a`` covers element ``b`` when the max point-wise L2 distance
``max_t ||a_t - b_t||_2 <= epsilon``; repeatedly pick the candidate covering the most uncovered
elements until every element is covered. The official nuScenes sets use epsilon = 2/4/8 m
(2206/415/64 anchors). On another dataset a fixed epsilon gives an arbitrary count, so we bisect
epsilon until the greedy cover has exactly K anchors.

Scale. The pairwise max-distance matrix is [M, M]; with M = 8,000 that is 256 MB float32, so the
cover runs on a seeded random subsample of at most ``max_cover`` futures (the default 8,000 keeps
the whole nuScenes train split's shape: 32k futures are highly redundant at epsilon ~ 4 m).
``anchors.json`` reports the coverage radius actually achieved over *all* training futures.

Exactly K. The greedy count is not strictly monotone in epsilon and takes integer jumps, so an
epsilon with exactly K anchors may not exist. Tie-break (deterministic): take the smallest
bisected epsilon whose cover has <= K anchors (a valid epsilon-cover of every subsampled future)
and add the remaining anchors by farthest-point insertion (the future with the largest max-L2
distance to its nearest anchor), which only shrinks the covering radius.

Pinned standstill anchor (a deliberate addition to CoverNet's pure greedy cover, on by default,
``--no-standstill-anchor`` to turn off). Stopped agents are a large share of prediction samples
(41 % on the embedded world, queued at lights and stop lines; many in real traffic), yet the
greedy cover centres its anchor on some *creeping* future that merely lies within epsilon of
standing still. Such a class "crosses" the stop line its agent waits at, so every waiting
agent's ground-truth anchor violates the stop rules, and the model can never predict "stays".
We therefore pin the zero trajectory as anchor 0 and let the greedy cover choose the other
K - 1 (the futures it already covers count as covered). The cover criterion is unchanged.
"""

from __future__ import annotations

import hashlib
import json
import os
import pickle
from dataclasses import dataclass
from pathlib import Path

import numpy as np

#: Future horizon of an anchor: 12 points at 2 Hz, t = 0.5 s .. 6 s.
NUM_STEPS = 12


@dataclass(frozen=True)
class AnchorSet:
    """A fixed trajectory set.

    Attributes:
        anchors: float32 [K, 12, 2], agent frame (x right, y forward, metres).
        epsilon: the set-cover epsilon (metres) that produced the set (NaN when unknown).
        source: ``"set-cover"`` or ``"pkl:<file name>"``.
        n_train_futures: number of training futures the cover was computed from (0 for a pkl).
        coverage_all: max over all training futures of the max-L2 distance to the nearest anchor.
        n_cover_subsample: futures actually used by the greedy cover (<= n_train_futures).
    """

    anchors: np.ndarray
    epsilon: float
    source: str
    n_train_futures: int = 0
    coverage_all: float = float("nan")
    n_cover_subsample: int = 0

    @property
    def k(self) -> int:
        return int(self.anchors.shape[0])

    @property
    def sha256(self) -> str:
        return hashlib.sha256(np.ascontiguousarray(self.anchors, dtype=np.float32).tobytes()).hexdigest()

    def meta(self) -> dict:
        """anchors.json content; unknown floats (a pkl's epsilon/coverage) are null, not NaN."""

        def num(x: float) -> float | None:
            return None if x is None or np.isnan(x) else float(x)

        return {
            "epsilon": num(self.epsilon),
            "K": self.k,
            "source": self.source,
            "sha256": self.sha256,
            "n_train_futures": int(self.n_train_futures),
            "n_cover_subsample": int(self.n_cover_subsample),
            "coverage_all": num(self.coverage_all),
        }


def max_l2_distance(a: np.ndarray, b: np.ndarray, chunk: int = 1024) -> np.ndarray:
    """Pairwise max point-wise L2 distance, float32 [A, B], for a [A, T, 2] and b [B, T, 2].

    Loops over the T = 12 time steps (not over trajectories) with in-place [chunk, B] float32
    arithmetic, so memory stays O(chunk * B).
    """
    a = np.asarray(a, dtype=np.float32)
    b = np.asarray(b, dtype=np.float32)
    out = np.empty((a.shape[0], b.shape[0]), dtype=np.float32)
    bx, by = np.ascontiguousarray(b[:, :, 0].T), np.ascontiguousarray(b[:, :, 1].T)  # [T, B]
    for s in range(0, a.shape[0], chunk):
        ax, ay = a[s : s + chunk, :, 0], a[s : s + chunk, :, 1]  # [c, T]
        best = np.zeros((ax.shape[0], b.shape[0]), dtype=np.float32)
        dx = np.empty_like(best)
        dy = np.empty_like(best)
        for t in range(a.shape[1]):
            np.subtract(ax[:, t, None], bx[t][None, :], out=dx)
            np.subtract(ay[:, t, None], by[t][None, :], out=dy)
            np.multiply(dx, dx, out=dx)
            np.multiply(dy, dy, out=dy)
            np.add(dx, dy, out=dx)
            np.maximum(best, dx, out=best)
        np.sqrt(best, out=out[s : s + chunk])
    return out


def mean_l2_distance(futures: np.ndarray, anchors: np.ndarray, chunk: int = 2048) -> np.ndarray:
    """Mean point-wise L2 (ADE) between every future and every anchor, float32 [N, K].

    This is the devkit's ``mean_pointwise_l2_distance`` used by ``ConstantLatticeLoss``.
    """
    f = np.asarray(futures, dtype=np.float32)
    a = np.asarray(anchors, dtype=np.float32)
    out = np.empty((f.shape[0], a.shape[0]), dtype=np.float32)
    for s in range(0, f.shape[0], chunk):
        diff = f[s : s + chunk, None, :, :] - a[None, :, :, :]  # [c, K, T, 2]
        out[s : s + chunk] = np.sqrt(np.einsum("cktd,cktd->ckt", diff, diff)).mean(axis=2)
    return out


def closest_anchor(futures: np.ndarray, anchors: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ground-truth class and distance: argmin_k mean_t ||anchor_k,t - future_t||_2.

    Args:
        futures: [N, 12, 2] agent frame. anchors: [K, 12, 2].
    Returns:
        (gt_class int16 [N], gt_distance float32 [N]); ties go to the lowest index (np.argmin).
    """
    d = mean_l2_distance(futures, anchors)
    cls = d.argmin(axis=1)
    return cls.astype(np.int16), d[np.arange(len(cls)), cls].astype(np.float32)


def greedy_cover(covers: np.ndarray, initial: int = 0) -> list[int]:
    """Greedy set cover where every element is also a candidate.

    Args:
        covers: bool [M, M], ``covers[i, j]``: candidate i covers element j; must be symmetric
            (true for a distance threshold), which lets the update read contiguous rows.
        initial: the first ``initial`` candidates are chosen up front (pinned anchors).
    Returns:
        indices of the chosen candidates, in pick order. Ties go to the lowest index.

    Counts are updated incrementally (subtract the columns of the newly covered elements), so the
    whole cover costs O(M^2) rather than O(K M^2).
    """
    m = covers.shape[0]
    counts = covers.sum(axis=1, dtype=np.int64)
    uncovered = np.ones(m, dtype=bool)
    chosen: list[int] = []
    for c in range(initial):
        newly = covers[c] & uncovered
        uncovered &= ~newly
        counts -= covers[newly].sum(axis=0, dtype=np.int64)
        chosen.append(c)
    while uncovered.any():
        c = int(np.argmax(counts))
        newly = covers[c] & uncovered
        uncovered &= ~newly
        counts -= covers[newly].sum(axis=0, dtype=np.int64)
        chosen.append(c)
    return chosen


def _farthest_point_fill(dist: np.ndarray, chosen: list[int], k: int) -> list[int]:
    """Add anchors until there are k: each time the element farthest from its nearest anchor."""
    chosen = list(chosen)
    nearest = dist[chosen].min(axis=0) if chosen else np.full(dist.shape[0], np.inf, np.float32)
    while len(chosen) < k:
        c = int(np.argmax(nearest))
        chosen.append(c)
        nearest = np.minimum(nearest, dist[c])
    return chosen


def cover_exactly_k(
    futures: np.ndarray,
    k: int,
    *,
    max_cover: int = 8000,
    seed: int = 0,
    iters: int = 40,
    standstill: bool = True,
) -> AnchorSet:
    """Anchor set of exactly ``k`` trajectories from training futures [N, 12, 2].

    Bisection on epsilon over [0, max pairwise distance]; see the module docstring for the
    subsample, the exact-K tie-break and the pinned standstill anchor (``standstill``: anchor
    0 is the zero trajectory).

    Raises:
        ValueError: fewer than ``k`` distinct futures (no k-anchor set exists).
    """
    futures = np.asarray(futures, dtype=np.float32)
    if futures.ndim != 3 or futures.shape[1:] != (NUM_STEPS, 2):
        raise ValueError(f"futures must be [N, {NUM_STEPS}, 2], got {futures.shape}")
    n = futures.shape[0]
    # Deduplicate first: identical futures (parked/stopped agents) cover each other at any eps.
    uniq = np.unique(futures.reshape(n, -1), axis=0).reshape(-1, NUM_STEPS, 2)
    if uniq.shape[0] < k:
        raise ValueError(
            f"{k} anchors need at least {k} distinct training futures, but the train split has "
            f"{uniq.shape[0]}: pass a smaller --anchors-k or an official set with --anchors-pkl"
        )
    rng = np.random.default_rng(seed)
    if uniq.shape[0] > max_cover:
        sub = uniq[np.sort(rng.choice(uniq.shape[0], max_cover, replace=False))]
    else:
        sub = uniq
    n_sub, pinned = int(sub.shape[0]), 0
    if standstill:
        zero = np.zeros((1, NUM_STEPS, 2), np.float32)
        sub = np.concatenate([zero, sub[np.abs(sub).reshape(len(sub), -1).max(axis=1) > 0]])
        pinned = 1
    dist = max_l2_distance(sub, sub)
    lo, hi = 0.0, float(dist.max())
    best_le: tuple[float, list[int]] | None = None  # smallest eps seen with <= k anchors
    exact: tuple[float, list[int]] | None = None
    cache: dict[float, list[int]] = {}

    def run(eps: float) -> list[int]:
        if eps not in cache:
            cache[eps] = greedy_cover(dist <= eps, initial=pinned)
        return cache[eps]

    chosen = run(hi)
    best_le = (hi, chosen)
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        chosen = run(mid)
        if len(chosen) == k:
            exact = (mid, chosen)
            break
        if len(chosen) > k:
            lo = mid
        else:
            hi = mid
            best_le = (mid, chosen)
    if exact is not None:
        eps, idx = exact
    else:
        eps, idx = best_le
        idx = _farthest_point_fill(dist, idx, k)
    anchors = sub[np.asarray(idx)]
    coverage_all = float(_coverage(futures, anchors))
    return AnchorSet(
        anchors=anchors.astype(np.float32),
        epsilon=float(eps),
        source="set-cover",
        n_train_futures=n,
        coverage_all=coverage_all,
        n_cover_subsample=n_sub,
    )


def _coverage(futures: np.ndarray, anchors: np.ndarray, chunk: int = 4096) -> float:
    """max over futures of the max-L2 distance to the nearest anchor."""
    worst = 0.0
    for s in range(0, futures.shape[0], chunk):
        worst = max(worst, float(max_l2_distance(futures[s : s + chunk], anchors).min(axis=1).max()))
    return worst


def load_anchor_pkl(path: str | os.PathLike) -> AnchorSet:
    """Load an official CoverNet set (``epsilon_{2,4,8}.pkl``: a pickled list of 12x2 arrays).

    Only load pickles you trust (pickle executes code); the official files are plain lists.
    """
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            obj = pickle.load(fh)
    except Exception as exc:  # noqa: BLE001 - a file that is not such a pickle raises anything
        raise ValueError(f"--anchors-pkl {path} is not an anchor pickle ({type(exc).__name__}: "
                         f"{' '.join(str(exc).split())[:200]}): pass an official CoverNet epsilon_<m>.pkl "
                         "(a pickled list of 12x2 arrays)") from None
    try:
        arr = np.asarray(obj, dtype=np.float32)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"--anchors-pkl {path} does not hold an array of trajectories ({exc}); expected [K, 12, 2]") from None
    if arr.ndim != 3 or arr.shape[1:] != (NUM_STEPS, 2):
        raise ValueError(f"anchor pickle {path} holds shape {arr.shape}, expected [K, 12, 2]")
    # The official files are named epsilon_<eps>.pkl; the name is the only record of epsilon.
    tail = path.stem.split("_", 1)[1] if path.stem.startswith("epsilon_") else ""
    eps = float(tail) if tail.replace(".", "", 1).isdigit() else float("nan")
    return AnchorSet(anchors=arr, epsilon=eps, source=f"pkl:{path.name}")


def save_anchors(anchor_set: AnchorSet, out_dir: str | os.PathLike) -> None:
    """Write anchors.npy and anchors.json atomically (:mod:`pipeline.atomic`) into ``out_dir``."""
    from pipeline.atomic import atomic_target, atomic_write_bytes

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    with atomic_target(out_dir / "anchors.npy") as tmp, open(tmp, "wb") as fh:
        np.save(fh, np.ascontiguousarray(anchor_set.anchors, dtype=np.float32))
    atomic_write_bytes(out_dir / "anchors.json", json.dumps(anchor_set.meta(), indent=2).encode())


def read_anchors(out_dir: str | os.PathLike) -> AnchorSet:
    """Read anchors.npy + anchors.json written by :func:`save_anchors` (hash checked)."""
    out_dir = Path(out_dir)
    arr = np.load(out_dir / "anchors.npy")
    meta = json.loads((out_dir / "anchors.json").read_text())
    aset = AnchorSet(
        anchors=arr,
        epsilon=float("nan") if meta["epsilon"] is None else meta["epsilon"],
        source=meta["source"],
        n_train_futures=meta.get("n_train_futures", 0),
        coverage_all=float("nan") if meta.get("coverage_all") is None else meta["coverage_all"],
        n_cover_subsample=meta.get("n_cover_subsample", 0),
    )
    if aset.sha256 != meta["sha256"]:
        raise ValueError(f"{out_dir / 'anchors.npy'} does not match the sha256 in anchors.json")
    return aset
