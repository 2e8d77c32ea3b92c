"""Predictions in the nuScenes prediction challenge's format, for the devkit's own evaluation.

``export_nuscenes(run_dir, path)`` writes, for every sample of a role (default ``test``), one
record of the devkit's ``nuscenes.eval.prediction.data_classes.Prediction.serialize()``::

    {"instance": <instance token>, "sample": <sample token>,
     "prediction": [k][12][2]  the top-k anchors in the GLOBAL frame (metres, 2 Hz, 6 s),
     "probabilities": [k]      their calibrated probabilities, most probable first}

Global, because the devkit's ``compute_metrics`` compares them with
``PredictHelper.get_future_for_agent(..., in_agent_frame=False)``. ``k`` is at most 25 (the
devkit's ``MAX_NUMBER_OF_MODES``); the default 10 is the largest k of the challenge config
(``predict_2020_icra.json``: MinADE/MinFDE/MissRate at k = 1, 5, 10, and OffRoadRate, which
counts every exported mode, so it depends on k). The probabilities are those of
:func:`model.load_predictor` (the run's validation-fitted temperature) for the given seed.

Scoring it with the devkit is on the pipeline side (``model`` does not import the devkit):
``shift-label devkit-eval --predictions FILE --dataroot DIR --version V``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import torch

from model.runtime import atomic_write_text

__all__ = ["MAX_MODES", "export_nuscenes"]

#: The devkit's limit on modes per prediction (``data_classes.MAX_NUMBER_OF_MODES``).
MAX_MODES = 25


def export_nuscenes(run_dir: str | Path, path: str | Path, *, role: str = "test", top_k: int = 10,
                    seed: int = 0, batch_size: int = 256, artifacts: str | Path | None = None,
                    device: str | None = None, progress=None) -> dict[str, Any]:
    """Write the run's predictions for ``role`` to ``path`` (JSON list, atomically); returns a
    summary (path, count, k, temperature, seed). ``progress(done, total)`` is called per batch."""
    from model.config import ConfigError  # a bad flag: the CLI's one-line refusal
    from model.data.dataset import sample_columns
    from model.predictor import load_predictor

    if not 1 <= top_k <= MAX_MODES:
        raise ConfigError(f"--top-k must be in 1..{MAX_MODES} (the devkit's limit on modes), got {top_k}")
    p = load_predictor(run_dir, device=device, artifacts=artifacts, eval_seed=seed)
    if top_k > p.num_anchors:
        raise ConfigError(f"--top-k {top_k} is more than the run's {p.num_anchors} anchors")
    ds = p.dataset(role, rules=())
    # tokens and poses read once (predict_dataset would re-read the poses for every batch)
    cols = sample_columns(ds.root, ds.sample_idx, ("instance_token", "sample_token", "x", "y", "yaw"))
    pose = torch.from_numpy(np.stack([cols["x"], cols["y"], cols["yaw"]], 1).astype(np.float64))
    records: list[dict[str, Any]] = []
    for start in range(0, len(ds), batch_size):
        rows = np.arange(start, min(start + batch_size, len(ds)))
        pred = p.predict(ds.batch(rows), seed=seed, top_k=top_k, pose=pose[rows])
        traj = pred.trajectories_global.numpy()
        probs = pred.top_k_probs.double().numpy()
        for j, r in enumerate(rows):
            records.append({"instance": str(cols["instance_token"][r]), "sample": str(cols["sample_token"][r]),
                            "prediction": traj[j].tolist(), "probabilities": probs[j].tolist()})
        if progress is not None:
            progress(int(rows[-1]) + 1, len(ds))
    atomic_write_text(Path(path), json.dumps(records, separators=(",", ":")))
    return {"path": str(path), "count": len(records), "top_k": top_k, "role": role, "seed": seed,
            "temperature": p.temperature, "temperature_source": p.temperature_source}
