"""Are the shipped rules informative but soft? GT-violation and activity rates, with diagnostics.

For every rule: the share of samples whose ground-truth anchor (``samples.gt_class``) violates
the rule (the rule's *GT-violation rate*: a rule obeyed by the world's traffic should be violated
by the GT only about as often as the world records a violation), the share of samples where the
rule is *active* (rules out >= 1 anchor) and the mean share of compliant anchors. Then, with the
world's hidden truth (``<dataroot>/shift_world/signal_phases.json`` and ``violations.json``):

* ``red_light``: each GT violation classified by the hidden phase of the crossed line's
  light(s) now and at the moment the GT anchor crosses (and whether it turned green within 6 s),
  by the evidence that made the line red (queue / cross traffic), and whether the world recorded
  a violation for that agent; plus the remaining-red distribution of all inferred-red approaches
  (how long the light actually stays red after the inference fires, by evidence kind).
* ``pedestrian_crossing``: each GT violation classified by whether the pedestrian(s) that
  occupied the crossing at t=0 were still on it (within the rule's margin) when the GT anchor
  entered it.

Labels come either from a build (``--artifacts DIR``: its samples.parquet + labels/ dataset) or
are recomputed in-process with the current ``rules/`` on a strided subset (``--subset N``, the
fast loop while editing rules). Writes ``bench/results/rule_quality.md``.

    .venv/bin/python bench/rule_quality.py --dataroot data/worlds/small --version v1.0-trainval \\
        --artifacts data/artifacts/ds-5557c8efa408
    .venv/bin/python bench/rule_quality.py --dataroot data/worlds/small --version v1.0-trainval \\
        --artifacts data/artifacts/ds-5557c8efa408 --subset 400 --split train
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import Counter, defaultdict
from pathlib import Path

import numpy as np
import pyarrow.dataset as pads
import pyarrow.parquet as pq
import shapely

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pipeline.atomic import atomic_write_bytes  # noqa: E402
from pipeline.rulekit import geometry as geo  # noqa: E402
from pipeline.rulekit import signals  # noqa: E402

HORIZON_S = 6.0


# ------------------------------------------------------------------------------------ world


class World:
    """The devkit plus the world's hidden truth, with small lookups the diagnostics need."""

    def __init__(self, dataroot: Path, version: str):
        from pipeline.devkit import load_devkit
        from pipeline.rulekit.context import ContextBuilder

        self.nusc, self.helper = load_devkit(str(dataroot), version)
        self.builder = ContextBuilder(self.nusc, self.helper)
        sw = dataroot / "shift_world"
        if not (sw / "signal_phases.json").is_file():
            raise SystemExit(f"{sw}/signal_phases.json not found: this benchmark needs a generated world")
        self.phases: dict[str, dict[str, str]] = json.loads((sw / "signal_phases.json").read_text())
        viol = json.loads((sw / "violations.json").read_text()) if (sw / "violations.json").is_file() else []
        self.violations: dict[tuple[str, str], str] = {}
        for v in viol:
            for st in v["sample_tokens"]:
                self.violations[(v["instance_token"], st)] = v["kind"]
        self.n_violation_records = len(viol)

    def future_samples(self, sample_token: str, horizon_s: float = HORIZON_S) -> list[tuple[float, str]]:
        """[(dt, sample_token)] of this and the following samples up to ``horizon_s`` (+ slack)."""
        s = self.nusc.get("sample", sample_token)
        t0 = s["timestamp"]
        out = [(0.0, sample_token)]
        while s["next"]:
            s = self.nusc.get("sample", s["next"])
            dt = (s["timestamp"] - t0) / 1e6
            if dt > horizon_s + 0.3:
                break
            out.append((dt, s["token"]))
        return out

    def line_phase(self, sample_token: str, tls: list[str]) -> str | None:
        ph = self.phases.get(sample_token, {})
        states = [ph[t] for t in tls if t in ph]
        if not states:
            return None
        return "red" if "red" in states else ("amber" if "amber" in states else "green")

    def phase_track(self, sample_token: str, tls: list[str], horizon_s: float = HORIZON_S) -> list[tuple[float, str | None]]:
        return [(dt, self.line_phase(st, tls)) for dt, st in self.future_samples(sample_token, horizon_s)]

    def annotation_at(self, instance_token: str, sample_token: str) -> dict | None:
        try:
            return self.helper.get_sample_annotation(instance_token, sample_token)
        except KeyError:
            return None


