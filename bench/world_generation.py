"""World generation throughput: scenes per second with 1 worker (baseline) and N workers.

Generates the first ``--scenes`` scenes of the ``small`` preset twice in the same run and
writes bench/results/world_generation.md with the speed-up ratio and the projection to the
``full`` preset (850 scenes). Also checks the two outputs are identical (worker-count
independence). ``python bench/world_generation.py [--scenes 24] [--workers 2]``.
"""

from __future__ import annotations

import argparse
import filecmp
import os
import platform
import tempfile
import time
from pathlib import Path

from pipeline.world.cities import LOCATIONS, build_map
from pipeline.world.generate import generate_world
from pipeline.world.presets import get_preset

BENCH = Path(__file__).resolve().parent


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--scenes", type=int, default=24)
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 2)
    args = ap.parse_args()
    for loc in LOCATIONS:  # maps are built once per process; keep them out of both timings
        build_map(loc)
    times, trees = {}, {}
    with tempfile.TemporaryDirectory() as tmp:
        for w in (1, args.workers):
            out = Path(tmp) / f"w{w}"
            t = time.perf_counter()
            generate_world(out, "small", seed=0, workers=w, scene_limit=args.scenes)
            times[w] = time.perf_counter() - t
            trees[w] = out
        same = all(
            filecmp.cmp(trees[1] / f, trees[args.workers] / f, shallow=False)
            for f in (
                "v1.0-trainval/sample_annotation.json",
                "maps/prediction/prediction_scenes.json",
                "shift_world/violations.json",
            )
        )
    n_full = len(get_preset("full").scenes)
    rate = args.scenes / times[args.workers]
    lines = [
        "## World generation (`bench/world_generation.py`)",
        "",
        f"Machine: {platform.machine()}, {os.cpu_count()} CPUs, Python {platform.python_version()}; "
        f"first {args.scenes} scenes of the `small` preset, maps prebuilt.",
        "",
        "| workers | seconds | scenes/s | speed-up vs 1 worker |",
        "| --- | --- | --- | --- |",
        f"| 1 (baseline) | {times[1]:.1f} | {args.scenes / times[1]:.2f} | 1.00 |",
        f"| {args.workers} | {times[args.workers]:.1f} | {rate:.2f} | {times[1] / times[args.workers]:.2f} |",
        "",
        f"Outputs identical across worker counts: {same}. Projection for `full` ({n_full} scenes) at "
        f"{args.workers} workers: {n_full / rate / 60:.1f} min (plus map building and the final writes).",
        "",
    ]
    (BENCH / "results").mkdir(exist_ok=True)
    (BENCH / "results" / "world_generation.md").write_text("\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
