"""`pipeline.predict_input.prediction_input`: a model input built from a devkit token and a
dataroot is the one `shift-label build` stored for that sample, and the predictor gives it the
same prediction."""

from __future__ import annotations

import json

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch

from model import load_predictor
from pipeline.predict_input import PredictionInputError, prediction_input
from tests.model.training.helpers import train_tiny_shift


@pytest.fixture(scope="module")
def predictor(mini_artifacts, tmp_path_factory):
    run = tmp_path_factory.mktemp("predict-input-run")
    train_tiny_shift(mini_artifacts, run, "eval.calibrate=none", preset="smoke")
    return load_predictor(run)


def test_the_input_of_a_built_sample_is_the_stored_one(predictor, mini_artifacts, mini_world):
    ds = predictor.dataset("test")
    rows = np.arange(min(6, len(ds)))
    t = pq.read_table(mini_artifacts / "samples.parquet").to_pydict()
    by_idx = {si: i for i, si in enumerate(t["sample_idx"])}
    idx = ds.sample_idx[rows]
    tokens = [t["token"][by_idx[int(si)]] for si in idx]
    x = prediction_input(str(mini_world), "v1.0-mini", tokens, raster=predictor.raster)
    batch = ds.batch(rows)
    stored = (batch.image.permute(0, 2, 3, 1) * 255.0).round().to(torch.uint8).numpy()
    assert np.array_equal(x.image, stored)
    np.testing.assert_array_equal(x.state, batch.state.numpy())
    want_pose = np.array([[t[c][by_idx[int(si)]] for c in ("x", "y", "yaw")] for si in idx])
    np.testing.assert_array_equal(x.pose, want_pose)
    assert list(x.state_nan_mask) == [t["state_nan_mask"][by_idx[int(si)]] for si in idx]

    a = predictor.predict_arrays(x.image, x.state, pose=x.pose, seed=1)
    b = predictor.predict_dataset(ds, rows, seed=1)
    torch.testing.assert_close(a.probs, b.probs, rtol=1e-5, atol=1e-7)
    torch.testing.assert_close(a.trajectories_global, b.trajectories_global)
    assert a.top_k_compliance is None and b.top_k_compliance is not None


def test_bad_tokens_and_rasters_are_refused(predictor, mini_world):
    with pytest.raises(PredictionInputError, match="not an annotation"):
        prediction_input(str(mini_world), "v1.0-mini", ["nope_nope"], raster=predictor.raster)
    with pytest.raises(PredictionInputError, match="no nuScenes tables"):
        prediction_input(str(mini_world), "v1.0-trainval", ["a_b"], raster=predictor.raster)
    with pytest.raises(PredictionInputError, match="unknown keys"):
        prediction_input(str(mini_world), "v1.0-mini", ["a_b"], raster={**predictor.raster, "zoom": 2})
    with pytest.raises(ValueError, match="the run's rasters are"):
        predictor.predict_arrays(np.zeros((1, 7, 7, 3), np.uint8), np.zeros((1, 3), np.float32))
    assert json.dumps(predictor.raster)  # plain JSON, as the manifest holds it
