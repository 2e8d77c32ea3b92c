"""How well does the red-light rule's signal inference recover the world's hidden phases?

For every sample of a generated world and every TRAFFIC_LIGHT stop line of its map, compare
``pipeline.rulekit.signals.infer_red_lights`` (from the sample's annotated vehicles only) with the
hidden phase in ``<dataroot>/shift_world/signal_phases.json`` of the line's traffic light(s)
(``stop_line.traffic_light_tokens``; red when any of them is red). Reports precision and recall of
"inferred red" against "hidden red", also restricted to *observable* approach-samples (a vehicle
is annotated within ``OBS_REACH_M`` of the line on its approach, or inside its junction), and by
evidence kind. Writes ``bench/results/red_light_inference.md``.

    .venv/bin/python bench/red_light_inference.py --dataroot data/worlds/mini --version v1.0-mini
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import shapely

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pipeline.atomic import atomic_write_bytes  # noqa: E402
from pipeline.rulekit import geometry as geo  # noqa: E402
from pipeline.rulekit import signals  # noqa: E402

OBS_REACH_M = 30.0


def _ratio(a: int, b: int) -> str:
    return f"{a / b:.3f}" if b else "n/a"


class Counts:
    def __init__(self) -> None:
        self.tp = self.fp = self.fn = self.tn = 0
        self.amber_as_red = self.amber = 0

    def add(self, inferred: bool, hidden: str) -> None:
        red = hidden == "red"
        if hidden == "amber":
            self.amber += 1
            self.amber_as_red += int(inferred)
        self.tp += int(inferred and red)
        self.fp += int(inferred and not red)
        self.fn += int(not inferred and red)
        self.tn += int(not inferred and not red)

    def row(self, name: str) -> str:
        n = self.tp + self.fp + self.fn + self.tn
        p, r = _ratio(self.tp, self.tp + self.fp), _ratio(self.tp, self.tp + self.fn)
        return (f"| {name} | {n} | {self.tp + self.fn} | {self.tp + self.fp} | {p} | {r} | "
                f"{_ratio(self.amber_as_red, self.amber)} |")


def evaluate(dataroot: Path, version: str) -> tuple[dict[str, Counts], dict, float]:
    from pipeline.devkit import load_devkit
    from pipeline.rulekit.context import ContextBuilder

    phases_path = dataroot / "shift_world" / "signal_phases.json"
    if not phases_path.is_file():
        raise SystemExit(f"{phases_path} not found: this benchmark needs a generated world (shift-label world --out DIR)")
    phases: dict[str, dict[str, str]] = json.loads(phases_path.read_text())
    nusc, helper = load_devkit(dataroot, version)
    builder = ContextBuilder(nusc, helper)
    counts: dict[str, Counts] = defaultdict(Counts)
    evidence = defaultdict(lambda: [0, 0])  # kind -> [inferred red by it, of which hidden red]
    t0 = time.perf_counter()
    for sample in nusc.sample:
        st = sample["token"]
        if st not in phases:
            continue
        loc = builder.location(st)
        m = builder.map_index(loc)
        frames = geo.stop_line_frames(m)
        lines = np.flatnonzero(frames.types == "TRAFFIC_LIGHT")
        if not len(lines):
            continue
        agents, _ = builder.sample_agents(st)
        obs = signals.Observed.from_agents(agents)
        est = signals.infer_red_lights(m, obs, lines)
        for n, j in enumerate(est.lines):
            tls = m["stop_line"].records[j].get("traffic_light_tokens") or []
            states = [phases[st][t] for t in tls if t in phases[st]]
            if not states:
                continue
            hidden = "red" if "red" in states else ("amber" if "amber" in states else "green")
            inferred = bool(est.red[n])
            counts["all"].add(inferred, hidden)
            counts[loc].add(inferred, hidden)
            observable = geo.approach_mask(frames, j, obs.xy, obs.yaw, reach_m=OBS_REACH_M,
                                           front_offset=obs.size[:, 1] / 2, past_m=2.0).any()
            jn = frames.junction[j]
            if jn >= 0 and len(obs.boxes):
                observable |= bool(shapely.intersects(m["road_segment"].geoms[jn], obs.boxes).any())
            if observable:
                counts["observable"].add(inferred, hidden)
            for kind, flag in (("queue", est.queue[n]), ("cross", est.cross[n]), ("flow veto", est.flow[n]),
                               ("starting veto", est.starting[n])):
                if flag:
                    evidence[kind][0] += 1
                    evidence[kind][1] += int(hidden == "red")
    return counts, dict(evidence), time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dataroot", type=Path, required=True)
    ap.add_argument("--version", default="v1.0-mini")
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "red_light_inference.md")
    args = ap.parse_args()
    counts, evidence, secs = evaluate(args.dataroot, args.version)
    lines = [
        "# Red-light inference vs the world's hidden signal phases",
        "",
        f"World: `{args.dataroot.name}` ({args.version}); {secs:.1f} s. Unit: one TRAFFIC_LIGHT stop line "
        "(approach) at one sample. Positive = hidden phase red (amber counts as not red; the last "
        "column is how often amber was called red). *observable*: a vehicle is annotated within "
        f"{OBS_REACH_M:.0f} m before the line on its approach or inside its junction.",
        "",
        "| subset | approach-samples | hidden red | inferred red | precision | recall | amber→red |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    order = ["all", "observable"] + sorted(k for k in counts if k not in ("all", "observable"))
    lines += [counts[k].row(k) for k in order if k in counts]
    lines += ["", "| evidence | fired | of which hidden red |", "| --- | ---: | ---: |"]
    lines += [f"| {k} | {v[0]} | {v[1]} ({_ratio(v[1], v[0])}) |" for k, v in sorted(evidence.items())]
    lines += ["", "Inference: `pipeline/rulekit/signals.py` (a queue stationary for 1 s at the line or straight cross traffic "
              "in the junction → red, unless our approach is flowing or pulling away from the line). No evidence → not red, so "
              "recall is bounded by how often an approach has anything to observe.", ""]
    atomic_write_bytes(args.out, "\n".join(lines).encode())
    print("\n".join(lines))


if __name__ == "__main__":
    main()