def remaining_red(track: list[tuple[float, str | None]]) -> float:
    """Seconds until the phase first leaves red (the horizon end + when it never does in view)."""
    for dt, ph in track:
        if ph != "red":
            return dt
    return np.inf


def phase_at(track: list[tuple[float, str | None]], t: float) -> str | None:
    best = min(track, key=lambda x: abs(x[0] - t))
    return best[1] if abs(best[0] - t) <= 0.3 else None


# ------------------------------------------------------------------------------------ labels


def load_build(artifacts: Path) -> tuple[dict, np.ndarray, dict[str, dict[int, np.ndarray]], dict[str, str]]:
    samples = pq.read_table(artifacts / "samples.parquet",
                            columns=["sample_idx", "token", "split", "gt_class", "city", "future"]).to_pydict()
    anchors = np.load(artifacts / "anchors.npy").astype(np.float64)
    labels: dict[str, dict[int, np.ndarray]] = defaultdict(dict)
    hashes: dict[str, str] = {}
    ds = pads.dataset(artifacts / "labels", format="parquet", partitioning="hive")
    tab = ds.to_table(columns=["sample_idx", "rule", "rule_hash", "compliant"]).to_pydict()
    for idx, rule, h, mask in zip(tab["sample_idx"], tab["rule"], tab["rule_hash"], tab["compliant"], strict=True):
        labels[rule][int(idx)] = np.asarray(mask, dtype=bool)
        hashes[rule] = h
    return samples, anchors, dict(labels), hashes


# ------------------------------------------------------------------------------------ diagnostics


def _rule_const(rule, name: str, default):
    return rule.check.__globals__.get(name, default) if rule is not None else default


def future_front(ctx, future: np.ndarray) -> np.ndarray:
    """[1, T+1, 2] front-bumper points of the agent's *recorded* future (agent frame [T, 2])."""
    pts = geo.with_origin(geo.local_to_global(future[None], ctx.agent.xy, ctx.agent.yaw), ctx.agent.xy)
    return geo.offset_along_heading(pts, geo.point_headings(pts, ctx.agent.yaw), 0.5 * float(ctx.agent.size[1]))


def red_light_diagnosis(world: World, ctx, g: int, rule, future: np.ndarray) -> list[dict]:
    """For a GT anchor ``g`` that violates red_light: the red lines it crosses, with phases."""
    tol = _rule_const(rule, "CROSS_TOLERANCE_M", 1.0)
    front = geo.front_points(ctx)[g:g + 1]
    ffront = future_front(ctx, future)
    lines = geo.candidate_stop_lines(ctx.map, geo.envelope(front, margin=1.0), ("TRAFFIC_LIGHT",))
    frames = geo.stop_line_frames(ctx.map)
    lines = lines[frames.direction_source[lines] != "axis"]
    if not len(lines):
        return []
    est = signals.infer_red_lights(ctx.map, signals.Observed.from_context(ctx), lines)
    t = geo.pose_times(ctx)
    out = []
    for n, j in enumerate(est.lines):
        if not est.red[n]:
            continue
        a = frames.exit_point(j) + tol * frames.direction[j]
        i = int(geo.forward_crossing_index(front, a, frames.direction[j], frames.half_width[j])[0])
        if i < 1:
            continue
        fi = int(geo.forward_crossing_index(ffront, a, frames.direction[j], frames.half_width[j])[0])
        tls = ctx.map["stop_line"].records[j].get("traffic_light_tokens") or []
        track = world.phase_track(ctx.agent.sample_token, tls)
        out.append({
            "future_crosses": fi >= 1,
            "t_cross": float(t[i]),
            "now": track[0][1],
            "at_cross": phase_at(track, float(t[i])),
            "remaining_red": remaining_red(track) if track[0][1] == "red" else 0.0,
            "queue": bool(est.queue[n]),
            "cross": bool(est.cross[n]),
            "fresh": bool(getattr(est, "fresh", est.red)[n]),
        })
    return out


