"""Use a trained run from Python: calibrated, seeded predictions in the agent and global frames.

    from model import load_predictor

    p = load_predictor("data/runs/shift")          # the --out folder of `shift-train run`
    ds = p.dataset("test")                         # the run's artifacts, its rules, one role
    pred = p.predict_dataset(ds, [0, 1, 2], seed=0)  # rows of ds; or p.predict(batch, seed=0)
    pred.probs                # [B, K] calibrated probabilities over the K anchors
    pred.top_k                # [B, k] anchor indices, most probable first
    pred.trajectories         # [B, k, T, 2] those anchors in the agent frame (metres)
    pred.trajectories_global  # [B, k, T, 2] in the global (map) frame, when the pose is known
    pred.epistemic, pred.aleatoric   # [B] the head's uncertainty (model.heads.predictive)
    pred.top_k_compliance     # [B, R, k] the rule labels of the top-k anchors (None without rules)

``predict`` is the evaluation path of ``shift-train evaluate`` (same head call, same seeding): for
a seed, its probabilities are those the run's metrics were computed from, whatever the batch
size, thread count or process (tests/model/test_predictor.py). The temperature is the one the
run's evaluation fitted on its validation role (``eval/metrics.json`` ``posthoc_temperature``),
fitted anew the same way when the run has not been evaluated, or None with
``eval.calibrate = "none"`` (``probs`` are then the raw probabilities); ``probs_raw`` is the
distribution before it.

Frames: the agent frame is the devkit's (``PredictHelper.get_future_for_agent(in_agent_frame=
True)``): the agent at the origin heading along +y. A point ``q`` of it is ``R(yaw - pi/2) q + (x,
y)`` in the global frame, with ``(x, y, yaw)`` the agent's pose (samples.parquet; yaw from the
annotation's quaternion), which is ``nuscenes.prediction.helper.convert_local_coords_to_global``.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from model.api import Batch
from model.config import Config

__all__ = ["Prediction", "Predictor", "agent_to_global", "load_predictor"]


def agent_to_global(points: torch.Tensor, pose: torch.Tensor) -> torch.Tensor:
    """Agent-frame points ``[B, ..., 2]`` to the global frame, for poses ``[B, 3]`` = (x, y, yaw):
    ``R(yaw - pi/2) q + (x, y)`` (the devkit's convert_local_coords_to_global), in float64."""
    p = points.to(torch.float64)
    pose = pose.to(torch.float64)
    shape = (pose.shape[0],) + (1,) * (p.dim() - 2)
    angle = (pose[:, 2] - math.pi / 2).reshape(shape)
    c, s = torch.cos(angle), torch.sin(angle)
    x = c * p[..., 0] - s * p[..., 1] + pose[:, 0].reshape(shape)
    y = s * p[..., 0] + c * p[..., 1] + pose[:, 1].reshape(shape)
    return torch.stack([x, y], -1)


@dataclass(frozen=True)
class Prediction:
    """One batch's prediction. B samples, K anchors, k = ``top_k``, T = 12 steps, R rules.

    Attributes:
        probs: [B, K] calibrated probabilities (after the temperature), rows sum to 1.
        probs_raw: [B, K] the head's predictive distribution before the temperature.
        top_k: [B, k] int64 anchor indices by decreasing ``probs``.
        top_k_probs: [B, k] their calibrated probabilities.
        trajectories: [B, k, T, 2] the top-k anchors in the agent frame (metres).
        trajectories_global: [B, k, T, 2] float64 in the global frame, or None without a pose.
        epistemic: [B] epistemic uncertainty (HetSNGP/SNGP: the GP variance; 0 for CoverNet).
        aleatoric: [B] aleatoric uncertainty (HetSNGP: E_f H[E_eps softmax], nats).
        rule_names: the rules of ``top_k_compliance``, in order.
        top_k_compliance: [B, R, k] bool, anchor ``top_k[b, j]`` complies with rule r; None when
            the batch carries no rule labels.
        rule_known: [B, R] bool, False where the rule has no label for the sample (it raised at
            labelling): ``top_k_compliance`` means nothing there.
        sample_idx: [B] rows of samples.parquet.
        temperature: the temperature applied (None: none, ``probs`` is ``probs_raw``).
        seed: the seed of the Monte-Carlo passes.
    """

    probs: torch.Tensor
    probs_raw: torch.Tensor
    top_k: torch.Tensor
    top_k_probs: torch.Tensor
    trajectories: torch.Tensor
    trajectories_global: torch.Tensor | None
    epistemic: torch.Tensor
    aleatoric: torch.Tensor
    rule_names: tuple[str, ...]
    top_k_compliance: torch.Tensor | None
    rule_known: torch.Tensor | None
    sample_idx: torch.Tensor
    temperature: float | None
    seed: int


class Predictor:
    """A trained run, ready to predict; made by :func:`load_predictor`.

    Attributes:
        config: the run's resolved config (``config.json``).
        anchors: [K, T, 2] float32 anchor trajectories (agent frame).
        rule_names: the rules of the run's artifacts (manifest order).
        temperature: the temperature applied to ``probs`` (None: ``eval.calibrate = "none"``, the
            raw distribution); ``temperature_source`` says where it came from
            (``"eval/metrics.json"``, ``"fitted on val"``, ``"none"`` or ``"given"``).
        device: where the model runs.
        meta: the checkpoint's own description (model/checkpoint.py), None for an older one.
    """

    def __init__(self, model: nn.Module, config: Config, anchors: torch.Tensor, rule_names: Sequence[str],
                 temperature: float | None, temperature_source: str, device: torch.device, run_dir: Path,
                 manifest: dict | None = None, meta: dict | None = None):
        self.model, self.config, self.anchors = model, config, anchors
        self._manifest, self.meta = dict(manifest or {}), meta
        self.rule_names = tuple(rule_names)
        self.temperature, self.temperature_source = temperature, temperature_source
        self.device, self.run_dir = device, run_dir

    @property
    def num_anchors(self) -> int:
        return int(self.anchors.shape[0])

    def dataset(self, role: str = "test", rules: Sequence[str] | None = None):
        """The run's artifact dataset for ``role`` (``train`` | ``val`` | ``test``) with the rule
        labels of ``rules`` (None, the default: every rule of the manifest, so ``predict`` can report
        the top-k's compliance; ``()``: no rules, no labels read)."""
        from model.data import ArtifactDataset

        names = self.rule_names if rules is None else list(rules)
        return ArtifactDataset(self.config.data.artifacts, role, rules=list(names) or None,
                               fraction=1.0, seed=self.config.run.seed)

    @torch.inference_mode()
    def predict(self, batch: Batch, *, seed: int = 0, top_k: int = 5, pose: torch.Tensor | None = None) -> Prediction:
        """Predict ``batch`` (a :class:`model.api.Batch`, e.g. ``dataset.batch(rows)``).

        Args:
            seed: seed of the Monte-Carlo passes (HetSNGP); the result is a function of (run,
                batch contents, seed), independent of the batch's size and composition.
            top_k: how many anchors to return (1..K).
            pose: [B, 3] (x, y, yaw) global poses for ``trajectories_global``; None leaves it None.
        """
        from model.calibration import apply_temperature
        from model.eval_passes import seeded, seeded_output

        if not 1 <= top_k <= self.num_anchors:
            raise ValueError(f"top_k must be in 1..{self.num_anchors}, got {top_k}")
        if len(batch) == 0:
            raise ValueError("the batch is empty: pass at least one sample")
        b = batch.to(self.device)
        with seeded(seed, self.device):
            out = seeded_output(self.model, b, "multiclass", seed)
        raw = out.probs.float().cpu()
        probs = raw if self.temperature is None else apply_temperature(  # as `shift-train evaluate`
            torch.log_softmax(out.logits.float().cpu(), -1), self.temperature)
        top_p, top = torch.topk(probs, top_k, dim=1)  # sorted, most probable first
        compliance = known = None
        if b.rule_labels is not None and b.rule_labels.shape[1] > 0:
            labels = b.rule_labels.cpu()
            compliance = labels.gather(2, top[:, None, :].expand(-1, labels.shape[1], -1))
            known = (b.rule_mask.cpu() if b.rule_mask is not None
                     else torch.ones(labels.shape[:2], dtype=torch.bool))
        trajectories = self.anchors[top]
        return Prediction(
            probs=probs, probs_raw=raw, top_k=top, top_k_probs=top_p, trajectories=trajectories,
            trajectories_global=None if pose is None else agent_to_global(trajectories, torch.as_tensor(pose)),
            epistemic=out.epistemic.float().cpu(), aleatoric=out.aleatoric.float().cpu(),
            rule_names=self.rule_names if compliance is not None else (), top_k_compliance=compliance,
            rule_known=known, sample_idx=b.sample_idx.cpu(), temperature=self.temperature, seed=int(seed))

    @property
    def raster(self) -> dict:
        """The raster config of the run's artifacts (``manifest.json`` ``raster``): what a new
        input must be drawn with (``pipeline.predict_input.prediction_input(..., raster=)``)."""
        return dict(self._manifest.get("raster", {}))

    def predict_arrays(self, image: np.ndarray, state: np.ndarray, *, pose: np.ndarray | None = None,
                       seed: int = 0, top_k: int = 5) -> Prediction:
        """``predict`` for inputs that are not in a dataset, e.g. built with
        ``pipeline.predict_input.prediction_input``: ``image`` uint8 [B, H, W, 3] rasters drawn with
        :attr:`raster`, ``state`` float32 [B, 3] (velocity, acceleration, yaw rate; NaN as 0),
        ``pose`` [B, 3] (x, y, yaw) for the global frame. No rule labels: no compliance."""
        image = np.asarray(image)
        if image.ndim != 4 or image.shape[-1] != 3 or image.dtype != np.uint8:
            raise ValueError(f"image must be uint8 [B, H, W, 3], got {image.dtype} {list(image.shape)}")
        size = self.raster.get("size_px")
        if size and image.shape[1:3] != (size, size):
            raise ValueError(f"image is {image.shape[1]}x{image.shape[2]} px; the run's rasters are {size}x{size} "
                             f"(preset {self.raster.get('preset')!r}): draw it with Predictor.raster")
        state = np.nan_to_num(np.asarray(state, dtype=np.float32))
        if state.shape != (image.shape[0], 3):
            raise ValueError(f"state must be [B, 3] = [{image.shape[0]}, 3], got {list(state.shape)}")
        b = image.shape[0]
        if b == 0:
            raise ValueError("image holds no sample: pass at least one")
        batch = Batch(image=torch.from_numpy(image).permute(0, 3, 1, 2).float().div_(255.0).contiguous(),
                      state=torch.from_numpy(state), future=torch.zeros(b, self.anchors.shape[1], 2),
                      gt_class=torch.zeros(b, dtype=torch.int64),
                      rule_labels=torch.zeros(b, 0, self.num_anchors, dtype=torch.bool),
                      sample_idx=torch.full((b,), -1, dtype=torch.int64),
                      city_is_boston=torch.zeros(b, dtype=torch.bool))
        return self.predict(batch, seed=seed, top_k=top_k, pose=None if pose is None else torch.as_tensor(pose))

    def predict_dataset(self, dataset, rows: Sequence[int] | np.ndarray, *, seed: int = 0,
                        top_k: int = 5) -> Prediction:
        """``predict`` for rows (positions) of an :meth:`dataset`, with the global frame filled in
        from the samples' poses (samples.parquet x, y, yaw)."""
        from model.data.dataset import sample_columns

        batch = dataset.batch(rows)
        cols = sample_columns(dataset.root, batch.sample_idx.numpy(), ("x", "y", "yaw"))
        pose = (torch.from_numpy(np.stack([cols["x"], cols["y"], cols["yaw"]], 1))
                if len(cols) == 3 else None)
        return self.predict(batch, seed=seed, top_k=top_k, pose=pose)


def _recorded_temperature(run_dir: Path, seed: int | None) -> float | None:
    """The temperature of the run's own evaluation (with ``seed``; None: whatever its seed), if
    it was evaluated so."""
    path = run_dir / "eval" / "metrics.json"
    try:
        m = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    t = m.get("posthoc_temperature") if isinstance(m, dict) else None
    if isinstance(t, (int, float)) and (seed is None or m.get("eval_seed") == seed) and math.isfinite(t) and t > 0:
        return float(t)
    return None


def load_predictor(run_dir: str | Path, *, device: str | None = None, artifacts: str | Path | None = None,
                   temperature: float | None = None, eval_seed: int | None = None) -> Predictor:
    """The selected (best) model of a run directory, calibrated as its evaluation is.

    Args:
        run_dir: the ``--out`` folder of ``shift-train run`` (holds config.json and stage2/best.pt).
        device: ``auto`` | ``cpu`` | ``cuda[:N]`` (default: the run's ``run.device``).
        artifacts: the dataset directory, when it moved since training (same anchors).
        temperature: a temperature to apply instead of the run's (1.0 = raw probabilities).
        eval_seed: the evaluation seed whose fitted temperature is used; None (default): the
            temperature of the run's own evaluation (``eval/metrics.json``, whatever its seed), else
            fitted on validation with seed 0, as ``shift-train evaluate`` would.

    Raises the same one-line errors as the CLI (``TrainingError``, ``ArtifactError``,
    ``ConfigError``) for a missing run, checkpoint or dataset.
    """
    from model.checkpoint import load_trained, read_checkpoint_meta
    from model.eval_passes import load_run_config, validation_log_probs
    from model.runtime import DistInfo, resolve_device
    from model.training.context import Context, open_artifacts

    run_dir = Path(run_dir)
    cfg = load_run_config(run_dir)
    if artifacts is not None:
        cfg.data.artifacts = str(artifacts)
    if device:
        cfg.run.device = device
    manifest = open_artifacts(cfg)
    dev = resolve_device(cfg.run.device)
    anchors = torch.from_numpy(np.load(Path(cfg.data.artifacts) / "anchors.npy")).float()
    # a corrupt checkpoint, another task's, or one trained on other anchors: one TrainingError line
    model = load_trained(cfg, run_dir, dev, int(anchors.shape[0]))
    meta = read_checkpoint_meta(run_dir / "stage2" / "best.pt")
    if temperature is not None:
        t, source = float(temperature), "given"
        if not (math.isfinite(t) and t > 0):
            raise ValueError(f"temperature must be a positive number, got {temperature!r}")
    elif cfg.eval.calibrate != "temperature":
        t, source = None, "none"
    elif (rec := _recorded_temperature(run_dir, eval_seed)) is not None:
        t, source = rec, "eval/metrics.json"
    else:
        from model.calibration import fit_temperature

        ctx = Context(cfg, dev, DistInfo(), None, False)
        t = fit_temperature(*validation_log_probs(ctx, model, cfg, 0 if eval_seed is None else eval_seed))
        source = "fitted on val"
    rules = [r["id"] for r in manifest.get("rules", [])]
    return Predictor(model, cfg, anchors, rules, t, source, dev, run_dir, manifest=manifest, meta=meta)
