"""Optional TensorBoard logging of the training curves (``run.tensorboard = true``, ``--tensorboard``).

Each stage run directory gets ``tensorboard/`` with one scalar per column of its
``metrics.csv`` row, logged at ``step = epoch`` (0-based, as in ``metrics.json``):
``train/loss``, ``train/data_loss``, ``train/lr``, ``val/<metric>`` and ``time/epoch_s``. So
``tensorboard --logdir OUT`` shows the stage-1 prior and stage 2 as separate runs beside each other.
The curves are a view of ``metrics.json``, which stays the record: they never change what a
run computes, and ``run.tensorboard`` is not part of a run's identity (a run trained without
them is resumed or reused with them, and the other way round).

A resumed stage opens its writer with ``purge_step`` = the first epoch it trains, so epochs that
were logged but not checkpointed before an interrupt are dropped rather than drawn twice.
The ``tensorboard`` package is optional (``pip install 'shift-toolkit[tensorboard]'``);
:func:`check_available` refuses the setting with one line when it is missing, before ``--out``
is created.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path
from typing import Any

from model.config import ConfigError

#: metrics.csv column -> TensorBoard tag, for the columns that are not ``val_*``.
_TAGS = {"train_loss": "train/loss", "train_data_loss": "train/data_loss", "lr": "train/lr",
         "time_s": "time/epoch_s"}
LOG_DIR = "tensorboard"


def check_available() -> None:
    """Raise :class:`ConfigError` (one line, the fix) when the tensorboard package is missing."""
    if importlib.util.find_spec("tensorboard") is None:
        raise ConfigError("run.tensorboard=true (--tensorboard) needs the tensorboard package: "
                          "pip install 'shift-toolkit[tensorboard]' (or tensorboard), or drop the flag")


def tag_of(column: str) -> str | None:
    """The TensorBoard tag of a metrics row column; ``None`` for ``epoch`` (it is the step)."""
    if column == "epoch":
        return None
    if column.startswith("val_"):
        return "val/" + column.removeprefix("val_")
    return _TAGS.get(column, column)


class CurveLogger:
    """Writes a stage's per-epoch rows to ``run_dir/tensorboard``; a no-op when disabled.

    ``log(row)`` takes the row ``fit`` appends to ``metrics.json`` (``epoch`` is the step;
    non-numeric values are skipped). Use as a context manager so the event file is flushed and
    closed however the stage ends.
    """

    def __init__(self, run_dir: Path, enabled: bool, first_epoch: int = 0) -> None:
        self._writer = None
        if enabled:
            check_available()
            from torch.utils.tensorboard import SummaryWriter

            self._writer = SummaryWriter(log_dir=str(Path(run_dir) / LOG_DIR),
                                         purge_step=first_epoch if first_epoch > 0 else None)

    def log(self, row: dict[str, Any]) -> None:
        if self._writer is None:
            return
        step = int(row["epoch"])
        for column, value in row.items():
            tag = tag_of(column)
            if tag is None or isinstance(value, bool) or not isinstance(value, int | float):
                continue
            self._writer.add_scalar(tag, float(value), global_step=step)
        self._writer.flush()

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None

    def __enter__(self) -> CurveLogger:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
