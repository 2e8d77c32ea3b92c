"""Input checks of a training run, before anything is written: every numeric setting in its
range (:func:`check_ranges`), a training set of at least two samples per process
(:func:`check_train_size`) and a writable ``--out`` (:func:`check_out_dir`). Each refusal is one
line naming the key or the path and the fix.

The ``model.*`` ranges are those the trunk (``model.config.TRUNK_KEYS``) and the registered heads
(``Head.config_keys``) declare; the other sections' ranges are listed here.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

from model.config import MAX_SEED, Config, ConfigError, model_keys
from model.curves import check_available as check_curves_available
from model.data.schema import ROLES
from model.runtime import os_reason
from model.training.errors import TrainingError

__all__ = ["MAX_INT", "check_out_dir", "check_ranges", "check_train_size"]


def _bad(key: str, want: str, value: Any) -> ConfigError:
    return ConfigError(f"{key} must be {want}, got {value!r}: fix the preset or the --set {key}=... override")


#: The largest value of any other integer setting (torch takes them as C ints).
MAX_INT = 2**31 - 1
#: Where a registry or a fixed vocabulary names the valid values (checked beside the ranges):
#: the roles are the artifact contract's (``model.data.schema.ROLES``).

#: (section, key) -> (test, what it must be) of the run, data and eval sections (the model keys
#: declare their own). Integers are checked as ints, floats must be finite.
_RANGES: dict[tuple[str, str], tuple[Callable[[Any], bool], str]] = {
    ("run", "seed"): (lambda v: 0 <= v <= MAX_SEED, f"in [0, {MAX_SEED}] (2**32 - 1)"),
    ("run", "threads"): (lambda v: v >= 0, ">= 0 (0 = torch's default)"),
    ("data", "fraction"): (lambda v: 0.0 < v <= 1.0, "in (0, 1]"),
    ("data", "batch_size"): (lambda v: v >= 1, ">= 1"),
    ("data", "eval_batch_size"): (lambda v: v >= 1, ">= 1"),
    ("data", "num_workers"): (lambda v: v >= 0, ">= 0"),
    ("data", "raster_px"): (lambda v: v >= 0, ">= 0 (0 = accept the artifacts' size)"),
    ("eval", "n_qualitative"): (lambda v: v >= 0, ">= 0"),
    ("eval", "top_anchors"): (lambda v: v >= 1, ">= 1"),
}
_STAGE_RANGES: dict[str, tuple[Callable[[Any], bool], str]] = {
    "epochs": (lambda v: v >= 1, ">= 1"),
    "lr": (lambda v: v > 0, "> 0"),
    "momentum": (lambda v: 0 <= v < 1, "in [0, 1)"),
    "batch_size": (lambda v: v >= 0, ">= 0 (0 = data.batch_size)"),
    "patience": (lambda v: v >= 1, ">= 1"),
    "temperature": (lambda v: v > 0, "> 0"),
    "lambda_gp": (lambda v: v >= 0, ">= 0"),
    "lambda_nn": (lambda v: v >= 0, ">= 0"),
    "gamma_gp": (lambda v: v > 0, "> 0"),
}


def _range_checks() -> list[tuple[tuple[str, str], Callable[[Any], bool], str]]:
    """Every (key, test, want), in the order the checks run: run, data, model (the declared
    ranges, in config.json's key order), eval, stage1, stage2."""
    table = [((sec, key), test, want) for (sec, key), (test, want) in _RANGES.items()]
    model = [(("model", key), spec.check, spec.want) for key, spec in model_keys().items() if spec.check is not None]
    checks = [c for c in table if c[0][0] in ("run", "data")] + model + [c for c in table if c[0][0] == "eval"]
    for stage in ("stage1", "stage2"):
        for key, (test, want) in _STAGE_RANGES.items():
            if stage == "stage2" and key == "lr":  # 0 = pick from stage2.lr_by_fraction
                test, want = (lambda v: v >= 0), ">= 0 (0 = from stage2.lr_by_fraction)"
            checks.append(((stage, key), test, want))
    return checks


def check_ranges(cfg: Config) -> Config:
    """Every numeric setting in its valid range (negative epochs, batch size 0, lr <= 0, NaN...):
    a :class:`model.config.ConfigError` naming the key, the range and the fix."""
    for (sec, key), test, want in _range_checks():
        obj = getattr(cfg, sec)
        if not hasattr(obj, key):
            continue
        v = getattr(obj, key)
        if isinstance(v, float) and not math.isfinite(v) or not test(v):
            raise _bad(f"{sec}.{key}", want, v)
    for sec in ("run", "data", "model", "stage1", "stage2", "eval"):  # huge integers: C int overflows
        for key, v in vars(getattr(cfg, sec)).items():
            if isinstance(v, int) and not isinstance(v, bool) and (sec, key) != ("run", "seed") and abs(v) > MAX_INT:
                raise _bad(f"{sec}.{key}", f"at most {MAX_INT} (2**31 - 1)", v)
    for stage in ("stage1", "stage2"):  # BatchNorm cannot train on a batch of one sample
        if stage == "stage1" and not cfg.model.uses_prior:
            continue
        if cfg.batch_size(stage) == 1:
            key = f"{stage}.batch_size" if getattr(cfg, stage).batch_size > 0 else "data.batch_size"
            raise _bad(key, ">= 2 (BatchNorm cannot train on a batch of one sample)", 1)
    if cfg.run.tensorboard:
        check_curves_available()
    from model.backbones import list_backbones  # a registry: the names registered

    if cfg.model.backbone not in list_backbones():
        raise _bad("model.backbone", f"one of {', '.join(list_backbones())}", cfg.model.backbone)
    if cfg.eval.role not in ROLES:
        raise _bad("eval.role", f"one of {', '.join(ROLES)}", cfg.eval.role)
    for frac, lr in cfg.stage2.lr_by_fraction.items():
        try:
            ok = 0.0 < float(frac) <= 1.0
        except ValueError:
            ok = False
        if not ok:
            raise _bad("stage2.lr_by_fraction", "keyed by fractions in (0, 1]", frac)
        if not (math.isfinite(lr) and lr > 0):
            raise _bad(f"stage2.lr_by_fraction.{frac}", "> 0", lr)
    return cfg


def check_train_size(cfg: Config) -> int:
    """The number of training samples (the train role of ``cfg.data.train_city``, after
    ``data.fraction``, as :func:`model.training.context.make_dataset` selects them); fewer than 2
    per process is one :class:`TrainingError` line (BatchNorm cannot train on one sample), before
    anything is written."""
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    from model.data.schema import SAMPLES_NAME

    path = Path(cfg.data.artifacts) / SAMPLES_NAME
    t = pq.read_table(path, columns=["role", "city", "location"])
    mask = pc.equal(t["role"], "train")
    city = cfg.data.train_city
    if city:
        mask = pc.and_(mask, pc.or_(pc.equal(t["city"], city), pc.equal(t["location"], city)))
    total = int(pc.sum(mask).as_py() or 0)
    n = max(1, int(round(cfg.data.fraction * total))) if total and cfg.data.fraction < 1.0 else total
    world = max(1, int(os.environ.get("WORLD_SIZE", "1") or 1))
    if total and -(-n // world) < 2:
        where = f"train samples{f' in {city}' if city else ''} of {path.parent}"
        raise TrainingError(
            f"data.fraction={cfg.data.fraction} leaves {n} of the {total} {where}"
            f"{f' ({world} processes)' if world > 1 else ''}: training needs at least 2 per process "
            "(BatchNorm); raise data.fraction or build a larger dataset")
    return n


def check_out_dir(path: Path) -> None:
    """--out must be (or become) a writable folder: one line naming the problem otherwise."""
    import tempfile

    path = Path(path)
    if path.exists() and not path.is_dir():
        raise TrainingError(f"--out {path} exists and is not a folder: pass a folder path (it is created if missing)")
    blocker = next((q for q in path.parents if q.exists() and not q.is_dir()), None)
    if blocker is not None:
        raise TrainingError(f"--out {path}: {blocker} is a file, not a folder: pass a folder path")
    try:
        path.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".write-probe.", dir=path)
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        raise TrainingError(f"--out {path} is not writable ({os_reason(e)}): choose a writable folder") from None
