"""Cost of confinement: the same samples labelled by the 4 shipped rules in-process (the old way,
bench only) and in the confined executor (the build's way), in one run; nuScenes projection.

    python bench/confinement.py [--dataroot data/worlds/small] [--samples 60]

Writes bench/results/confinement.md. Per-sample costs are CPU time (this process plus the rule
processes), so they hold on a loaded machine better than wall time; the projection to 2 workers
uses the worker scaling measured by bench/labelling.py (bench/results/labelling.md).
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).parent))


def main() -> None:
    import labelling as lab

    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--dataroot", default=str(ROOT / "data" / "worlds" / "small"))
    ap.add_argument("--version", default="v1.0-trainval")
    ap.add_argument("--samples", type=int, default=60)
    ap.add_argument("--scaling", type=float, default=1.86, help="2-worker speed-up of the chunk stage (bench/labelling.py)")
    ap.add_argument("--raster-ms", type=float, default=4.73, help="fast cpu raster, ms/sample (bench/labelling.py)")
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "confinement.md"))
    args = ap.parse_args()
    lab.VERSION = args.version
    r = lab.bench_rules(args.dataroot, args.samples, 415)
    inproc = r["ctx_ms"] + r["rules_ms"]
    confined_rules = r["confined_parent_ms"] + r["confined_children_ms"]
    confined = r["ctx_lean_ms"] + confined_rules
    n = 32_000
    proj = lambda ms: (n * (ms + args.raster_ms) / 1e3 / args.scaling) / 60  # noqa: E731
    lines = [
        "# Confinement cost (`bench/confinement.py`)",
        "",
        f"Machine: {platform.machine()}, {os.cpu_count()} vCPUs, load average {os.getloadavg()[0]:.1f} at the end "
        f"(CPU times below; other jobs on the machine inflate them a little). World `{Path(args.dataroot).name}`, "
        f"K = {r['K']}, the same {r['n']} random samples both ways.",
        "",
        "| labelling | context ms | rules ms | total ms / sample (CPU) |",
        "| --- | --- | --- | --- |",
        f"| in-process (the pre-confinement way; bench only) | {r['ctx_ms']:.1f} | {r['rules_ms']:.1f} | {inproc:.1f} |",
        f"| confined, batches of {r['batch']} (the build's way) | {r['ctx_lean_ms']:.1f} (no paths/footprints) | "
        f"{confined_rules:.1f} (packing {r['confined_parent_ms']:.1f} + rule processes {r['confined_children_ms']:.1f}) | {confined:.1f} |",
        "",
        f"- Confined labels identical to the in-process ones on {r['confined_same']}/{r['n']} samples, every rule.",
        f"- Overhead: {confined / inproc:.2f}x for the whole labelling step; wall {r['confined_wall_ms']:.1f} ms / sample "
        "with the 4 rule processes of one worker running concurrently.",
        f"- nuScenes projection (32k samples x 4 rules x 415 anchors + cpu rasters {args.raster_ms:.2f} ms, 2 workers at "
        f"{args.scaling:.2f}x): confined **{proj(confined):.1f} min**, in-process {proj(inproc):.1f} min (target <= 10 min).",
        "",
    ]
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text("\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
