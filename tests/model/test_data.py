"""ArtifactDataset over a tiny artifact directory written per ARTIFACTS.md."""

import json
import subprocess
import sys

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch

from model.api import Batch
from model.data import (
    ARTIFACT_SCHEMA_VERSION,
    ArtifactDataset,
    ArtifactError,
    ArtifactSchemaError,
    make_loader,
)
from tests.fixtures.tiny_artifacts import write_tiny_artifacts


def test_reads_roles_labels_and_rasters(tiny_artifacts):
    root = tiny_artifacts
    samples = pq.read_table(root / "samples.parquet").to_pydict()
    ds = ArtifactDataset(root, role="train", rules="unified")
    assert len(ds) == sum(r == "train" for r in samples["role"])
    assert ds.rule_names == ["drivable_area", "red_light", "right_of_way", "pedestrian_crossing"]
    assert ds.anchors.shape == (6, 12, 2) and ds.anchors.dtype == torch.float32
    b = ds.__getitems__([3, 0, 7])
    assert isinstance(b, Batch)
    assert b.image.shape == (3, 3, 16, 16) and b.image.dtype == torch.float32
    assert b.rule_labels.shape == (3, 4, 6) and b.rule_labels.dtype == torch.bool
    for row, i in enumerate([3, 0, 7]):
        idx = int(ds.sample_idx[i])
        assert int(b.sample_idx[row]) == idx
        raster = np.load(root / "rasters" / samples["raster_file"][idx])[samples["raster_row"][idx]]
        np.testing.assert_allclose(b.image[row].permute(1, 2, 0).numpy(), raster / 255.0, atol=1e-7)
        assert int(b.gt_class[row]) == samples["gt_class"][idx]
        np.testing.assert_allclose(b.future[row].numpy().reshape(-1), samples["future"][idx], atol=0)
        assert bool(b.city_is_boston[row]) == (samples["city"][idx] == "boston")
        for j, rule in enumerate(ds.rule_names):
            part = pq.read_table(root / "labels" / f"split={samples['split'][idx]}" / f"rule={rule}").to_pydict()
            assert b.rule_labels[row, j].tolist() == part["compliant"][part["sample_idx"].index(idx)]
    assert ArtifactDataset(root, role="train", rules="stop").rule_names == ["red_light", "right_of_way", "pedestrian_crossing"]
    assert ArtifactDataset(root, role="test", rules=["drivable_area"]).rule_labels.shape[1] == 1
    assert ArtifactDataset(root, role="val").rule_labels.shape[1] == 0


def test_filters_fraction_and_city_are_seeded(tiny_artifacts):
    full = ArtifactDataset(tiny_artifacts, role="train")
    a = ArtifactDataset(tiny_artifacts, role="train", fraction=0.5, seed=1)
    b = ArtifactDataset(tiny_artifacts, role="train", fraction=0.5, seed=1)
    c = ArtifactDataset(tiny_artifacts, role="train", fraction=0.5, seed=2)
    assert len(a) == round(0.5 * len(full))
    assert np.array_equal(a.sample_idx, b.sample_idx) and not np.array_equal(a.sample_idx, c.sample_idx)
    assert a.data_hash == b.data_hash != c.data_hash
    bos = ArtifactDataset(tiny_artifacts, role="train", city="boston")
    assert bos.city_is_boston.all() and 0 < len(bos) < len(full)
    assert len(ArtifactDataset(tiny_artifacts, role="train", city="singapore-onenorth")) == len(full) - len(bos)


def test_loader_batches_with_workers_are_deterministic(tiny_artifacts):
    ds = ArtifactDataset(tiny_artifacts, role="train", rules="drivability")
    runs = []
    for workers in (0, 2, 0):
        order = torch.cat([b.sample_idx for b in make_loader(ds, batch_size=7, shuffle=True, num_workers=workers, seed=3)])
        runs.append(order)
    assert torch.equal(runs[0], runs[1]) and torch.equal(runs[0], runs[2])
    assert sorted(runs[0].tolist()) == sorted(ds.sample_idx.tolist())
    batches = list(make_loader(ds, batch_size=7, shuffle=False, seed=0))
    assert [len(b) for b in batches] == [7, 7, 7, 7, 2]  # no drop_last: every sample is seen


def test_missing_labels_mask_drop_error(tmp_path):
    root = write_tiny_artifacts(tmp_path / "ds", drop_labels=[(0, "red_light"), (2, "drivable_area")])
    ds = ArtifactDataset(root, role="train", rules="unified")
    i0 = int(np.flatnonzero(ds.sample_idx == 0)[0])
    assert ds.rule_mask[i0].tolist() == [True, False, True, True]
    assert ds.rule_labels[i0, 1].all()
    b = ds.__getitems__([i0])
    assert b.rule_mask.shape == (1, 4) and not bool(b.rule_mask.all())
    dropped = ArtifactDataset(root, role="train", rules="unified", missing_labels="drop")
    assert len(dropped) == len(ds) - 2 and 0 not in dropped.sample_idx
    with pytest.raises(ArtifactError, match="no label"):
        ArtifactDataset(root, role="train", rules="unified", missing_labels="error")


def test_schema_mismatch_and_missing_manifest_fail_clearly(tmp_path):
    root = write_tiny_artifacts(tmp_path / "ds-new", n=10, schema_version=ARTIFACT_SCHEMA_VERSION + 1)
    with pytest.raises(ArtifactSchemaError) as e:
        ArtifactDataset(root)
    msg = str(e.value)
    assert f"schema_version {ARTIFACT_SCHEMA_VERSION + 1}" in msg and f"version {ARTIFACT_SCHEMA_VERSION}" in msg
    assert "shift-label build" in msg
    with pytest.raises(ArtifactError, match="ds-new"):  # <out> given: points at the dataset dir inside
        ArtifactDataset(tmp_path)
    (root / "manifest.json").unlink()
    with pytest.raises(ArtifactError, match="incomplete"):
        ArtifactDataset(root)
    (root / "manifest.json").write_text("{not json")
    with pytest.raises(ArtifactError, match="not valid JSON"):
        ArtifactDataset(root)


def test_corrupt_files_and_unknown_rules_fail_clearly(tmp_path):
    root = write_tiny_artifacts(tmp_path / "ds", n=10)
    with pytest.raises(ArtifactError, match="not in this build"):
        ArtifactDataset(root, rules=["speed_limit"])
    (root / "samples.parquet").write_bytes(b"PAR1 garbage")
    with pytest.raises(ArtifactError, match="samples.parquet"):
        ArtifactDataset(root)
    root2 = write_tiny_artifacts(tmp_path / "ds2", n=10)
    np.save(root2 / "anchors.npy", np.zeros((6, 12, 2), np.float32))
    with pytest.raises(ArtifactError, match="sha256"):
        ArtifactDataset(root2)
    root3 = write_tiny_artifacts(tmp_path / "ds3", n=10)
    (root3 / "rasters" / "mini_train-00000.npy").unlink()
    with pytest.raises(ArtifactError, match="raster shard"):
        ArtifactDataset(root3)
    m = json.loads((root3 / "manifest.json").read_text())
    assert m["schema_version"] == ARTIFACT_SCHEMA_VERSION


def test_model_package_never_imports_pipeline_or_devkit():
    code = ("import sys, model.network, model.heads, model.losses, model.priors, model.data, model.backbones, "
            "model.spectral_norm; bad = [m for m in sys.modules if m.split('.')[0] in ('pipeline', 'nuscenes')]; "
            "assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], check=True)
