"""Labelling benchmarks: vectorised rules vs the reference's per-anchor shapely loop, 1 vs 2 Dask
workers, raster throughput, and the projection to nuScenes scale.

    .venv/bin/python bench/labelling.py [--dataroot data/worlds/small --version v1.0-trainval]
        [--samples 60] [--reps 3] [--limit N] [--chunk-size N]

(the numbers in bench/RESULTS.md: the `small` world of `make demo`, every sample, the build's
default chunk size; about 10 min on 2 cores).

Writes bench/results/labelling.md. All ratios are against baselines measured in the same run.
The 2-vCPU machine is noisy (ecosystem.md §6): the worker scaling is the median of repeated runs,
with min..max beside it.
"""

from __future__ import annotations

import argparse
import os
import platform
import shutil
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import shapely

ROOT = Path(__file__).resolve().parents[1]
VERSION = "v1.0-trainval"  # devkit version of the benchmarked world (set from --version)


def reference_loop_labels(ctx) -> np.ndarray:
    """The paper's reference labeller, per anchor, as its code does it (shift_paper_and_reference §5):
    R1: every one of the 12 points strictly ``within`` some drivable polygon (polygons sorted by
    distance to the first point of anchor 0); R2: the polyline through the 12 points intersects no
    stop-line polygon. Returns R1 & R2, bool [K]."""
    drivable = list(ctx.map["drivable_area"].geoms)
    stops = list(ctx.map["stop_line"].geoms)
    pts = ctx.anchors_global
    first = shapely.Point(pts[0, 0])
    drivable.sort(key=lambda p: p.distance(first))
    out = np.zeros(len(pts), dtype=bool)
    for k in range(len(pts)):
        ok = True
        for t in range(pts.shape[1]):
            p = shapely.Point(pts[k, t])
            if not any(p.within(poly) for poly in drivable):
                ok = False
                break
        if ok:
            line = shapely.LineString(pts[k])
            ok = not any(line.intersects(s) for s in stops)
        out[k] = ok
    return out


def vectorised_reference_labels(ctx) -> np.ndarray:
    """The same R1 & R2 semantics with shapely 2 array predicates and the context's STRtrees."""
    pts = ctx.anchors_global
    k, t = pts.shape[:2]
    xy = pts.reshape(-1, 2)
    inside = np.zeros(k * t, dtype=bool)
    # Candidate polygons by STRtree on the anchors' bounding box, then prepared contains_xy
    # (point.within(poly) == poly.contains(point)); preparing is what makes big polygons cheap.
    da = ctx.map["drivable_area"]
    bbox = shapely.box(*xy.min(axis=0), *xy.max(axis=0))
    for i in da.tree.query(bbox):
        poly = da.geoms[i]
        shapely.prepare(poly)
        inside |= shapely.contains_xy(poly, xy[:, 0], xy[:, 1])
    r1 = inside.reshape(k, t).all(axis=1)
    lines = shapely.linestrings(pts)
    hit = np.zeros(k, dtype=bool)
    sp = ctx.map["stop_line"].tree.query(lines, predicate="intersects")
    hit[sp[0]] = True
    return r1 & ~hit


def _timeit(fn, reps: int = 1) -> float:
    best = float("inf")
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def _inprocess_checks(rules) -> dict:
    """Bench-only baseline: the shipped rules' ``check`` functions executed in *this* process,
    as every labelling worker did before the confined executor. Never used outside bench/."""
    checks = {}
    for r in rules:
        module: dict = {"__name__": f"bench_inprocess_{r.id}"}
        exec(compile(r.source, str(r.path), "exec"), module)  # noqa: S102 - shipped rules, bench only
        checks[r.id] = module["check"]
    return checks


def _children_cpu_s(executor) -> float:
    """CPU seconds (user + system) used so far by the executor's live rule processes."""
    tick = os.sysconf("SC_CLK_TCK")
    total = 0.0
    for p in executor.procs.values():
        if p.proc is None:
            continue
        with open(f"/proc/{p.proc.pid}/stat") as fh:
            fields = fh.read().rsplit(")", 1)[1].split()
        total += (int(fields[11]) + int(fields[12])) / tick
    return total


