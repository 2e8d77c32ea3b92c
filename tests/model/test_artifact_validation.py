"""`model.data.validate`: every breach of ARTIFACTS.md is caught at open, as one line naming the
file, what is wrong and the fix; `shift-train` turns it into exit status 2."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from model.cli import app
from model.data import ArtifactDataset, ArtifactInvalid, validate_artifacts
from model.data import validate as validate_mod
from tests.fixtures.tiny_artifacts import write_tiny_artifacts

from .training.helpers import TINY


@pytest.fixture(scope="module")
def pristine(tmp_path_factory) -> Path:
    return write_tiny_artifacts(tmp_path_factory.mktemp("pristine") / "ds", n=30)


@pytest.fixture
def art(pristine, tmp_path) -> Path:
    import shutil

    return Path(shutil.copytree(pristine, tmp_path / "ds"))


def _set_column(path: Path, name: str, values: pa.Array | None, field: pa.Field | None = None) -> None:
    t = pq.read_table(path)
    i = t.schema.get_field_index(name)
    if values is None:
        t = t.remove_column(i)
    else:
        t = t.set_column(i, field or pa.field(name, values.type), values)
    pq.write_table(t, path)


def _rewrite(path: Path, fn: Callable[[pa.Table], pa.Table]) -> None:
    pq.write_table(fn(pq.read_table(path)), path)


def _manifest(root: Path, fn: Callable[[dict], None]) -> None:
    m = json.loads((root / "manifest.json").read_text())
    fn(m)
    (root / "manifest.json").write_text(json.dumps(m))


def _label_part(root: Path, split: str = "mini_train", rule: str = "drivable_area") -> Path:
    return root / "labels" / f"split={split}" / f"rule={rule}" / "part-00000.parquet"


def _expect(root: Path, file: str, *needles: str) -> str:
    validate_mod.clear_cache()
    with pytest.raises(ArtifactInvalid) as e:
        ArtifactDataset(root, role="train", rules="unified")
    msg = str(e.value)
    assert "\n" not in msg, msg
    assert file in msg and "shift-label build" in msg and f"delete {root}" in msg, msg
    for n in needles:
        assert n in msg, msg
    return msg


def test_a_pristine_directory_passes_and_is_validated_once(art, monkeypatch):
    validate_mod.clear_cache()
    s = validate_artifacts(art, json.loads((art / "manifest.json").read_text()))
    assert s.n_samples == 30 and s.num_anchors == 6 and s.raster_px == 16
    assert s.label_rows == {r: 30 for r in ("drivable_area", "red_light", "right_of_way", "pedestrian_crossing")}
    calls = []
    monkeypatch.setattr(validate_mod._Validator, "run", lambda self: calls.append(1) or s)
    ArtifactDataset(art, role="train", rules="unified")
    ArtifactDataset(art, role="val", rules="unified")
    assert calls == []  # cached: unchanged files are not re-validated
    _manifest(art, lambda m: m.update(created_utc="later"))  # a touched file is
    ArtifactDataset(art, role="val")
    assert calls == [1]


# --- samples.parquet --------------------------------------------------------------------------

def test_duplicate_rows(art):
    _rewrite(art / "samples.parquet", lambda t: pa.concat_tables([t, t.slice(3, 1)]))
    _expect(art, "samples.parquet", "duplicate")


def test_duplicate_sample_idx(art):
    idx = np.arange(30, dtype=np.int32)
    idx[5] = 4
    _set_column(art / "samples.parquet", "sample_idx", pa.array(idx))
    _expect(art, "samples.parquet", "duplicate sample_idx 4")


def test_duplicate_token(art):
    tok = [f"inst{i:04d}_samp{i:04d}" for i in range(30)]
    tok[7] = tok[2]
    _set_column(art / "samples.parquet", "token", pa.array(tok))
    _expect(art, "samples.parquet", "duplicate token", tok[2])


def test_sample_idx_not_row_numbers(art):
    _set_column(art / "samples.parquet", "sample_idx", pa.array(np.arange(30, dtype=np.int32) + 100))
    _expect(art, "samples.parquet", "sample_idx must be the row numbers 0..29")


def test_wrong_column_type(art):
    t = pq.read_table(art / "samples.parquet")
    _set_column(art / "samples.parquet", "velocity", pc.cast(t["velocity"], pa.float64()).combine_chunks())
    _expect(art, "samples.parquet", "velocity is float64, expected float32")


def test_missing_column(art):
    _set_column(art / "samples.parquet", "scene_name", None)
    _expect(art, "samples.parquet", "lacks the column(s) ['scene_name']")


def test_future_of_the_wrong_fixed_size(art):
    t = pq.read_table(art / "samples.parquet")
    flat = pc.list_flatten(t["future"]).to_numpy().reshape(30, 24)[:, :22].reshape(-1)
    _set_column(art / "samples.parquet", "future", pa.FixedSizeListArray.from_arrays(pa.array(flat), 22))
    _expect(art, "samples.parquet", "future is fixed_size_list<float32, 22>, expected fixed_size_list<float32, 24>")


def test_nulls_nan_future_and_vocabularies(art):
    t = pq.read_table(art / "samples.parquet")
    roles = t["role"].to_pylist()
    roles[0] = None
    _set_column(art / "samples.parquet", "role", pa.array(roles, pa.string()))
    _expect(art, "samples.parquet", "null values", "role")
    roles[0] = "training"
    _set_column(art / "samples.parquet", "role", pa.array(roles, pa.string()))
    _expect(art, "samples.parquet", "role has value(s) 'training'")
    roles[0] = "train"
    _set_column(art / "samples.parquet", "role", pa.array(roles, pa.string()))
    fut = pc.list_flatten(t["future"]).to_numpy().copy()
    fut[3] = np.nan
    _set_column(art / "samples.parquet", "future", pa.FixedSizeListArray.from_arrays(pa.array(fut), 24))
    _expect(art, "samples.parquet", "NaN/inf in 1 row")


def test_gt_class_outside_the_anchors(art):
    gt = pq.read_table(art / "samples.parquet")["gt_class"].to_numpy().copy()
    gt[0] = 6
    _set_column(art / "samples.parquet", "gt_class", pa.array(gt.astype(np.int16)))
    _expect(art, "samples.parquet", "gt_class outside [0, 6)")


def test_counts_in_the_manifest(art):
    _manifest(art, lambda m: m["counts"]["samples"].update(train=99))
    _expect(art, "samples.parquet", "counts.samples", "train: 18 rows vs 99")


# --- anchors / K ------------------------------------------------------------------------------

def test_k_disagreement_between_manifest_anchors_and_labels(art):
    _manifest(art, lambda m: m["anchors"].update(K=7))
    _expect(art, "anchors.npy", "K = 6", "anchors.K = 7")


def test_anchors_json_k(art):
    meta = json.loads((art / "anchors.json").read_text())
    (art / "anchors.json").write_text(json.dumps({**meta, "K": 5}))
    _expect(art, "anchors.json", "K = 5")


def test_truncated_anchors(art):
    data = (art / "anchors.npy").read_bytes()
    (art / "anchors.npy").write_bytes(data[:-8])
    _expect(art, "anchors.npy", "truncated")


def test_label_lists_of_another_k(art):
    p = _label_part(art)
    t = pq.read_table(p)
    comp = pa.array([row[:5] for row in t["compliant"].to_pylist()], pa.list_(pa.bool_()))
    _set_column(p, "compliant", comp)
    _expect(art, "rule=drivable_area", "compliant has length(s) 5, expected K = 6")


# --- labels -----------------------------------------------------------------------------------

def test_label_table_with_the_wrong_schema(art):
    p = _label_part(art, rule="red_light")
    t = pq.read_table(p)
    _set_column(p, "n_compliant", pc.cast(t["n_compliant"], pa.int32()).combine_chunks())
    _expect(art, "rule=red_light", "n_compliant is int32, expected int16")
    _set_column(p, "n_compliant", None)
    _expect(art, "rule=red_light", "lacks the column(s) ['n_compliant']")


def test_label_compliant_of_another_value_type(art):
    p = _label_part(art)
    t = pq.read_table(p)
    comp = pa.array([[int(x) for x in row] for row in t["compliant"].to_pylist()], pa.list_(pa.int8()))
    _set_column(p, "compliant", comp)
    _expect(art, "rule=drivable_area", "compliant is list<int8>, expected list<bool>")


def test_label_content(art):
    p = _label_part(art)
    t = pq.read_table(p)
    n = t["n_compliant"].to_numpy().copy()
    n[0] += 1
    _set_column(p, "n_compliant", pa.array(n.astype(np.int16)))
    _expect(art, "rule=drivable_area", "n_compliant disagrees with compliant")


def test_duplicate_label_rows_across_shards(art):
    p = _label_part(art)
    pq.write_table(pq.read_table(p).slice(0, 2), p.with_name("part-00001.parquet"))
    _expect(art, "rule=drivable_area", "duplicate label rows for sample_idx")


def test_label_of_a_sample_of_another_split_or_token(art):
    p = _label_part(art, split="mini_val")
    t = pq.read_table(p)
    idx = t["sample_idx"].to_numpy().copy()
    idx[0] = 0  # a mini_train sample
    _set_column(p, "sample_idx", pa.array(idx))
    _expect(art, "split=mini_val", "belong to another split")
    idx[0] = t["sample_idx"].to_numpy()[0]
    _set_column(p, "sample_idx", pa.array(idx))
    tok = t["token"].to_pylist()
    tok[1] = "someone_else"
    _set_column(p, "token", pa.array(tok))
    _expect(art, "split=mini_val", "token disagrees with samples.parquet")


def test_labels_of_an_unknown_rule_or_misplaced_parts(art):
    d = art / "labels" / "split=mini_train" / "rule=speed_limit"
    d.mkdir()
    pq.write_table(pq.read_table(_label_part(art)), d / "part-00000.parquet")
    _expect(art, "rule=speed_limit", "manifest.json does not list")
    import shutil

    shutil.rmtree(d)
    pq.write_table(pq.read_table(_label_part(art)), art / "labels" / "stray.parquet")
    _expect(art, "stray.parquet", "split=<split>/rule=<rule_id>")


# --- raster shards ----------------------------------------------------------------------------

def test_truncated_raster_shard_is_caught_at_open(art):
    shard = art / "rasters" / "mini_train-00001.npy"
    data = shard.read_bytes()
    shard.write_bytes(data[: len(data) - 100])
    msg = _expect(art, "mini_train-00001.npy", "truncated")
    assert "10 rows of 16x16x3" in msg


def test_raster_shard_shape_dtype_against_the_manifest(art):
    shard = art / "rasters" / "mini_train-00000.npy"
    np.save(shard, np.zeros((10, 16, 16, 3), np.float32))
    _expect(art, "mini_train-00000.npy", "float32", "expected uint8 [n, 16, 16, 3]")
    np.save(shard, np.zeros((10, 16, 16, 3), np.uint8))
    _manifest(art, lambda m: m["raster"].update(size_px=32))
    _expect(art, "mini_train-00000.npy", "raster.size_px = 32")


def test_raster_row_beyond_its_shard(art):
    np.save(art / "rasters" / "mini_train-00000.npy", np.zeros((4, 16, 16, 3), np.uint8))
    _expect(art, "samples.parquet", "raster_row 9 is beyond shard mini_train-00000.npy (4 rows)")


# --- manifest / failures ----------------------------------------------------------------------

def test_manifest_structure(art):
    _manifest(art, lambda m: m["rule_sets"].update(stop=["red_light", "nope"]))
    _expect(art, "manifest.json", "'rule_sets' names rules ['nope']")
    _manifest(art, lambda m: (m["rule_sets"].update(stop=["red_light"]), m["raster"].pop("size_px")))
    _expect(art, "manifest.json", "raster.size_px")


def test_failures_table_schema(art):
    pq.write_table(pa.table({"token": ["a"], "stage": ["rule"]}), art / "failures.parquet")
    _expect(art, "failures.parquet", "lacks the column(s)")


# --- shift-train: exit 2, one line ------------------------------------------------------------

@pytest.mark.parametrize("breach", ["duplicate_rows", "wrong_type", "label_schema", "truncated_raster", "raster_dtype"])
def test_shift_train_refuses_with_one_line_and_status_2(art, tmp_path, breach):
    if breach == "duplicate_rows":
        _rewrite(art / "samples.parquet", lambda t: pa.concat_tables([t, t.slice(0, 1)]))
    elif breach == "wrong_type":
        t = pq.read_table(art / "samples.parquet")
        _set_column(art / "samples.parquet", "raster_row", pc.cast(t["raster_row"], pa.int64()).combine_chunks())
    elif breach == "label_schema":
        _rewrite(_label_part(art), lambda t: t.drop_columns(["active"]))
    elif breach == "truncated_raster":
        shard = art / "rasters" / "mini_val-00000.npy"
        shard.write_bytes(shard.read_bytes()[:200])
    else:
        np.save(art / "rasters" / "mini_val-00000.npy", np.zeros((6, 16, 16, 3), np.int16))
    validate_mod.clear_cache()
    sets = [x for s in TINY for x in ("--set", s)]
    res = CliRunner().invoke(app, ["run", "-a", str(art), "-o", str(tmp_path / "run"), "-m", "shift", *sets])
    assert res.exit_code == 2, res.output
    out = res.output.strip()
    assert out.startswith("error:") and "Traceback" not in out and len(out.splitlines()) == 1, out
    assert "shift-label build" in out
    if breach == "raster_dtype":  # square brackets survive the console (not taken as markup)
        assert "int16 [6, 16, 16, 3], expected uint8 [n, 16, 16, 3]" in out, out
    assert not (tmp_path / "run").exists()  # refused before anything was written
