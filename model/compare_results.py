"""Two runs of one experiment side by side: how far the per-seed metrics moved, and which paired
differences against the reference changed from resolved to not (or back).

    python -m model.compare_results OLD_DIR NEW_DIR [--out FILE.md]

``OLD_DIR`` / ``NEW_DIR``: experiment directories written by ``shift-train experiment`` (each with
``results.json`` and ``stats.json``), e.g. the committed ``results/full`` of an earlier commit
(``git show REV:results/full/results.json``) and a re-run on another machine. Rows are matched
by slug and seeds by position; "resolved" is ``stats.json``'s flag of the table's ✓ (the seed t
interval and the scene bootstrap both exclude 0).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

METRICS = ("minADE_1", "minADE_5", "minFDE_1", "NLL", "ECE", "RNK", "viol_top1/all")


def _load(d: Path) -> tuple[dict[str, Any], dict[str, Any]]:
    return json.loads((d / "results.json").read_text()), json.loads((d / "stats.json").read_text())


def seed_shifts(old: dict[str, Any], new: dict[str, Any]) -> list[dict[str, Any]]:
    """Per row and metric: max and mean |new − old| over the paired seeds (and which seed had the
    max), and the change of the mean over seeds."""
    old_rows = {r["slug"]: r for r in old["rows"]}
    out = []
    for r in new["rows"]:
        o = old_rows.get(r["slug"])
        if o is None:
            continue
        n = min(len(o["per_seed"]), len(r["per_seed"]))
        for m in METRICS:
            a = np.array([s[m] for s in r["per_seed"][:n] if m in s], dtype=np.float64)
            b = np.array([s[m] for s in o["per_seed"][:n] if m in s], dtype=np.float64)
            if len(a) != n or len(b) != n or n == 0:
                continue
            d = np.abs(a - b)
            out.append({"row": r["label"], "metric": m, "max_abs": float(d.max()), "argmax_seed": int(new["seeds"][int(d.argmax())]),
                        "mean_abs": float(d.mean()), "mean_old": float(b.mean()), "mean_new": float(a.mean())})
    return out


def resolution_changes(old_stats: dict[str, Any], new_stats: dict[str, Any],
                       labels: dict[str, str]) -> list[dict[str, Any]]:
    """Every (row, metric) whose ✓ differs between the two runs: ``{row, metric, old, new,
    estimate_old, estimate_new}``."""
    out = []
    for slug, metrics in new_stats["rows"].items():
        for m, s in metrics.items():
            o = old_stats["rows"].get(slug, {}).get(m)
            if not isinstance(s, dict) or not isinstance(o, dict) or "resolved" not in s:
                continue
            if bool(o["resolved"]) != bool(s["resolved"]):
                out.append({"row": labels.get(slug, slug), "metric": m, "old": bool(o["resolved"]),
                            "new": bool(s["resolved"]), "estimate_old": o["seeds"]["estimate"],
                            "estimate_new": s["seeds"]["estimate"]})
    return out


def report(old_dir: Path, new_dir: Path, names: tuple[str, str] | None = None) -> str:
    old, old_stats = _load(old_dir)
    new, new_stats = _load(new_dir)
    labels = {r["slug"]: r["label"] for r in new["rows"]}
    old_name, new_name = names or (str(old_dir), str(new_dir))
    lines = [f"# {new_name} against {old_name}", "",
             f"Seeds {new['seeds']} (paired by position); dataset {old.get('dataset_id')} → {new.get('dataset_id')}.",
             "", "## Per-seed metrics: |new − old|", "",
             "| Model | metric | max |Δ| (seed) | mean |Δ| | mean old → new |", "|---|---|---|---|---|"]
    for s in seed_shifts(old, new):
        lines.append(f"| {s['row']} | {s['metric']} | {s['max_abs']:.3f} ({s['argmax_seed']}) | {s['mean_abs']:.3f} | "
                     f"{s['mean_old']:.3f} → {s['mean_new']:.3f} |")
    changes = resolution_changes(old_stats, new_stats, labels)
    lines += ["", f"## Paired differences against the reference whose ✓ changed ({len(changes)})", "",
              "| Model | metric | old | new | Δ estimate old → new |", "|---|---|---|---|---|"]
    for c in changes:
        lines.append(f"| {c['row']} | {c['metric']} | {'✓' if c['old'] else '–'} | {'✓' if c['new'] else '–'} | "
                     f"{c['estimate_old']:+.3f} → {c['estimate_new']:+.3f} |")
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("old", type=Path)
    ap.add_argument("new", type=Path)
    ap.add_argument("--out", type=Path, help="write the Markdown here (else print it)")
    ap.add_argument("--names", nargs=2, metavar=("OLD", "NEW"), help="what to call the two runs in the heading")
    args = ap.parse_args()
    text = report(args.old, args.new, tuple(args.names) if args.names else None)
    if args.out:
        from model.runtime import atomic_write_text

        atomic_write_text(args.out, text)
    else:
        print(text, end="")


if __name__ == "__main__":
    main()