def bench_rules(dataroot: str, n_samples: int, k: int, batch: int = 64) -> dict:
    """Per-sample labelling cost: context build, the rules in-process (the old way, baseline),
    and the rules in the confined executor (the build's way, batches of ``batch``), on the same
    contexts in the same run. The confined cost is CPU time: this process's (packing,
    validation) plus the rule processes' (unpacking, the rules)."""
    from pipeline.confine import RuleExecutor
    from pipeline.devkit import load_devkit
    from pipeline.labelling.anchors import cover_exactly_k
    from pipeline.labelling.samples import collect_samples
    from pipeline.rulekit.context import ContextBuilder
    from pipeline.rulekit.loader import DEFAULT_RULES_DIR, load_rules

    nusc, helper = load_devkit(dataroot, VERSION)
    tab, _ = collect_samples(nusc, helper, dataroot, VERSION, seed=0)
    train = tab.future[tab.role_array() == "train"]
    anchors = cover_exactly_k(train, min(k, len(np.unique(train.reshape(len(train), -1), axis=0)))).anchors.astype(np.float64)
    rng = np.random.default_rng(0)
    pick = rng.choice(len(tab), size=min(n_samples, len(tab)), replace=False)
    builder = ContextBuilder(nusc, helper, map_indexes=None)
    rules = load_rules(DEFAULT_RULES_DIR)
    checks = _inprocess_checks(rules)
    t_ctx = t_rules = t_loop = t_vec = 0.0
    per_rule = {r.id: 0.0 for r in rules}
    agree = 0
    contexts, inproc = [], []
    for i in pick:
        inst, samp = tab.instance_token[i], tab.sample_token[i]
        t0 = time.perf_counter()
        ctx = builder.build(inst, samp, anchors)
        t1 = time.perf_counter()
        labels = {}
        for rid, check in checks.items():
            s = time.perf_counter()
            labels[rid] = check(ctx)
            per_rule[rid] += time.perf_counter() - s
        t2 = time.perf_counter()
        loop = reference_loop_labels(ctx)
        t3 = time.perf_counter()
        vec = vectorised_reference_labels(ctx)
        t4 = time.perf_counter()
        agree += int(np.array_equal(loop, vec))
        t_ctx += t1 - t0
        t_rules += t2 - t1
        t_loop += t3 - t2
        t_vec += t4 - t3
        contexts.append(ctx)
        inproc.append(labels)
    n = len(pick)
    # The build's context: no paths/footprints in the parent (the rule processes build them).
    lean = ContextBuilder(nusc, helper, map_indexes=builder.map_indexes, geometry=False)
    t0 = time.perf_counter()
    for i in pick:
        lean.build(tab.instance_token[i], tab.sample_token[i], anchors)
    t_lean = time.perf_counter() - t0
    with RuleExecutor([r.to_source() for r in rules]) as ex:
        ex.run(contexts[:2])  # maps sent and indexed once per process, as in a warm worker
        c0, k0, w0 = time.thread_time(), _children_cpu_s(ex), time.perf_counter()
        confined = [ex.run(contexts[s: s + batch]) for s in range(0, n, batch)]
        parent_s, child_s = time.thread_time() - c0, _children_cpu_s(ex) - k0
        wall_s = time.perf_counter() - w0
    same = 0
    for b, res in enumerate(confined):
        for j in range(len(next(iter(res.values())).ok)):
            i = b * batch + j
            same += int(all(res[rid].ok[j] and np.array_equal(res[rid].masks[j], inproc[i][rid]) for rid in checks))
    return {
        "n": n, "K": anchors.shape[0], "ctx_ms": 1e3 * t_ctx / n, "rules_ms": 1e3 * t_rules / n,
        "loop_ms": 1e3 * t_loop / n, "vec_ms": 1e3 * t_vec / n, "agree": agree,
        "per_rule_ms": {r: 1e3 * v / n for r, v in per_rule.items()},
        "confined_parent_ms": 1e3 * parent_s / n, "confined_children_ms": 1e3 * child_s / n,
        "confined_wall_ms": 1e3 * wall_s / n, "confined_same": same, "batch": batch,
        "ctx_lean_ms": 1e3 * t_lean / n,
        "anchors": anchors,
    }


