"""A model input for any prediction token of a nuScenes dataroot, built as `shift-label build`
builds a sample: for predicting samples that were never labelled (a new dataroot, another split).

    from pipeline.predict_input import prediction_input
    from model import load_predictor

    p = load_predictor("data/runs/shift")
    x = prediction_input("data/worlds/mini", "v1.0-mini", ["<instance>_<sample>", ...],
                         raster=p.raster)                 # the run's dataset's raster config
    pred = p.predict_arrays(x.image, x.state, pose=x.pose, seed=0)

The raster is the one of the run's artifacts (``manifest.json`` ``raster``: preset, renderer,
extents), drawn by the same renderer; the state is the devkit's ``PredictHelper`` velocity,
acceleration and heading-change rate with NaN as 0 (``state_nan_mask`` says which), exactly as
``samples.parquet`` holds them; the pose is the annotation's (x, y, yaw). For a built sample the
arrays are identical to the dataset's (tests/pipeline/test_predict_input.py).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields

import numpy as np

__all__ = ["PredictionInput", "PredictionInputError", "prediction_input"]


class PredictionInputError(ValueError):
    """A token that is not a prediction sample of the dataroot, or a raster config it cannot draw."""


@dataclass(frozen=True)
class PredictionInput:
    """B samples' model input (arrays, no torch).

    Attributes:
        tokens: the B ``"<instance_token>_<sample_token>"`` prediction tokens.
        image: uint8 [B, H, W, 3] agent-centric BEV rasters (RGB), as ``rasters/*.npy``.
        state: float32 [B, 3] velocity, acceleration, yaw rate (NaN replaced by 0.0).
        state_nan_mask: int8 [B] bit 0 velocity was NaN, bit 1 acceleration, bit 2 yaw rate.
        pose: float64 [B, 3] (x, y, yaw) of the agent in the global frame.
        location: [B] map name of each sample.
    """

    tokens: tuple[str, ...]
    image: np.ndarray
    state: np.ndarray
    state_nan_mask: np.ndarray
    pose: np.ndarray
    location: tuple[str, ...]


def _raster_config(raster):
    from pipeline.labelling.raster_config import RasterConfig

    if isinstance(raster, RasterConfig):
        return raster
    if not isinstance(raster, Mapping):
        raise PredictionInputError(f"raster must be a RasterConfig or a manifest's raster dict, got {type(raster).__name__}")
    names = {f.name for f in fields(RasterConfig)}
    unknown = sorted(set(raster) - names)
    if unknown:
        raise PredictionInputError(f"raster config has unknown keys {unknown}; pass the manifest's 'raster' entry")
    try:
        return RasterConfig(**raster)
    except TypeError as e:
        raise PredictionInputError(f"raster config is incomplete ({e}); pass the manifest's 'raster' entry") from None


def prediction_input(dataroot: str, version: str, tokens: Sequence[str], *, raster) -> PredictionInput:
    """The model input of ``tokens`` on ``dataroot`` (see the module docstring); ``raster`` is a
    :class:`~pipeline.labelling.raster_config.RasterConfig` or the ``raster`` dict of a dataset manifest."""
    from nuscenes.eval.common.utils import quaternion_yaw
    from pyquaternion import Quaternion

    from pipeline.devkit import load_devkit
    from pipeline.labelling.raster import make_rasterizer
    from pipeline.labelling.samples import sanitize_state

    cfg = _raster_config(raster)
    tokens = tuple(str(t) for t in tokens)
    if not tokens:
        raise PredictionInputError("no tokens given")
    from pathlib import Path

    if not (Path(dataroot) / version).is_dir():
        raise PredictionInputError(f"no nuScenes tables at {Path(dataroot) / version}: pass the dataroot that holds "
                                   f"{version}/ and maps/, and its --version")
    nusc, helper = load_devkit(str(dataroot), version)
    rasterizer = make_rasterizer(helper, cfg)
    images, vel, acc, yr, poses, locations = [], [], [], [], [], []
    for token in tokens:
        inst, sep, samp = token.partition("_")
        try:
            if not sep:
                raise ValueError("not of the form <instance_token>_<sample_token>")
            ann = helper.get_sample_annotation(inst, samp)
        except (KeyError, ValueError) as e:
            raise PredictionInputError(f"token {token!r} is not an annotation of {dataroot}/{version} ({e}); pass "
                                       "prediction tokens of this dataroot (get_prediction_challenge_split)") from None
        images.append(np.asarray(rasterizer.render(inst, samp), dtype=np.uint8))
        vel.append(helper.get_velocity_for_agent(inst, samp))
        acc.append(helper.get_acceleration_for_agent(inst, samp))
        yr.append(helper.get_heading_change_rate_for_agent(inst, samp))
        poses.append((float(ann["translation"][0]), float(ann["translation"][1]),
                      float(quaternion_yaw(Quaternion(ann["rotation"])))))
        scene = nusc.get("scene", nusc.get("sample", samp)["scene_token"])
        locations.append(nusc.get("log", scene["log_token"])["location"])
    v, a, w, mask = sanitize_state(vel, acc, yr)
    return PredictionInput(tokens=tokens, image=np.stack(images), state=np.stack([v, a, w], 1).astype(np.float32),
                           state_nan_mask=mask, pose=np.asarray(poses, dtype=np.float64), location=tuple(locations))
