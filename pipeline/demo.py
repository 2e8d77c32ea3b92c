"""`make demo`: the main job on the embedded world, end to end.

world (`shift-label world --preset small`) -> summary read back through the devkit ->
rule labels and artifacts (`shift-label build`) -> label statistics (`shift-label stats`) ->
the paper's Table I protocol (`shift-train experiment full`: stage 1 rule priors, stage 2
posteriors, evaluation) -> the results table (data/demo/full/table.md).

Every step runs the same console script a user would type, so the demo exercises the shipped
commands. Steps whose outputs exist are reused (the world by its side file, the build and the
experiment by their own resume logic), so a re-run after an interruption continues.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

from rich.console import Console

ROOT = Path(__file__).resolve().parent.parent
BIN = Path(sys.executable).parent
console = Console(stderr=True)

PRESET = os.environ.get("SHIFT_DEMO_PRESET", "small")
SEEDS = os.environ.get("SHIFT_DEMO_SEEDS", "2")
JOBS = os.environ.get("SHIFT_DEMO_JOBS", "2")
WORLD = Path("data/worlds") / PRESET
DEMO_OUT = "data/demo"
VERSION = "v1.0-mini" if PRESET == "mini" else "v1.0-trainval"


def run(*args: str, capture: bool = False) -> str:
    console.print(f"[bold cyan]$ {' '.join(args)}[/]")
    t0 = time.perf_counter()
    proc = subprocess.run([str(BIN / args[0]), *args[1:]], cwd=ROOT, check=False, text=True,
                          stdout=subprocess.PIPE if capture else None)
    if proc.returncode != 0:
        console.print(f"[bold red]demo step failed ({args[0]} {args[1]}, exit {proc.returncode})[/]")
        raise SystemExit(proc.returncode)
    console.print(f"[dim]  {time.perf_counter() - t0:.1f} s[/]")
    return proc.stdout or ""


def main() -> None:
    t0 = time.perf_counter()
    os.chdir(ROOT)
    if (WORLD / "shift_world" / "world.json").exists():
        console.print(f"[green]world {WORLD} exists; reusing it[/] (delete it to regenerate)")
    else:
        run("shift-label", "world", "--preset", PRESET, "--out", str(WORLD), "--force")

    from pipeline.world.summary import format_summary, summarize_world

    print(format_summary(summarize_world(WORLD, VERSION)))

    dataset = run("shift-label", "build", "--dataroot", str(WORLD), "--version", VERSION,
                  "--out", "data/artifacts", "--raster", "cpu", capture=True).strip().splitlines()[-1]
    dataset = os.path.relpath(dataset)  # the run configs record it: relative to the checkout, portable
    run("shift-label", "stats", "--artifacts", dataset)
    # The experiment prints its Markdown table (also written to data/demo/full/table.md). The
    # committed tables under results/ come from `shift-train experiment all` with 5 seeds; the
    # demo's own output goes to data/demo/ so it never overwrites them.
    run("shift-train", "experiment", "full", "--artifacts", dataset, "--out", DEMO_OUT,
        "--seeds", SEEDS, "--jobs", JOBS, "--quiet")
    console.print(f"[bold green]demo finished in {(time.perf_counter() - t0) / 60:.1f} min[/]")


if __name__ == "__main__":
    main()