def bench_rasters(dataroot: str, n_samples: int, reps: int) -> dict:
    """Fast renderer vs the devkit's (memoised) InputRepresentation, side by side: bench/raster.py."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("bench_raster", Path(__file__).with_name("raster.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.bench(dataroot, VERSION, n_samples, reps)


def bench_workers(dataroot: str, limit: int, reps: int, anchors: np.ndarray, chunk_size: int) -> dict:
    """Full builds (cpu rasters + all rules) with the K anchors of the whole world given as a pkl,
    so a limited build still labels K = 415 anchors. Per build: the start-up (LocalCluster +
    every worker loading the devkit, maps and rules), the chunk stage (warm workers), the summed
    task wall and CPU time, and the samples built."""
    import pickle

    from pipeline.labelling.job import BuildConfig, build

    res: dict[int, list[dict]] = {1: [], 2: []}
    tmp = Path(tempfile.mkdtemp(prefix="bench-labelling-"))
    pkl = tmp / "anchors.pkl"
    pkl.write_bytes(pickle.dumps([a.astype(np.float64) for a in anchors]))
    try:
        for rep in range(reps):
            for w in (1, 2):
                out = tmp / f"w{w}-{rep}"
                cfg = BuildConfig(dataroot=dataroot, version=VERSION, out=str(out), rules_dir=str(ROOT / "rules"),
                                  raster="cpu", anchors_pkl=str(pkl), workers=w, limit=limit, chunk_size=chunk_size, quiet=True)
                r = build(cfg)
                t = r.timings
                chunks = t["labels"] + t["rasters"]
                res[w].append({"start": t["workers_start"], "chunks": chunks,
                               "oneshot": t["workers_start"] + chunks + t["workers_stop"],
                               "busy": t["worker_busy"], "cpu": t["worker_cpu"],
                               "samples": sum(r.manifest["counts"]["samples"].values())})
                shutil.rmtree(out)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--version", default="v1.0-trainval", help="devkit version of --dataroot")
    ap.add_argument("--dataroot", default=str(ROOT / "data" / "worlds" / "small"), help="default: the world `make demo` writes")
    ap.add_argument("--samples", type=int, default=60, help="samples for the per-sample timings")
    ap.add_argument("--limit", type=int, default=100_000, help="tokens per split for the worker-scaling builds (default: all)")
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--k", type=int, default=415)
    ap.add_argument("--chunk-size", type=int, default=0, help="samples per task (0: the build's default)")
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "labelling.md"))
    args = ap.parse_args()
    if args.chunk_size <= 0:
        from pipeline.labelling.plan import DEFAULT_CHUNK_SIZE

        args.chunk_size = DEFAULT_CHUNK_SIZE
    global VERSION
    VERSION = args.version

    rules = bench_rules(args.dataroot, args.samples, args.k)
    rasters = bench_rasters(args.dataroot, min(args.samples, 30), args.reps)
    workers = bench_workers(args.dataroot, args.limit, args.reps, rules["anchors"], args.chunk_size)

    med = statistics.median

    def col(w: int, key: str) -> list[float]:
        return [r[key] for r in workers[w]]

    warm = [a / b for a, b in zip(col(1, "chunks"), col(2, "chunks"), strict=True)]
    oneshot = [a / b for a, b in zip(col(1, "oneshot"), col(2, "oneshot"), strict=True)]
    n_built = workers[1][0]["samples"]
    inproc_ms = rules["ctx_ms"] + rules["rules_ms"]
    confined_rules_ms = rules["confined_parent_ms"] + rules["confined_children_ms"]
    full_ms = rules["ctx_lean_ms"] + confined_rules_ms  # what a build pays per sample, all CPUs summed
    scale = 415 / rules["K"]
    # Projection: 32k samples x 4 rules x 415 anchors on 2 workers at the measured 2-worker scaling.
    n_proj = 32_000
    lab_s = n_proj * full_ms * scale / 1e3
    ras_ms = med(rasters["cpu"]["fast_cpu"])
    ras_s = n_proj * ras_ms / 1e3
    par = med(warm)
    start_s = med(col(2, "start"))
    lines = [
        "# Labelling benchmarks (`bench/labelling.py`)",
        "",
        f"Machine: {platform.processor() or platform.machine()}, {os.cpu_count()} vCPUs; world `{Path(args.dataroot).name}`; "
        f"K = {rules['K']}; {rules['n']} random samples for the per-sample timings; load average at the end "
        f"{os.getloadavg()[0]:.1f} (this script's own 2-worker builds included; other jobs on the same 2 vCPUs would distort every "
        "timing, most of all the worker scaling).",
        "",
        "## Rules: vectorised vs the reference's per-anchor shapely loop",
        "",
        "| labeller | ms / sample | speed-up vs loop |",
        "| --- | --- | --- |",
        f"| reference loop (R1 points `within` + R2 stop-line `intersects`, per anchor, per point) | {rules['loop_ms']:.1f} | 1.0x |",
        f"| same R1 & R2, shapely 2 arrays + STRtree (outputs equal on {rules['agree']}/{rules['n']} samples) | {rules['vec_ms']:.2f} | {rules['loop_ms'] / rules['vec_ms']:.0f}x |",
        f"| our 4 rules in-process (context build {rules['ctx_ms']:.1f} ms + rules {rules['rules_ms']:.1f} ms; the pre-confinement baseline, bench only) | {inproc_ms:.1f} | {rules['loop_ms'] / inproc_ms:.1f}x |",
        f"| our 4 rules confined, as the build runs them (context without paths/footprints {rules['ctx_lean_ms']:.1f} ms + packing/validation {rules['confined_parent_ms']:.1f} ms + rule processes {rules['confined_children_ms']:.1f} ms CPU, batches of {rules['batch']}) | {full_ms:.1f} | {rules['loop_ms'] / full_ms:.1f}x |",
        "",
        f"Confinement overhead: rules {rules['rules_ms']:.1f} ms in-process vs {confined_rules_ms:.1f} ms CPU confined "
        f"({confined_rules_ms / rules['rules_ms']:.2f}x; whole labelling {full_ms / inproc_ms:.2f}x); confined labels identical to "
        f"the in-process ones on {rules['confined_same']}/{rules['n']} samples (every rule). The 4 rule processes of a worker run "
        f"concurrently: wall {rules['confined_wall_ms']:.1f} ms / sample on this machine's 2 vCPUs.",
        "",
        "Per rule (ms / sample): " + ", ".join(f"{r} {v:.2f}" for r, v in rules["per_rule_ms"].items()),
        "",
        "Note: our four rules do more work than the reference's two (vehicle footprints instead of",
        "points, signal inference, agents, crossings), so the like-for-like ratio is the second row.",
        "",
        "## Rasters: fast renderer (the build's default) vs the devkit's `InputRepresentation` (memoised map queries)",
        "",
        "| preset | fast == devkit (pixel-identical) | devkit ms / sample | fast ms / sample | speed-up |",
        "| --- | --- | --- | --- | --- |",
        *[
            f"| {p} | {rasters[p]['identical']}/{rasters[p]['n']} | {med(rasters[p]['dev_cpu']):.1f} | "
            f"{med(rasters[p]['fast_cpu']):.2f} | {med(rasters[p]['speedup']):.1f}x |"
            for p in ("test", "cpu", "paper")
        ],
        "",
        f"CPU time per sample, median of {args.reps} alternating reps; details in bench/results/raster.md.",
        "",
        f"## Dask: 1 vs 2 workers (full builds: cpu rasters + 4 rules, {n_built} samples, chunks of {args.chunk_size}, {args.reps} reps, medians)",
        "",
        "| workers | start-up s (cluster + devkit, maps, rules on every worker) | chunk stage s | one-shot s (with the cluster's close) | task wall / CPU s (summed over workers) |",
        "| --- | --- | --- | --- | --- |",
        *[
            f"| {w} | {med(col(w, 'start')):.2f} | {med(col(w, 'chunks')):.2f} ({min(col(w, 'chunks')):.2f}..{max(col(w, 'chunks')):.2f}) | "
            f"{med(col(w, 'oneshot')):.2f} | {med(col(w, 'busy')):.1f} / {med(col(w, 'cpu')):.1f} |"
            for w in (1, 2)
        ],
        "",
        f"- Speed-up 2 vs 1 worker, chunk stage (warm workers, the labelling rate): median **{par:.2f}x** "
        f"(per rep {', '.join(f'{x:.2f}' for x in warm)}); target >= 1.8x.",
        f"- One-shot (start-up + chunk stage + close): median {med(oneshot):.2f}x (per rep {', '.join(f'{x:.2f}' for x in oneshot)}): the "
        "start-up runs in parallel on each worker, so it does not shrink with a second worker; it is a fixed cost that a "
        "nuScenes-scale build amortises.",
        f"- Where the rest goes: with 2 workers the summed task CPU time is {med(col(2, 'cpu')) / med(col(1, 'cpu')):.2f}x "
        f"that of 1 worker (two processes sharing L2/L3 and memory), and tasks wait for a core "
        f"{100 * (med(col(2, 'busy')) / med(col(2, 'cpu')) - 1):.0f} % of their wall time (vs "
        f"{100 * (med(col(1, 'busy')) / med(col(1, 'cpu')) - 1):.0f} % with 1 worker): the scheduler, the nannies and the "
        "workers' event loops share the same 2 vCPUs.",
        "",
        "## Projection to nuScenes scale (32k samples x 4 rules x 415 anchors, 2 workers)",
        "",
        f"- labels (confined): {n_proj} x {full_ms * scale:.1f} ms CPU (linear in K from K = {rules['K']}) = {lab_s / 60:.1f} min on one core "
        f"(in-process, the old way: {n_proj * inproc_ms * scale / 6e4:.1f} min);",
        f"- cpu rasters (fast renderer): {n_proj} x {ras_ms:.2f} ms = {ras_s / 60:.1f} min on one core;",
        f"- on 2 workers at the measured chunk-stage scaling {par:.2f}x, plus the measured start-up {start_s:.1f} s: "
        f"**{((lab_s + ras_s) / par + start_s) / 60:.1f} min** (target <= 10 min). The per-sample costs here come from "
        "random samples (cold per-sample agent cache); a build visits the samples in order, so the built samples/s above is the "
        f"better rate: {n_proj} / ({n_built} / {med(col(2, 'chunks')):.1f} s) x {scale:.2f} = "
        f"{n_proj / (n_built / med(col(2, 'chunks'))) * scale / 60:.1f} min on 2 workers. Real maps are larger than the synthetic",
        "  ones; the STRtree queries keep the per-sample cost close to flat in map size, the devkit raster does not.",
        "",
    ]
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text("\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
