"""Generate a world: maps, parallel scene simulation, streamed table writing, publish by rename."""

from __future__ import annotations

import contextlib
import hashlib
import json
import multiprocessing as mp
import os
import shutil
import time
import uuid
from collections.abc import Iterator
from dataclasses import asdict, dataclass, replace
from functools import cache
from pathlib import Path

from pipeline import sigint
from pipeline.devkit import city_of
from pipeline.progress import counting_progress
from pipeline.world import GENERATOR_VERSION, SIDE_DIR
from pipeline.world.cities import LOCATIONS, build_map
from pipeline.world.presets import PRESETS, Preset, get_preset
from pipeline.world.tables import MAP_HASHES, SCENE_TABLES, global_tables, scene_tables, tok
from pipeline.world.traffic import SimConfig, simulate_scene

MANDATORY_TABLES = (
    "category",
    "attribute",
    "visibility",
    "instance",
    "sensor",
    "calibrated_sensor",
    "ego_pose",
    "log",
    "scene",
    "sample",
    "sample_data",
    "sample_annotation",
    "map",
)
PRIOR_PX_PER_M = 10  # the devkit's MapMask assumes 0.1 m per pixel
PRIOR_EXTENT_M = 400


class WorldError(Exception):
    """Bad input to the generator (one line, says what is wrong and how to fix it)."""


@dataclass
class WorldSummary:
    out: str
    preset: str
    version: str
    seed: int
    scenes: int
    samples: int
    annotations: int
    prediction_tokens: int
    violations: int
    seconds: float


def scene_seed(seed: int, name: str) -> int:
    return int(hashlib.sha256(f"{seed}/{name}".encode()).hexdigest()[:8], 16)


def sim_config(preset: Preset, seed: int, name: str) -> SimConfig:
    cfg = SimConfig(seed=scene_seed(seed, name), annot_radius_m=preset.annot_radius_m)
    for k, v in preset.sim.items():
        setattr(cfg, k, v)
    return cfg


def config_hash(preset: Preset, seed: int) -> str:
    payload = {
        "generator": GENERATOR_VERSION,
        "preset": preset.name,
        "seed": seed,
        "version": preset.version,
        "scenes": [asdict(s) for s in preset.scenes],
        "pred_stride": preset.pred_stride,
        "annot_radius_m": preset.annot_radius_m,
        "sim": asdict(SimConfig()) | preset.sim,
    }
    return hashlib.sha256(json.dumps(payload, sort_keys=True, default=str).encode()).hexdigest()


# ---- one scene (runs in a worker) --------------------------------------------------------------
_JOB: dict = {}


def _scene_job(idx: int) -> tuple[int, dict[str, str], dict, list, dict, dict]:
    preset, seed = _JOB["preset"], _JOB["seed"]
    spec = preset.scenes[idx]
    sim = simulate_scene(build_map(spec.location), sim_config(preset, seed, spec.name))
    rec = scene_tables(spec, idx, sim, preset, seed)
    frags = {
        k: ",\n".join(json.dumps(r, separators=(",", ":")) for r in rec["tables"][k])
        for k in SCENE_TABLES
    }
    return idx, frags, rec["prediction"], rec["violations"], rec["signal_phases"], rec["stats"]


def _results(n: int, workers: int) -> Iterator[tuple]:
    if workers <= 1 or n <= 1:
        for i in range(n):
            yield _scene_job(i)
        return
    ctx = mp.get_context("fork")  # workers inherit the built maps and the job description
    with ctx.Pool(workers) as pool:
        yield from pool.imap(_scene_job, range(n), chunksize=1)


# ---- validation and the published output -------------------------------------------------------
def check_target(out: Path | None, preset: str, force: bool) -> Path:
    if out is None or str(out).strip() == "":
        raise WorldError(
            "--out is required: the directory to write the world into (e.g. --out data/worlds/mini)"
        )
    if preset not in PRESETS:
        raise WorldError(f"unknown preset {preset!r}: choose one of {', '.join(PRESETS)}")
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise WorldError(f"--out {out} is a file, not a directory: pass a directory path")
    if out.is_dir() and ((out / "manifest.json").is_file() or (out / "cache").is_dir() or (out / ".build.lock").exists()):
        raise WorldError(f"--out {out} holds a `shift-label build` dataset or cache, not a world: choose another "
                         "directory (--force never replaces a dataset)")
    if out.is_dir() and any(out.iterdir()) and not force:
        raise WorldError(
            f"--out {out} exists and is not empty: pass --force to replace it, or choose another directory"
        )
    parent = out.resolve().parent
    if parent.exists() and not parent.is_dir():
        raise WorldError(f"--out {out}: parent {parent} is not a directory")
    with contextlib.suppress(FileExistsError):
        parent.mkdir(parents=True, exist_ok=True)
    if not os.access(parent, os.W_OK):
        raise WorldError(f"--out {out}: cannot write into {parent} (permission denied)")
    return out