def ped_diagnosis(world: World, ctx, g: int, rule) -> list[dict]:
    """For a GT anchor ``g`` that violates pedestrian_crossing: per occupied crossing it enters,
    were the t=0 pedestrians still on it when the GT's box entered?"""
    margin = _rule_const(rule, "PED_MARGIN_M", 1.0)
    tol = _rule_const(rule, "ENTRY_TOLERANCE_M", 0.5)
    layer = ctx.map.layers.get("ped_crossing")
    a = ctx.agents
    peds = np.flatnonzero(a.is_pedestrian)
    if layer is None or not len(peds):
        return []
    pts = geo.path_points(ctx)[g]
    hd = geo.path_headings(ctx)[g]
    boxes = geo.box_polygons(pts, hd, np.broadcast_to(ctx.agent.size, (len(pts), 3)))
    t = geo.pose_times(ctx)
    pairs = layer.tree.query(a.boxes[peds], predicate="dwithin", distance=margin)
    out = []
    for c in np.unique(pairs[1]):
        crossing = layer.geoms[c]
        if shapely.intersects(crossing, ctx.agent.box):
            continue
        inner = crossing.buffer(-tol)
        inner = crossing if inner.is_empty else inner
        if not shapely.intersects(inner, ctx.footprints[g]):
            continue
        hit = np.flatnonzero(shapely.intersects(inner, boxes))
        i = int(hit[0]) if len(hit) else int(np.argmin(shapely.distance(inner, boxes)))
        t_entry = float(t[i])
        # The sample nearest the entry time; which of the t=0 occupants are still within margin.
        fut = world.future_samples(ctx.agent.sample_token)
        dt, st = min(fut, key=lambda x: abs(x[0] - t_entry))
        still, gone, unknown = 0, 0, 0
        for p in peds[pairs[0][pairs[1] == c]]:
            ann = world.annotation_at(a.instance_tokens[p], st) if abs(dt - t_entry) <= 0.3 else None
            if ann is None:
                unknown += 1
                continue
            box = geo.box_polygons(np.array(ann["translation"][:2])[None],
                                   np.array([0.0]), np.array(ann["size"])[None])[0]
            if shapely.dwithin(crossing, box, margin):
                still += 1
            else:
                gone += 1
        out.append({"t_entry": t_entry, "still": still, "gone": gone, "unknown": unknown})
    return out


def remaining_red_survey(world: World, sample_tokens: list[str]) -> dict[str, list[float]]:
    """Remaining red (s) at every inferred-red approach of the given samples, by evidence kind
    (from all annotated vehicles, as the bench of the inference does)."""
    out: dict[str, list[float]] = defaultdict(list)
    for st in sample_tokens:
        loc = world.builder.location(st)
        m = world.builder.map_index(loc)
        frames = geo.stop_line_frames(m)
        lines = np.flatnonzero(frames.types == "TRAFFIC_LIGHT")
        if not len(lines):
            continue
        agents, _ = world.builder.sample_agents(st)
        est = signals.infer_red_lights(m, signals.Observed.from_agents(agents), lines)
        for n in np.flatnonzero(est.red):
            tls = m["stop_line"].records[est.lines[n]].get("traffic_light_tokens") or []
            track = world.phase_track(st, tls, horizon_s=30.0)
            if track[0][1] is None:
                continue
            rem = remaining_red(track) if track[0][1] == "red" else 0.0
            kind = "queue+cross" if est.queue[n] and est.cross[n] else ("queue" if est.queue[n] else "cross")
            out[kind].append(rem)
            out["all"].append(rem)
    return dict(out)


# ------------------------------------------------------------------------------------ main


def _pct(x: float) -> str:
    return f"{100 * x:.1f} %"


