"""`shift-label build` end to end on the mini world: the contract, resume, rule changes, bad input."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pyarrow.dataset as pads
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from pipeline.cli.label import app
from pipeline.labelling import job
from pipeline.labelling.anchors import closest_anchor
from pipeline.labelling.job import BuildConfig, build
from pipeline.labelling.manifest import BuildError
from pipeline.labelling.schema import ARTIFACT_SCHEMA_VERSION, LABELS_SCHEMA, SAMPLES_SCHEMA
from pipeline.rulekit.loader import DEFAULT_RULES_DIR

LIMIT = 12  # tokens per split in the quick builds
CHUNK = 4


def _cfg(world, out, **kw) -> BuildConfig:
    base = dict(
        dataroot=str(world), version="v1.0-mini", out=str(out), rules_dir=str(DEFAULT_RULES_DIR),
        raster="test", anchors_k=6, workers=0, limit=LIMIT, chunk_size=CHUNK, quiet=True,
    )
    base.update(kw)
    return BuildConfig(**base)


def _labels(ds: Path) -> dict[tuple[str, str], dict]:
    """{(split, rule): {sample_idx: compliant tuple}} of a dataset dir."""
    t = pads.dataset(ds / "labels", format="parquet", partitioning="hive").to_table()
    out: dict[tuple[str, str], dict] = {}
    for row in t.to_pylist():
        key = (row["split"], row["rule"])
        assert row["sample_idx"] not in out.setdefault(key, {}), "duplicate label row"
        out[key][row["sample_idx"]] = tuple(row["compliant"])
    return out


@pytest.fixture(scope="module")
def quick_build(mini_world, tmp_path_factory):
    out = tmp_path_factory.mktemp("quick")
    return build(_cfg(mini_world, out)), out


def test_mini_artifacts_follow_the_contract(mini_artifacts):
    ds = mini_artifacts
    m = json.loads((ds / "manifest.json").read_text())
    assert m["schema_version"] == ARTIFACT_SCHEMA_VERSION and m["dataset_id"] == ds.name
    assert {r["id"] for r in m["rules"]} == {"drivable_area", "red_light", "right_of_way", "pedestrian_crossing"}
    assert m["rule_sets"]["drivability"] == ["drivable_area"]
    k = m["anchors"]["K"]
    anchors = np.load(ds / "anchors.npy")
    assert anchors.shape == (k, 12, 2) and anchors.dtype == np.float32

    samples = pq.read_table(ds / "samples.parquet")
    assert samples.schema.equals(SAMPLES_SCHEMA)
    n = samples.num_rows
    assert samples.column("sample_idx").to_pylist() == list(range(n))
    assert sum(m["counts"]["samples"].values()) == n and m["counts"]["samples"]["val"] > 0
    # mini val role = whole mini_train scenes; test role = mini_val.
    rows = samples.select(["split", "role", "scene_name"]).to_pylist()
    val_scenes = {r["scene_name"] for r in rows if r["role"] == "val"}
    assert all(r["split"] == "mini_train" for r in rows if r["role"] in ("train", "val"))
    assert all(r["role"] == "val" for r in rows if r["scene_name"] in val_scenes)
    assert all(r["role"] == "test" for r in rows if r["split"] == "mini_val")

    # GT class = brute-force closest anchor by mean point-wise L2.
    fut = np.asarray(samples.column("future").to_pylist(), np.float32).reshape(n, 12, 2)
    cls, dist = closest_anchor(fut, anchors)
    np.testing.assert_array_equal(samples.column("gt_class").to_numpy(), cls)
    i = np.arange(0, n, max(1, n // 20))
    brute = np.linalg.norm(anchors[None] - fut[i, None], axis=-1).mean(-1).argmin(1)
    np.testing.assert_array_equal(cls[i], brute)

    # Raster rows referenced by samples exist and are the preset's shape.
    rf = samples.column("raster_file").to_pylist()
    rr = samples.column("raster_row").to_pylist()
    shards = {f: np.load(ds / "rasters" / f, mmap_mode="r") for f in set(rf)}
    assert all(s.shape[1:] == (32, 32, 3) and s.dtype == np.uint8 for s in shards.values())
    assert all(r < shards[f].shape[0] for f, r in zip(rf, rr, strict=True))
    assert sum(s.shape[0] for s in shards.values()) == n

    # Labels: one row per (sample, rule) unless the failures table says why not.
    failures = pq.read_table(ds / "failures.parquet").to_pylist()
    labels = _labels(ds)
    t = pq.read_table(next((ds / "labels").rglob("*.parquet")))
    assert t.schema.equals(LABELS_SCHEMA)
    split_of = samples.column("split").to_pylist()
    for rule in m["rule_sets"]["drivability"] + m["rule_sets"]["stop"]:
        got = sum(len(labels.get((s, rule), {})) for s in ("mini_train", "mini_val"))
        missing = {f["token"] for f in failures if f["rule"] == rule}
        assert got + len(missing) == n, rule
        for (s, r), rows_ in labels.items():
            if r == rule:
                assert all(split_of[idx] == s and len(mask) == k for idx, mask in rows_.items())


def test_stats_cli_prints_tables(mini_artifacts):
    res = CliRunner().invoke(app, ["stats", "--artifacts", str(mini_artifacts)])
    assert res.exit_code == 0, res.output
    for word in ("Compliant-anchor rate", "ground-truth anchor violates", "drivable_area", "red_light", "(unified)", "boston"):
        assert word in res.output


def test_stats_numbers_match_numpy(mini_artifacts):
    from pipeline.labelling.stats import compute_stats

    tabs = compute_stats(mini_artifacts)
    labels = pads.dataset(mini_artifacts / "labels", format="parquet", partitioning="hive").to_table()
    samples = pq.read_table(mini_artifacts / "samples.parquet")
    gt = samples.column("gt_class").to_numpy()
    rows = [r for r in labels.to_pylist() if r["rule"] == "drivable_area" and r["split"] == "mini_train"]
    expect = np.mean([not r["compliant"][gt[r["sample_idx"]]] for r in rows])
    cols, got = tabs["informativeness"]
    hit = [g for g in got if g[0] == "drivable_area" and g[1] == "mini_train"]
    assert hit and hit[0][3] == pytest.approx(expect, abs=1e-4)


def test_stats_rule_set_rows_are_the_and_over_each_manifest_set(mini_artifacts):
    """`shift-label stats`: one ``(set <name>)`` row per split for every set of the manifest."""
    from pipeline.labelling.stats import compute_stats

    m = json.loads((mini_artifacts / "manifest.json").read_text())
    gt = pq.read_table(mini_artifacts / "samples.parquet").column("gt_class").to_numpy()
    labels = _labels(mini_artifacts)
    _, rows = compute_stats(mini_artifacts)["informativeness"]
    got = {(r[0], r[1]): (r[2], r[3]) for r in rows}
    assert {name for name, _ in got if name.startswith("(set ")} == {f"(set {s})" for s in m["rule_sets"]}
    for name, ids in m["rule_sets"].items():
        for split in ("mini_train", "mini_val"):
            ok: dict[int, bool] = {}
            for rid in ids:
                for idx, mask in labels.get((split, rid), {}).items():
                    ok[idx] = ok.get(idx, True) and mask[gt[idx]]
            n, rate = got[(f"(set {name})", split)]
            assert n == len(ok) and rate == pytest.approx(np.mean([not v for v in ok.values()]), abs=1e-4)


def test_a_new_rule_set_reaches_the_manifest_and_a_changed_set_is_never_served_stale(mini_world, tmp_path,
                                                                                      monkeypatch):
    """A rule approved in the new-rule set is grouped after the paper's sets; re-approving the same
    bytes in another set keeps the dataset id (it hashes code, not sets), so the published
    manifest is refused as stale (one line), and re-assembled without relabelling once deleted."""
    from pipeline.rulekit.loader import write_rule
    from pipeline.rulekit.rule_sets import NEW_RULE_SET

    monkeypatch.setenv("SHIFT_KEYS_DIR", str(tmp_path.parent / f"{tmp_path.name}-keys"))
    rules = tmp_path / "rules"
    shutil.copytree(DEFAULT_RULES_DIR, rules)
    code = '"""Every anchor complies."""\n\n\ndef check(ctx):\n    return ctx.all_compliant()\n'
    prov = {"source": "hand-written", "author": "t", "approved_by": "t"}
    write_rule(rules, "always_ok", code, {"text": "Anything goes.", "rule_set": NEW_RULE_SET, "provenance": prov})
    out = tmp_path / "out"
    first = build(_cfg(mini_world, out, rules_dir=str(rules)))
    sets = first.manifest["rule_sets"]
    assert list(sets) == ["drivability", "stop", "generated"] and sets["generated"] == ["always_ok"]
    assert sets["stop"] == ["pedestrian_crossing", "red_light", "right_of_way"]
    assert {"id": "always_ok", "rule_set": "generated"}.items() <= next(
        r for r in first.manifest["rules"] if r["id"] == "always_ok").items()

    write_rule(rules, "always_ok", code, {"text": "Anything goes.", "rule_set": "stop", "provenance": prov})
    with pytest.raises(BuildError, match="always_ok 'generated' -> 'stop'") as e:
        build(_cfg(mini_world, out, rules_dir=str(rules)))
    assert f"delete {first.dataset_dir}" in str(e.value) and "\n" not in str(e.value)
    before = _labels(first.dataset_dir)
    shutil.rmtree(first.dataset_dir)
    specs = []
    real = job.run_chunk
    monkeypatch.setattr(job, "run_chunk", lambda spec: (specs.append(spec), real(spec))[1])
    second = build(_cfg(mini_world, out, rules_dir=str(rules)))
    assert second.dataset_id == first.dataset_id and not specs  # nothing relabelled
    assert second.manifest["rule_sets"] == {"drivability": ["drivable_area"],
                                            "stop": ["always_ok", "pedestrian_crossing", "red_light", "right_of_way"]}
    assert _labels(second.dataset_dir) == before


def test_resume_after_a_kill_matches_a_clean_build(mini_world, quick_build, tmp_path, monkeypatch):
    clean, _ = quick_build
    out = tmp_path / "killed"
    calls = {"n": 0}
    real = job.run_chunk

    def dying(spec):
        calls["n"] += 1
        if calls["n"] > 3:
            raise KeyboardInterrupt("simulated kill")
        return real(spec)

    monkeypatch.setattr(job, "run_chunk", dying)
    with pytest.raises(KeyboardInterrupt):
        build(_cfg(mini_world, out))
    assert not list(out.glob("ds-*/manifest.json")), "an interrupted build must not look complete"
    monkeypatch.setattr(job, "run_chunk", real)
    # Also lose one finished part's marker (a worker died after writing the part).
    markers = sorted((out / "cache").rglob("labels/**/*.done.json"))
    assert markers
    markers[0].unlink()
    resumed = build(_cfg(mini_world, out))
    assert resumed.chunks_skipped >= 2 and resumed.chunks_run < resumed.chunks_run + resumed.chunks_skipped
    assert resumed.dataset_id == clean.dataset_id
    assert _labels(resumed.dataset_dir) == _labels(clean.dataset_dir)
    again = build(_cfg(mini_world, out))  # idempotent: nothing to do
    assert again.chunks_run == 0 and _labels(again.dataset_dir) == _labels(clean.dataset_dir)


def test_changed_rule_relabels_only_that_rule(mini_world, tmp_path, monkeypatch):
    rules = tmp_path / "rules"
    shutil.copytree(DEFAULT_RULES_DIR, rules)
    out = tmp_path / "out"
    first = build(_cfg(mini_world, out, rules_dir=str(rules)))
    # Re-approve a modified red_light (new content, new pinned hash, a signed approval: a hand
    # re-hash of the .toml is refused by the loader).
    from pipeline.rulekit.loader import read_meta, write_rule

    # keys outside the workspace that holds rules/ (a key beside the rules is not trusted)
    monkeypatch.setenv("SHIFT_KEYS_DIR", str(tmp_path.parent / f"{tmp_path.name}-keys"))
    py = rules / "red_light.py"
    py.write_text(py.read_text() + "\n# reviewed again\n")
    meta = read_meta(rules / "red_light.toml")
    write_rule(rules, "red_light", py.read_bytes(),
               {"text": meta["text"], "rule_set": meta["rule_set"], "provenance": meta["provenance"]})
    specs = []
    real = job.run_chunk
    monkeypatch.setattr(job, "run_chunk", lambda spec: (specs.append(spec), real(spec))[1])
    second = build(_cfg(mini_world, out, rules_dir=str(rules)))
    assert second.dataset_id != first.dataset_id
    assert specs and all(s.raster is None and [r for r, _ in s.rules_todo] == ["red_light"] for s in specs)
    a, b = _labels(first.dataset_dir), _labels(second.dataset_dir)
    assert a == b  # a comment does not change any label
    assert (first.dataset_dir / "manifest.json").exists()  # the earlier dataset is untouched


def test_corrupt_cached_part_is_a_clear_error(mini_world, tmp_path):
    out = tmp_path / "out"
    first = build(_cfg(mini_world, out))
    part = sorted((out / "cache").rglob("labels/**/part-*.parquet"))[0]
    part.write_bytes(b"not parquet")
    shutil.rmtree(first.dataset_dir)
    with pytest.raises(BuildError, match="corrupt cached part"):
        build(_cfg(mini_world, out))
    assert not list(out.glob("ds-*"))


def test_cli_build_prints_the_dataset_dir(mini_world, tmp_path):
    out = tmp_path / "cli"
    res = CliRunner().invoke(app, [
        "build", "--dataroot", str(mini_world), "--version", "v1.0-mini", "--out", str(out),
        "--rules", "drivable_area,pedestrian_crossing", "--raster", "test", "--anchors-k", "4",
        "--workers", "0", "--limit", "8", "--quiet",
    ])
    assert res.exit_code == 0, res.output
    ds = Path(res.output.strip().splitlines()[-1])
    m = json.loads((ds / "manifest.json").read_text())
    assert [r["id"] for r in m["rules"]] == ["drivable_area", "pedestrian_crossing"] and m["anchors"]["K"] == 4


def _cli_fails(args: list[str], out: Path, *needles: str) -> None:
    res = CliRunner().invoke(app, ["build", *args, "--out", str(out), "--raster", "test", "--workers", "0", "--quiet"])
    assert res.exit_code != 0
    text = res.output
    assert "error:" in text and all(n in text for n in needles), text
    assert "Traceback" not in text
    assert not out.exists() or not any(out.iterdir()), "bad input must leave nothing behind"


def test_bad_dataroot_and_version(mini_world, tmp_path):
    _cli_fails(["--dataroot", str(tmp_path / "nope"), "--version", "v1.0-mini"], tmp_path / "o1", "does not exist")
    _cli_fails(["--dataroot", str(mini_world), "--version", "v1.0-trainval"], tmp_path / "o2", "v1.0-trainval", "--version")
    _cli_fails(["--dataroot", str(mini_world), "--version", "v2.0"], tmp_path / "o3", "unknown --version")


def test_corrupt_map_json(mini_world, tmp_path):
    world = tmp_path / "world"
    shutil.copytree(mini_world, world)
    victim = sorted((world / "maps" / "expansion").glob("*.json"))[0]
    victim.write_text(victim.read_text()[:100])
    _cli_fails(["--dataroot", str(world), "--version", "v1.0-mini"], tmp_path / "o", "corrupt map JSON", victim.name)


def test_tampered_rule_is_refused(mini_world, tmp_path):
    rules = tmp_path / "rules"
    shutil.copytree(DEFAULT_RULES_DIR, rules)
    py = rules / "drivable_area.py"
    py.write_text(py.read_text() + "\nX = 1  # edited after approval\n")
    _cli_fails(["--dataroot", str(mini_world), "--version", "v1.0-mini", "--rules-dir", str(rules)], tmp_path / "o", "drivable_area", "hash")


def test_labels_do_not_depend_on_the_number_of_workers(mini_world, quick_build, tmp_path):
    """A real 2-worker LocalCluster gives exactly the serial labels (and the same dataset id)."""
    serial, _ = quick_build
    dask = build(_cfg(mini_world, tmp_path / "dask", workers=2))
    assert dask.dataset_id == serial.dataset_id
    assert _labels(dask.dataset_dir) == _labels(serial.dataset_dir)
    a = np.concatenate([np.load(p) for p in sorted((serial.dataset_dir / "rasters").glob("*.npy"))])
    b = np.concatenate([np.load(p) for p in sorted((dask.dataset_dir / "rasters").glob("*.npy"))])
    np.testing.assert_array_equal(a, b)


def test_a_worker_that_cannot_load_the_inputs_stops_the_build_naming_it(tmp_path):
    """The warm-up runs on every worker before any chunk; its failure is one BuildError that
    names the worker and the fix (the same paths on every worker)."""
    from pipeline.labelling.job import ChunkSpec, _warm_workers

    class Future:
        def result(self):
            raise FileNotFoundError("Database version not found: /data/sets/nuscenes/v1.0-trainval")

    class Client:
        submitted: list = []

        def scheduler_info(self):
            return {"workers": {"tcp://10.0.0.7:40311": {}}}

        def submit(self, fn, *args, **kw):
            self.submitted.append(kw["workers"])
            return Future()

    spec = ChunkSpec(split="train", shard=0, dataroot="/data/sets/nuscenes", version="v1.0-trainval",
                     base_dir=str(tmp_path), rules_dir=str(DEFAULT_RULES_DIR), sample_idx=(), tokens=(),
                     raster=None, rules_todo=())
    client = Client()
    with pytest.raises(BuildError, match=r"tcp://10\.0\.0\.7:40311.*Database version not found.*same paths"):
        _warm_workers(client, spec)
    assert client.submitted == [["tcp://10.0.0.7:40311"]]


def test_shutdown_filter_drops_only_the_benign_heartbeat_record():
    """Before closing its LocalCluster the build filters the worker's heartbeat-race ERROR
    (dask/distributed#7105) and nothing else, not even the other heartbeat error."""
    import logging

    def record(msg: str) -> logging.LogRecord:
        return logging.LogRecord("distributed.worker", logging.ERROR, __file__, 1, msg, None, None)

    assert not job._drop_heartbeat_error(record("Failed to communicate with scheduler during heartbeat."))
    assert job._drop_heartbeat_error(record("Unexpected exception during heartbeat. Closing worker."))
    assert job._drop_heartbeat_error(record("Compute Failed"))


def test_warm_up_loads_the_inputs_once_and_only_the_maps_the_build_needs(mini_world, quick_build):
    """warm_worker fills the worker cache the chunks read (devkit, rules, anchors) and indexes
    only the locations it is given: a one-city build does not load the other city's maps."""
    from pipeline.labelling.job import ChunkSpec, warm_worker
    from pipeline.rulekit.loader import load_rules

    _, out = quick_build
    base = next((out / "cache").glob("base-*"))
    rules = tuple((r.id, r.sha256) for r in load_rules(DEFAULT_RULES_DIR))
    spec = ChunkSpec(dataroot=str(mini_world), version="v1.0-mini", split="mini_train", shard=0, sample_idx=(),
                     tokens=(), base_dir=str(base), rules_dir=str(DEFAULT_RULES_DIR), rules_todo=rules, raster=None)
    job._WORKER_STATE.clear()
    try:
        assert warm_worker(spec, ("boston-seaport",)) == os.getpid()
        state = job._WORKER_STATE[(str(mini_world), "v1.0-mini")]
        assert set(state["builder"].map_indexes) == {"boston-seaport"}
        assert state["anchors"][str(base)].shape[1:] == (12, 2)
        executor = next(iter(state["rules"].values()))  # warm, confined rule processes
        assert list(executor.procs) == [rid for rid, _ in rules]
        assert all(p.alive() and "seccomp" in p.layers for p in executor.procs.values())
    finally:
        for ex in job._WORKER_STATE.get((str(mini_world), "v1.0-mini"), {}).get("rules", {}).values():
            ex.close()
        job._WORKER_STATE.clear()


def _rule_processes_of_this_process() -> set[int]:
    """Live children of this process running ``pipeline.confine.child``."""
    me, found = os.getpid(), set()
    for d in filter(str.isdigit, os.listdir("/proc")):
        try:
            stat = Path(f"/proc/{d}/stat").read_text().rsplit(")", 1)[1].split()
            if int(stat[1]) == me and stat[0] != "Z" and b"pipeline.confine" in Path(f"/proc/{d}/cmdline").read_bytes():
                found.add(int(d))
        except (OSError, ValueError, IndexError):
            pass
    return found


def test_a_serial_build_stops_its_rule_processes(mini_world, tmp_path, monkeypatch):
    """The serial build runs the rule processes under the caller's process; none outlives build(),
    whether it succeeds or stops on an error (a notebook calling build() in a loop must not pile
    them up)."""
    before = _rule_processes_of_this_process()
    build(_cfg(mini_world, tmp_path / "a", limit=8))
    assert _rule_processes_of_this_process() - before == set()

    def chunk_dies(spec):  # after warm_worker started the rule processes
        assert _rule_processes_of_this_process() - before, "the rule processes were not running"
        raise RuntimeError("simulated chunk failure")

    monkeypatch.setattr(job, "run_chunk", chunk_dies)
    with pytest.raises(RuntimeError, match="simulated chunk failure"):
        build(_cfg(mini_world, tmp_path / "b", limit=8))
    assert _rule_processes_of_this_process() - before == set()


def test_dataset_id_hashes_the_settings_that_are_off_their_defaults():
    """The id covers every content-changing setting; those at their defaults are left out, so a
    default build keeps the id it had before the settings were hashed (pinned below)."""
    from dataclasses import replace

    from pipeline.labelling.manifest import dataset_id
    from pipeline.labelling.plan import content_settings

    args = ({"version": "v1.0-mini", "tables": "t", "maps": "m"}, "a" * 64,
            [("red_light", "s"), ("drivable_area", "d")], {"preset": "cpu"})
    default = BuildConfig(dataroot="d", version="v1.0-mini", out="o")
    assert content_settings(default, None) == {}
    assert dataset_id(*args, content_settings(default, None)) == dataset_id(*args) == "ds-9e5857839c81"
    for change in ({"limit": 100}, {"seed": 1}, {"chunk_size": 32}, {"anchors_k": 64},
                   {"max_cover": 100}, {"standstill_anchor": False}):
        settings = content_settings(replace(default, **change), None)
        assert settings == change and dataset_id(*args, settings) != dataset_id(*args)
    assert content_settings(replace(default, anchors_pkl="a/epsilon_4.pkl"), "f" * 64) == {"anchors_pkl": "f" * 64}
    # where and how a build runs is not content
    assert content_settings(replace(default, workers=2, scheduler="tcp://h:1", rules_dir="x", quiet=True,
                                    max_rule_failures=0.5), None) == {}


def test_a_build_with_other_content_settings_is_a_dataset_of_its_own(mini_world, tmp_path):
    """--limit and --chunk-size change the samples (which tokens; each one's raster shard and
    row), not the anchors: such a build gets its own id and is built, never answered with the
    earlier dataset as "already built". A fixed anchor set (--anchors-pkl) keeps the anchors'
    bytes equal across the builds (beside the inputs, they alone used to decide the id)."""
    import pickle

    t = np.arange(1, 13, dtype=np.float32) * 0.5
    lattice = [np.stack([np.zeros(12, np.float32), v * t], axis=-1) for v in range(6)]  # straight ahead
    pkl = tmp_path / "lattice.pkl"
    pkl.write_bytes(pickle.dumps(lattice))
    out = tmp_path / "out"
    kw = dict(rules=("drivable_area",), anchors_pkl=str(pkl))
    first = build(_cfg(mini_world, out, **kw))
    fewer = build(_cfg(mini_world, out, limit=LIMIT // 2, **kw))
    assert fewer.dataset_id != first.dataset_id and fewer.chunks_run > 0
    assert fewer.manifest["config"]["limit"] == LIMIT // 2
    assert sum(fewer.manifest["counts"]["samples"].values()) < sum(first.manifest["counts"]["samples"].values())
    wider = build(_cfg(mini_world, out, chunk_size=2 * CHUNK, **kw))
    assert wider.dataset_id not in (first.dataset_id, fewer.dataset_id) and wider.chunks_run > 0
    assert max(pq.read_table(wider.dataset_dir / "samples.parquet").column("raster_row").to_pylist()) == 2 * CHUNK - 1
    again = build(_cfg(mini_world, out, **kw))  # the first settings again: that dataset, already built
    assert again.dataset_id == first.dataset_id and again.chunks_run == 0