def _write_json(path: Path, obj) -> None:
    """Plain (not :mod:`pipeline.atomic`) write: every file of a world is written inside the hidden
    temp directory that :func:`generate_world` publishes by rename, so none is visible half-written."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w") as fh:
        json.dump(obj, fh, separators=(",", ":"))


@cache
def _prior_png(location: str) -> bytes:
    """The semantic-prior PNG of a map (drivable area and walkways = 255), cached per process."""
    import io

    from PIL import Image, ImageDraw

    wm = build_map(location)
    size = PRIOR_EXTENT_M * PRIOR_PX_PER_M
    img = Image.new("L", (size, size), 0)
    draw = ImageDraw.Draw(img)
    # MapMask's transform: column = x / 0.1, row = height - y / 0.1 (row 0 is the top).
    nodes = {
        n["token"]: (n["x"] * PRIOR_PX_PER_M, size - n["y"] * PRIOR_PX_PER_M)
        for n in wm.expansion["node"]
    }
    polys = {p["token"]: p for p in wm.expansion["polygon"]}
    toks = list(wm.expansion["drivable_area"][0]["polygon_tokens"]) + [
        w["polygon_token"] for w in wm.expansion["walkway"]
    ]
    for t in toks:
        p = polys[t]
        draw.polygon([nodes[n] for n in p["exterior_node_tokens"]], fill=255)
        for h in p["holes"]:
            draw.polygon([nodes[n] for n in h["node_tokens"]], fill=0)
    buf = io.BytesIO()
    img.save(buf, format="PNG", compress_level=1)
    return buf.getvalue()


@cache
def _expansion_json(location: str) -> bytes:
    return json.dumps(build_map(location).expansion, separators=(",", ":")).encode()


def write_world(tmp: Path, preset: Preset, seed: int, workers: int, progress: bool) -> WorldSummary:
    t_start = time.time()
    tables_dir = tmp / preset.version
    tables_dir.mkdir(parents=True)
    maps = {loc: build_map(loc) for loc in LOCATIONS}  # built before forking: workers share them
    (tmp / "maps" / "expansion").mkdir(parents=True)
    for loc in maps:
        (tmp / "maps" / "expansion" / f"{loc}.json").write_bytes(_expansion_json(loc))
        (tmp / "maps" / f"{MAP_HASHES[loc]}.png").write_bytes(_prior_png(loc))

    _JOB.update(preset=preset, seed=seed)
    stack = contextlib.ExitStack()
    handles = {k: stack.enter_context(open(tables_dir / f"{k}.json", "w")) for k in SCENE_TABLES}  # noqa: SIM115
    first = dict.fromkeys(SCENE_TABLES, True)
    prediction: dict[str, list[str]] = {}
    violations: list[dict] = []
    phases: dict[str, dict] = {}
    stats_total = {
        "annotations": 0,
        "instances": 0,
        "prediction_tokens": 0,
        "violations": 0,
        "violations_unobserved": 0,
    }
    logs_by_location: dict[str, list[str]] = {}
    bar = _progress(progress)
    try:
        for fh in handles.values():
            fh.write("[\n")
        with bar:
            task = bar.add_task(f"world {preset.name}", total=len(preset.scenes))
            for idx, frags, pred, viol, ph, st in _results(len(preset.scenes), workers):
                spec = preset.scenes[idx]
                for k, text in frags.items():
                    if not text:
                        continue
                    if not first[k]:
                        handles[k].write(",\n")
                    handles[k].write(text)
                    first[k] = False
                prediction.update(pred)
                violations.extend(viol)
                phases.update(ph)
                for k in stats_total:
                    stats_total[k] += st[k]
                logs_by_location.setdefault(spec.location, []).append(tok("log", seed, spec.name))
                bar.advance(task)
        for fh in handles.values():
            fh.write("\n]\n")
    finally:
        stack.close()
    for k, recs in global_tables(preset, logs_by_location).items():
        _write_json(tables_dir / f"{k}.json", recs)
    _write_json(tmp / "maps" / "prediction" / "prediction_scenes.json", prediction)
    side = tmp / SIDE_DIR
    _write_json(side / "violations.json", violations)
    _write_json(side / "signal_phases.json", phases)
    n_samples = sum(sim_config(preset, seed, s.name).n_samples for s in preset.scenes)
    elapsed = time.time() - t_start
    world = {
        "preset": preset.name,
        "seed": seed,
        "generator_version": GENERATOR_VERSION,
        "version": preset.version,
        "config_hash": config_hash(preset, seed),
        "pred_stride": preset.pred_stride,
        "annot_radius_m": preset.annot_radius_m,
        "scenes": [
            {
                "name": s.name,
                "location": s.location,
                "city": city_of(s.location),
                "split": s.split,
                "token": tok("scene", seed, s.name),
            }
            for s in preset.scenes
        ],
        "counts": {"scenes": len(preset.scenes), "samples": n_samples, **stats_total},
        "drive_side": {loc: build_map(loc).drive for loc in LOCATIONS},
        "generation_seconds": round(elapsed, 2),
        "workers": workers,
    }
    _write_json(side / "world.json", world)  # written last: its presence marks a complete world
    return WorldSummary(
        "",
        preset.name,
        preset.version,
        seed,
        len(preset.scenes),
        n_samples,
        stats_total["annotations"],
        stats_total["prediction_tokens"],
        stats_total["violations"],
        round(elapsed, 2),
    )


def _progress(enabled: bool):
    return counting_progress("scenes", enabled)


def _dead_siblings(out: Path, kind: str) -> list[Path]:
    """``.<out>.<kind>-<pid>-<hex>`` siblings of ``out`` whose process is gone (oldest name first)."""
    dead = []
    for p in sorted(out.parent.glob(f".{out.name}.{kind}-*")):
        try:
            pid = int(p.name.rsplit("-", 2)[-2])
        except (ValueError, IndexError):
            continue
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            dead.append(p)
        except PermissionError:
            pass
    return dead


def _clean_stale(out: Path) -> None:
    """Clean up after earlier runs on the same target that died (dead pids only): remove their
    partial outputs (``.partial-*``) and the previous worlds they had moved aside (``.old-*``);
    a run killed between its two renames left ``out`` missing and the previous world in
    ``.old-*``: that one is renamed back onto ``out`` first."""
    for p in _dead_siblings(out, "partial"):
        shutil.rmtree(p, ignore_errors=True)
    old = _dead_siblings(out, "old")
    if old and not out.exists():
        with sigint.held():
            old.pop().rename(out)
    for p in old:
        shutil.rmtree(p, ignore_errors=True)


def _publish(tmp: Path, out: Path) -> None:
    """Rename the complete world ``tmp`` onto ``out``, with SIGINT held throughout.

    ``out`` missing: one rename. ``out`` present (``--force``): two renames (``out`` to a hidden
    ``.<out>.old-<pid>-<hex>``, then ``tmp`` to ``out``), then the old world is removed. If the
    second rename fails, the old world is renamed back and the error raised; if the process dies
    between the two, the next run on ``out`` renames it back (:func:`_clean_stale`). So ``out``
    holds the old world or the new one, never a mix, though for a moment it may be missing. A
    Ctrl-C during the publish is dropped: once it is done, the new world is complete and in
    place (or the old one is back and the error raised)."""
    pushed = sigint.hold()
    try:
        old = None
        if out.exists():
            old = out.parent / f".{out.name}.old-{os.getpid()}-{uuid.uuid4().hex[:8]}"
            out.rename(old)
        try:
            tmp.rename(out)
        except BaseException:
            if old is not None:
                old.rename(out)
            raise
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    finally:
        if pushed:
            sigint.restore()


def generate_world(
    out: Path | str | None,
    preset: str = "mini",
    seed: int = 0,
    force: bool = False,
    workers: int | None = None,
    progress: bool = False,
    scene_limit: int | None = None,
) -> WorldSummary:
    """Generate the world of ``preset`` into ``out``, published only when complete.

    Everything is written into a hidden sibling directory (``.<out>.partial-<pid>-<hex>``) which
    is renamed onto ``out`` only when complete, so an interrupted run never leaves a dataset the
    devkit would read. A new ``out`` is one rename; replacing one (``force``) is two, with
    SIGINT held, see :func:`_publish`: ``out`` ends up holding the old world or the new one,
    never a mix. ``scene_limit`` keeps only the first N scenes of the preset (quick checks; the
    scenes that are kept are identical to the full preset's). The output is byte-identical for
    any ``workers``, except the ``workers`` and ``generation_seconds`` fields of world.json.
    """
    out = Path(out) if out is not None else None
    if out is not None and str(out).strip() != "":
        _clean_stale(out)  # first: a previous world it puts back must be --force'd like any other
    out = check_target(out, preset, force)
    p = get_preset(preset)
    if scene_limit is not None:
        p = replace(p, scenes=p.scenes[: max(1, int(scene_limit))])
    workers = max(1, min(int(workers if workers is not None else (os.cpu_count() or 1)), len(p.scenes)))
    tmp = out.parent / f".{out.name}.partial-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    tmp.mkdir()
    try:
        summary = write_world(tmp, p, seed, workers, progress)
        _publish(tmp, out)
    except BaseException:
        with sigint.held():  # a second Ctrl-C must not leave half of it behind
            shutil.rmtree(tmp, ignore_errors=True)
        raise
    summary.out = str(out)
    return summary