def evaluate(args) -> list[str]:
    from pipeline.rulekit.execute import label_sample
    from pipeline.rulekit.loader import DEFAULT_RULES_DIR, load_rules

    t0 = time.perf_counter()
    world = World(args.dataroot, args.version)
    rules = {r.id: r for r in load_rules(args.rules or DEFAULT_RULES_DIR)}
    samples, anchors, build_labels, build_hashes = load_build(args.artifacts)
    rows = [i for i, sp in enumerate(samples["split"]) if args.split in (None, "all", sp)]
    relabel = args.subset is not None
    if relabel:
        stride = max(1, len(rows) // args.subset)
        rows = rows[::stride][: args.subset]
    masks: dict[str, dict[int, np.ndarray]] = defaultdict(dict)
    ctxs = {}
    for r in rows:
        idx = samples["sample_idx"][r]
        if relabel:
            inst, st = samples["token"][r].split("_")
            ctx = world.builder.build(inst, st, anchors)
            ctxs[idx] = ctx
            for rid, m in label_sample(rules, ctx).items():
                masks[rid][idx] = m
        else:
            for rid in build_labels:
                if idx in build_labels[rid]:
                    masks[rid][idx] = build_labels[rid][idx]
    gt = {samples["sample_idx"][r]: int(samples["gt_class"][r]) for r in rows}
    token = {samples["sample_idx"][r]: samples["token"][r] for r in rows}
    future = {samples["sample_idx"][r]: np.asarray(samples["future"][r], dtype=float).reshape(-1, 2) for r in rows}

    lines = ["# Rule quality: GT-violation rate, activity and diagnostics", ""]
    src = (f"in-process relabel of {len(rows)} strided samples of split `{args.split}` with the current "
           "`rules/`" if relabel else f"build `{args.artifacts.name}` ({len(rows)} samples, split `{args.split}`)")
    lines += [f"World `{args.dataroot.name}` ({args.version}); labels: {src}. The world records "
              f"{world.n_violation_records} violation episodes (violations.json).", ""]
    lines += ["| rule | hash | samples | GT violates | active | mean compliant | GT violations matching a recorded violation |",
              "| --- | --- | ---: | ---: | ---: | ---: | ---: |"]
    violators: dict[str, list[int]] = {}
    all_ok = {}
    for rid in sorted(masks):
        ms = masks[rid]
        idxs = sorted(ms)
        ok = np.array([ms[i][gt[i]] for i in idxs])
        active = np.array([not ms[i].all() for i in idxs])
        share = np.array([ms[i].mean() for i in idxs])
        violators[rid] = [i for i, o in zip(idxs, ok, strict=True) if not o]
        rec = sum((tuple(token[i].split("_")) in world.violations) for i in violators[rid])
        h = (rules[rid].sha256 if relabel else build_hashes.get(rid, "?"))[:10]
        lines.append(f"| {rid} | `{h}` | {len(idxs)} | {_pct(1 - ok.mean())} | {_pct(active.mean())} | "
                     f"{_pct(share.mean())} | {rec} / {len(violators[rid])} |")
        for i, o in zip(idxs, ok, strict=True):
            all_ok[i] = all_ok.get(i, True) and bool(o)
    if all_ok:
        lines.append(f"| (unified) | | {len(all_ok)} | {_pct(1 - np.mean(list(all_ok.values())))} | | | |")
    rec_share = sum(1 for i in gt if tuple(token[i].split("_")) in world.violations) / max(len(gt), 1)
    lines += ["", f"Samples inside a recorded violation episode (any kind): {_pct(rec_share)} — the floor a "
              "well-specified rule set's unified GT-violation rate should approach.", ""]

    def context(i):
        if i not in ctxs:
            inst, st = token[i].split("_")
            ctxs[i] = world.builder.build(inst, st, anchors)
        return ctxs[i]

    # -- red light
    rl = [(i, d) for i in violators.get("red_light", []) for d in red_light_diagnosis(world, context(i), gt[i], rules.get("red_light"), future[i])]
    if "red_light" in violators:
        lines += ["## red_light: GT violations by hidden phase of the crossed line", "",
                  f"{len(violators['red_light'])} GT-violating samples, {len(rl)} (sample, red line crossed) pairs. "
                  "*now*: hidden phase at the sample; *at crossing*: at the sample nearest the GT anchor's "
                  "crossing time; *green within 6 s*: the light leaves red inside the anchor's horizon.", ""]
        by = Counter((d["now"], d["at_cross"]) for _, d in rl)
        byf = Counter((d["now"], d["at_cross"]) for _, d in rl if d["future_crosses"])
        lines += ["| now | at crossing | pairs | recorded future also crosses |", "| --- | --- | ---: | ---: |"]
        lines += [f"| {a} | {b} | {n} | {byf[(a, b)]} |" for (a, b), n in by.most_common()]
        red_now = [d for _, d in rl if d["now"] == "red"]
        within = sum(d["remaining_red"] <= HORIZON_S for d in red_now)
        lines += ["", f"Red now: {len(red_now)}; of which the light leaves red within 6 s: {within}.", ""]
        ev = Counter(("queue+cross" if d["queue"] and d["cross"] else "queue" if d["queue"] else "cross", d["now"] == "red" and d["at_cross"] == "red")
                     for _, d in rl)
        lines += ["| evidence | still red at crossing | not red at crossing |", "| --- | ---: | ---: |"]
        for kind in ("queue", "cross", "queue+cross"):
            lines.append(f"| {kind} | {ev[(kind, True)]} | {ev[(kind, False)]} |")
        tc = np.array([d["t_cross"] for _, d in rl]) if rl else np.zeros(0)
        if len(tc):
            lines += ["", "GT crossing time (s) quantiles 10/50/90: "
                      + " / ".join(f"{q:.1f}" for q in np.quantile(tc, [0.1, 0.5, 0.9])), ""]
        survey = remaining_red_survey(world, sorted({token[i].split("_")[1] for i in gt}))
        lines += ["### Remaining red at inferred-red approaches (all approach-samples of these samples)", "",
                  "How long the hidden light stays red after the inference says red (0 = it was not red). "
                  "This sets how far into the anchor a red inference may be trusted.", "",
                  "| evidence | n | not red now | P(rem < 2 s) | P(rem < 3 s) | P(rem < 4 s) | P(rem < 6 s) | median rem (s) |",
                  "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
        for kind in ("all", "queue", "cross", "queue+cross"):
            v = np.array(survey.get(kind, []))
            if not len(v):
                continue
            lines.append(f"| {kind} | {len(v)} | {_pct(np.mean(v == 0))} | {_pct(np.mean(v < 2))} | {_pct(np.mean(v < 3))} | "
                         f"{_pct(np.mean(v < 4))} | {_pct(np.mean(v < 6))} | {np.median(v):.1f} |")
        lines.append("")

    # -- pedestrians
    if "pedestrian_crossing" in violators:
        pd_ = [(i, d) for i in violators["pedestrian_crossing"]
               for d in ped_diagnosis(world, context(i), gt[i], rules.get("pedestrian_crossing"))]
        still = sum(d["still"] > 0 for _, d in pd_)
        gone = sum(d["still"] == 0 and d["gone"] > 0 for _, d in pd_)
        unk = len(pd_) - still - gone
        lines += ["## pedestrian_crossing: was the pedestrian still there when the GT arrived?", "",
                  f"{len(violators['pedestrian_crossing'])} GT-violating samples, {len(pd_)} (sample, occupied crossing entered) pairs.", "",
                  "| at the GT's entry time | pairs |", "| --- | ---: |",
                  f"| a t=0 occupant still on / within margin of the crossing | {still} |",
                  f"| every t=0 occupant had left | {gone} |",
                  f"| occupants not annotated then (left the scene / beyond the log) | {unk} |", ""]
        te = np.array([d["t_entry"] for _, d in pd_])
        if len(te):
            lines += ["GT entry time (s) quantiles 10/50/90: " + " / ".join(f"{q:.1f}" for q in np.quantile(te, [0.1, 0.5, 0.9])), ""]
    lines += [f"Took {time.perf_counter() - t0:.0f} s.", ""]
    return lines


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dataroot", type=Path, required=True)
    ap.add_argument("--version", default="v1.0-trainval")
    ap.add_argument("--artifacts", type=Path, required=True,
                    help="a build directory (samples.parquet, anchors.npy, labels/)")
    ap.add_argument("--subset", type=int, default=None,
                    help="relabel N strided samples in-process with the current rules instead of reading labels/")
    ap.add_argument("--split", default="all", help="train / train_val / val / all")
    ap.add_argument("--rules", type=Path, default=None)
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "rule_quality.md")
    args = ap.parse_args()
    lines = evaluate(args)
    atomic_write_bytes(args.out, "\n".join(lines).encode())
    print("\n".join(lines))


if __name__ == "__main__":
    main()
