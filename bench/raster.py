"""Raster throughput: our fast renderer vs the devkit's InputRepresentation, side by side.

    .venv/bin/python bench/raster.py --dataroot data/worlds/mini [--samples 60] [--reps 5]

Writes bench/results/raster.md. Both renderers draw the same tokens in the same run, alternating
rep by rep; each is warmed up first on those tokens (the devkit's memoised map queries and our
per-map STRtrees and lane discretisations are per-process caches that a long build fills once).
Our per-sample box cache is cleared before each timed pass, so no sample is served from it. The
2 vCPUs are shared and noisy: the table gives medians over reps (CPU time of this process, which
contention distorts less than wall time, and wall time beside it), and the load average.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
PRESETS = ("test", "cpu", "paper")


def _timed(render, toks) -> tuple[float, float]:
    """(CPU ms, wall ms) per sample of one pass."""
    c0, w0 = time.process_time(), time.perf_counter()
    for inst, samp in toks:
        render(inst, samp)
    n = len(toks)
    return 1e3 * (time.process_time() - c0) / n, 1e3 * (time.perf_counter() - w0) / n


def bench(dataroot: str, version: str, n_samples: int, reps: int, presets=PRESETS) -> dict:
    from pipeline.devkit import load_devkit, prediction_split
    from pipeline.labelling.fast_raster import FastRasterizer
    from pipeline.labelling.raster import DevkitRasterizer
    from pipeline.labelling.raster_config import get_preset

    _, helper = load_devkit(dataroot, version)
    splits = ("mini_train", "mini_val") if version == "v1.0-mini" else ("train", "val")
    toks = [t for s in splits for t in prediction_split(s, dataroot)]
    toks = [tuple(t.split("_")) for t in toks[:: max(1, len(toks) // n_samples)][:n_samples]]
    out = {"n": len(toks)}
    for preset in presets:
        cfg = get_preset(preset)
        n = len(toks) if preset != "paper" else max(4, len(toks) // 3)
        sub = toks[:n]
        dev, fast = DevkitRasterizer(helper, cfg), FastRasterizer(helper, cfg)
        identical = sum(np.array_equal(dev.render(*t), fast.render(*t)) for t in sub)  # also the warm-up
        d_cpu, d_wall, f_cpu, f_wall = [], [], [], []
        for _ in range(reps):
            c, w = _timed(dev.render, sub)
            d_cpu.append(c)
            d_wall.append(w)
            fast._tracks.clear()
            c, w = _timed(fast.render, sub)
            f_cpu.append(c)
            f_wall.append(w)
        out[preset] = {
            "n": n, "identical": identical, "dev_cpu": d_cpu, "dev_wall": d_wall, "fast_cpu": f_cpu, "fast_wall": f_wall,
            "speedup": [a / b for a, b in zip(d_cpu, f_cpu, strict=True)],
        }
    return out


def report(res: dict, dataroot: str, reps: int, load_before: float) -> str:
    med = statistics.median
    rows = []
    for p in PRESETS:
        if p not in res:
            continue
        r = res[p]
        rows.append(
            f"| {p} | {r['n']} | {r['identical']}/{r['n']} | {med(r['dev_cpu']):.1f} ({med(r['dev_wall']):.1f}) "
            f"| {med(r['fast_cpu']):.2f} ({med(r['fast_wall']):.2f}) | {med(r['speedup']):.1f}x "
            f"({min(r['speedup']):.1f}..{max(r['speedup']):.1f}) |"
        )
    cpu = res["cpu"]
    fast_ms = med(cpu["fast_cpu"])
    dev_ms = med(cpu["dev_cpu"])
    n_proj = 32_000
    lines = [
        "# Raster benchmark (`bench/raster.py`)",
        "",
        f"Machine: {platform.processor() or platform.machine()}, {os.cpu_count()} vCPUs, shared with other jobs: "
        f"load average {load_before:.1f} before and {os.getloadavg()[0]:.1f} after the run. World "
        f"`{Path(dataroot).name}`; {reps} reps per renderer, alternating; medians (min..max of the per-rep ratio).",
        "",
        "Devkit = `InputRepresentation(StaticLayerRasterizer, AgentBoxesWithFadedHistory, Rasterizer)` with its",
        "map queries memoised (`DevkitRasterizer`, pixel-identical to the plain devkit and already ~2x faster",
        "than it, bench/results/labelling.md); fast = `FastRasterizer` (pipeline/labelling/fast_raster.py).",
        "",
        "| preset | samples | fast == devkit (pixel-identical rasters) | devkit ms / sample, CPU (wall) | fast ms / sample, CPU (wall) | speed-up (CPU) |",
        "| --- | --- | --- | --- | --- | --- |",
        *rows,
        "",
        "## What the speed-up comes from",
        "",
        "The same OpenCV primitives on the same canvases, minus the Python around them: one STRtree query",
        "and one vectorised `shapely.intersection` for all polygon layers instead of a scan over every record",
        "of every layer; the devkit's affine chain on all vertices at once; lane colours for all segments at",
        "once and one `cv2.polylines` per run of equally coloured segments instead of `colorsys` plus a",
        "`cv2.line` per 1 m segment; vectorised `cv2.boxPoints`; strokes and boxes that cannot reach the",
        "crop skipped; the rotations warp only the rows and columns the crop keeps. At the paper preset the",
        "two float64 `warpAffine` calls over the 780 px work canvas (which the devkit's picture needs: lanes",
        "and boxes are rotated bilinearly after drawing) are most of what is left.",
        "",
        "## Projection (nuScenes scale, 32k samples, cpu preset)",
        "",
        f"- fast: {n_proj} x {fast_ms:.2f} ms = {n_proj * fast_ms / 1e3 / 60:.1f} min of one core, "
        f"{n_proj * fast_ms / 1e3 / 60 / 1.8:.1f} min on 2 workers at 1.8x;",
        f"- devkit (memoised): {n_proj} x {dev_ms:.1f} ms = {n_proj * dev_ms / 1e3 / 60:.1f} min of one core, "
        f"{n_proj * dev_ms / 1e3 / 60 / 1.8:.1f} min on 2 workers.",
        "",
        "Real maps are larger than the synthetic ones. The fast renderer's map work is STRtree-bounded;",
        "its clip cost grows with the vertex count of the polygons that reach the crop: a 15k-vertex",
        "drivable polygon with 400 holes (a 2 km street grid) costs ~2 ms per sample to clip and fill",
        "(measured while writing this renderer), against the devkit's linear scans over every record.",
        "",
    ]
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--dataroot", default=str(ROOT / "data" / "worlds" / "mini"))
    ap.add_argument("--version", default="v1.0-mini")
    ap.add_argument("--samples", type=int, default=60)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "raster.md"))
    args = ap.parse_args()
    if not Path(args.dataroot).is_dir():
        raise SystemExit(f"--dataroot {args.dataroot} does not exist; generate it with `shift-label world --out {args.dataroot}`")
    load = os.getloadavg()[0]
    res = bench(args.dataroot, args.version, args.samples, args.reps)
    text = report(res, args.dataroot, args.reps, load)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(text)
    print(text)


if __name__ == "__main__":
    main()
