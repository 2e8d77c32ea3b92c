"""Run every benchmark script in bench/ and assemble bench/RESULTS.md from bench/results/*.md.

Each benchmark writes its own section to bench/results/<name>.md (ratios against a baseline
measured in the same run); this script only concatenates them, so a single benchmark can be
re-run on its own (`python bench/<name>.py`) and the summary rebuilt with `--assemble-only`.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

BENCH = Path(__file__).resolve().parent
SCRIPTS = ["world_generation.py", "labelling.py", "confinement.py", "raster.py", "latency.py", "red_light_inference.py"]


def assemble() -> Path:
    parts = sorted((BENCH / "results").glob("*.md"))
    body = ["# Benchmark results", "",
            "Assembled by `bench/run_all.py` from `bench/results/*.md`; every number below was",
            "produced by the script named in its section, on the machine it names.", ""]
    for p in parts:
        body += [p.read_text().rstrip(), ""]
    out = BENCH / "RESULTS.md"
    out.write_text("\n".join(body))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--assemble-only", action="store_true")
    args = ap.parse_args()
    if not args.assemble_only:
        for s in SCRIPTS:
            if (BENCH / s).exists():
                subprocess.run([sys.executable, str(BENCH / s)], check=True)
    print(assemble())


if __name__ == "__main__":
    main()
