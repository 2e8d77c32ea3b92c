"""Labelling's one way to open the nuScenes devkit: the project's devkit shims applied first."""

from __future__ import annotations


def _apply_devkit_shims() -> None:
    try:
        from pipeline import devkit_compat
    except ImportError:  # the shims module ships with the world package
        return
    devkit_compat.apply()


def load_devkit(dataroot: str, version: str):
    """(NuScenes, PredictHelper) with the project's devkit shims applied."""
    _apply_devkit_shims()
    from nuscenes import NuScenes
    from nuscenes.prediction import PredictHelper

    nusc = NuScenes(version=version, dataroot=dataroot, verbose=False)
    return nusc, PredictHelper(nusc)
