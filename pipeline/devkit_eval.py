"""Score nuScenes prediction-challenge JSON with the devkit's own evaluation.

``score_predictions`` runs ``nuscenes.eval.prediction.compute_metrics`` with a devkit config
(default ``predict_2020_icra.json``: MinADEK / MinFDEK / MissRateTopK_2 at k = 1, 5, 10, the
miss tolerance 2 m, and OffRoadRate), against ``PredictHelper`` on ``dataroot``, exactly as the devkit's
``compute_metrics.main`` does, and returns the devkit's nested result flattened to
``{"MinADEK@5": ..., "MissRateTopK_2@5": ..., "OffRoadRate": ...}`` (metric@k for the per-k metrics; the RowMean
aggregator). The predictions come from ``shift-train export --format nuscenes`` or any other
model: records of ``Prediction.serialize()`` (instance, sample, prediction [modes, 12, 2] in the
global frame, probabilities [modes]).

OffRoadRate rasterises the drivable area of all four maps at 10 px/m when the config loads (about
9 s and 3 GB, measured with devkit 1.2.0); ``offroad=False`` leaves it out.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

__all__ = ["DEFAULT_CONFIG", "DevkitEvalError", "score_predictions"]

DEFAULT_CONFIG = "predict_2020_icra.json"


class DevkitEvalError(ValueError):
    """Bad predictions, dataroot or config: the message names the file and the fix."""


def _read_predictions(path: Path) -> list[dict[str, Any]]:
    try:
        records = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise DevkitEvalError(f"--predictions {path} does not exist: write it with `shift-train export RUN "
                              "--format nuscenes`") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise DevkitEvalError(f"--predictions {path} is not readable JSON ({type(e).__name__}: {e}); "
                              "export it again with `shift-train export`") from None
    if not isinstance(records, list) or not records:
        raise DevkitEvalError(f"--predictions {path} must be a non-empty JSON list of prediction records "
                              "(instance, sample, prediction, probabilities)")
    from nuscenes.eval.prediction.data_classes import Prediction

    for i, r in enumerate(records):
        try:
            Prediction.deserialize(r)
        except (KeyError, TypeError, ValueError) as e:
            raise DevkitEvalError(f"--predictions {path}: record {i} is not a devkit prediction "
                                  f"({type(e).__name__}: {' '.join(str(e).split())})") from None
    return records


def _check_records(records: list[dict[str, Any]], path: Path, steps: int) -> None:
    """What the devkit's Prediction does not check: [modes, steps, 2] trajectories at 2 Hz over
    the config's horizon, finite values, probabilities, one record per (instance, sample)."""
    import numpy as np

    seen: set[tuple[str, str]] = set()
    for i, r in enumerate(records):
        pred, prob = np.asarray(r["prediction"], dtype=np.float64), np.asarray(r["probabilities"], dtype=np.float64)
        where = f"--predictions {path}: record {i} ({r['instance']}_{r['sample']})"
        if pred.shape[1:] != (steps, 2):
            raise DevkitEvalError(f"{where} has trajectories of shape {list(pred.shape[1:])}, the config needs "
                                  f"[{steps}, 2] (x, y at 2 Hz over {steps // 2} s, global frame)")
        if not (np.isfinite(pred).all() and np.isfinite(prob).all()) or (prob < 0).any():
            raise DevkitEvalError(f"{where} holds non-finite coordinates or probabilities, or negative ones")
        key = (r["instance"], r["sample"])
        if key in seen:
            raise DevkitEvalError(f"{where} repeats an earlier record's (instance, sample): one record per agent "
                                  "and sample, or the metrics count it twice")
        seen.add(key)


def _flatten(results: dict[str, dict[str, list[float]]], config) -> dict[str, float]:
    ks = {m.name: list(getattr(m, "k_to_report", [])) for m in config.metrics}
    flat: dict[str, float] = {}
    for name, by_agg in results.items():
        values = by_agg.get("RowMean", next(iter(by_agg.values())))
        values = list(values) if hasattr(values, "__iter__") else [values]
        if ks.get(name):
            for k, v in zip(ks[name], values, strict=True):
                flat[f"{name}@{k}"] = float(v)
        else:
            flat[name] = float(values[0])
    return flat


def _load_config(config_name: str, helper, offroad: bool):
    """The devkit's ``load_prediction_config``, reading the JSON itself so that a config without
    OffRoadRate never builds its masks; ``config_name`` is a file of the devkit's configs folder
    or a path to one of the same form."""
    import nuscenes.eval.prediction as prediction_pkg
    from nuscenes.eval.prediction.config import PredictionConfig

    path = Path(config_name)
    if not path.is_file():
        path = Path(prediction_pkg.__file__).parent / "configs" / config_name
    try:
        cfg = json.loads(path.read_text(encoding="utf-8"))
        if not offroad:
            cfg["metrics"] = [m for m in cfg["metrics"] if m.get("name") != "OffRoadRate"]
        return PredictionConfig.deserialize(cfg, helper)
    except FileNotFoundError:
        raise DevkitEvalError(f"--config {config_name}: neither a file nor a config of the devkit's "
                              f"nuscenes/eval/prediction/configs (e.g. {DEFAULT_CONFIG})") from None
    except (OSError, UnicodeDecodeError, ValueError, KeyError, TypeError) as e:
        raise DevkitEvalError(f"--config {path} is not a devkit prediction config ({type(e).__name__}: {e})") from None


def score_predictions(predictions: str | Path, dataroot: str | Path, version: str,
                      config_name: str = DEFAULT_CONFIG, *, offroad: bool = True) -> dict[str, Any]:
    """The devkit's metrics of the predictions in ``predictions`` (see the module docstring):
    ``{"metrics": {name@k: value}, "count": n, "config": config_name, "raw": devkit's nested dict}``."""
    path, root = Path(predictions), Path(dataroot)
    if not (root / version).is_dir():
        raise DevkitEvalError(f"no nuScenes tables at {root / version}: pass --dataroot (the folder holding "
                              f"{version}/ and maps/) and --version of the dataset the predictions are for")
    records = _read_predictions(path)
    from nuscenes.eval.prediction.compute_metrics import compute_metrics

    from pipeline.devkit import load_devkit

    _, helper = load_devkit(root, version)
    tokens = {(r["instance"], r["sample"]) for r in records}
    known = {(a["instance_token"], a["sample_token"]) for a in helper.data.sample_annotation}
    missing = sorted(tokens - known)
    if missing:
        raise DevkitEvalError(f"--predictions {path}: {len(missing)} of {len(tokens)} (instance, sample) pairs are "
                              f"not annotations of {root / version} (e.g. {missing[0][0]}_{missing[0][1]}): "
                              "pass the --dataroot/--version the run's artifacts were built from")
    config = _load_config(config_name, helper, offroad)
    _check_records(records, path, steps=int(round(config.seconds * 2)))
    raw = compute_metrics(records, helper, config)
    raw = json.loads(json.dumps(raw, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o)))
    flat = _flatten(raw, config)
    bad = [k for k, v in flat.items() if not math.isfinite(v)]
    if bad:
        raise DevkitEvalError(f"the devkit returned non-finite {bad} for {path}: check the predictions' coordinates")
    return {"metrics": flat, "count": len(records), "config": config_name, "raw": raw}
