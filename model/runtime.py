"""Run-time plumbing shared by training and evaluation: devices, seeds, RNG state, DDP, atomic IO.

DDP: when `torchrun` sets WORLD_SIZE > 1, `init_distributed()` joins the process group (NCCL on
CUDA, gloo on CPU), each rank trains on its `DistributedSampler` shard, gradients are averaged by
`DistributedDataParallel`, and the GP precision increments of the epoch are summed with
`all_reduce` (see `model.training.loop._sync_precision`). Validation, checkpoints and metrics files are
written by rank 0 only; the other ranks wait at a barrier. Single-process runs use the same code
with world size 1.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import platform
import random
import secrets
import shutil
import sys
from collections.abc import Callable, Generator
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist

from model._sigint import HeldSigint

__all__ = [
    "DistInfo",
    "WriteError",
    "atomic_save",
    "atomic_write",
    "atomic_write_json",
    "atomic_write_text",
    "capture_rng",
    "first_line",
    "init_distributed",
    "library_versions",
    "os_reason",
    "DeviceError",
    "resolve_device",
    "restore_rng",
    "seed_everything",
    "tmp_beside",
    "write_error",
]


@dataclass(frozen=True)
class DistInfo:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def enabled(self) -> bool:
        return self.world_size > 1


def init_distributed(device: torch.device) -> DistInfo:
    """Join the torchrun process group when WORLD_SIZE > 1 (idempotent)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistInfo()
    rank, local = int(os.environ["RANK"]), int(os.environ.get("LOCAL_RANK", "0"))
    if not dist.is_initialized():
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    return DistInfo(rank, world, local)


class DeviceError(RuntimeError):
    """run.device / --device names no usable device (one line: the valid choices)."""


DEVICE_CHOICES = "auto, cpu, cuda or cuda:N"


def resolve_device(spec: str) -> torch.device:
    """'auto' -> cuda (the local rank's GPU under torchrun) when available, else cpu."""
    if spec == "auto":
        if torch.cuda.is_available():
            return torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
        return torch.device("cpu")
    try:
        dev = torch.device(spec)
    except (RuntimeError, TypeError, ValueError):
        raise DeviceError(f"--device {spec!r} (run.device) is not a device: use {DEVICE_CHOICES}") from None
    if dev.type not in ("cpu", "cuda"):
        raise DeviceError(f"--device {spec!r} (run.device) is not supported: use {DEVICE_CHOICES}")
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise DeviceError(f"run.device={spec!r} but no CUDA device is visible; use run.device=auto "
                          f"(or one of {DEVICE_CHOICES})")
    return dev


def seed_everything(seed: int, deterministic: bool = True) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)
    if deterministic:
        torch.use_deterministic_algorithms(True, warn_only=True)
        torch.backends.cudnn.benchmark = False
        torch.backends.cudnn.deterministic = True


def capture_rng() -> dict[str, Any]:
    state = {
        "python": random.getstate(),
        "numpy": np.random.get_state(),
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def restore_rng(state: dict[str, Any]) -> None:
    random.setstate(state["python"])
    np.random.set_state(state["numpy"])
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


class WriteError(RuntimeError):
    """An output file could not be written (disk full, read-only, permissions, a file where a
    folder should be); the message is one line: the file, the reason, the fix. The file it would
    have replaced is untouched and no temporary file is left behind."""


_ERRNO_REASONS = {errno.ENOSPC: "no space left on device", errno.EROFS: "read-only file system",
                  errno.EACCES: "permission denied", errno.EPERM: "permission denied"}


def os_reason(e: OSError) -> str:
    """The reason of an OS error in a few words (disk full, read-only, permissions; else strerror)."""
    return _ERRNO_REASONS.get(e.errno or 0, e.strerror or str(e))


def first_line(e: BaseException) -> str:
    """The first line of an exception's message (its type name when empty)."""
    text = str(e).strip()
    return text.splitlines()[0] if text else type(e).__name__


def _reason(path: Path, e: BaseException) -> str:
    if isinstance(e, OSError):
        why = os_reason(e)
        if e.errno in (errno.ENOTDIR, errno.EEXIST):
            blocker = next((q for q in path.parents if q.exists() and not q.is_dir()), None)
            if blocker is not None:
                why = f"{blocker} is a file, not a folder"
    elif isinstance(e.__context__, OSError):  # torch.save: the file object's write raised (disk full)
        why = os_reason(e.__context__)
    else:  # torch: "[enforce fail at ...] ...\nPytorchStreamWriter failed writing file ...: file write failed"
        lines = [ln.strip() for ln in str(e).splitlines() if ln.strip()]
        why = next((ln for ln in lines if "write" in ln.lower()), lines[0] if lines else type(e).__name__)
    try:
        free = shutil.disk_usage(next(p for p in (path.parent, *path.parents) if p.exists())).free
        if (free < 64 << 20 or "space" in why or _torch_write_failure(e)) and "MiB free" not in why:
            why += f"; the disk has {free / 2**20:.1f} MiB free"
    except (OSError, StopIteration):
        pass
    return why


def _torch_write_failure(e: BaseException) -> bool:
    """A RuntimeError of ``torch.save`` that means the file could not be written: its file object
    raised an OSError (disk full: ``[enforce fail at inline_container.cc:...] unexpected pos``),
    or torch's stream writer failed (``PytorchStreamWriter failed writing file``)."""
    if not isinstance(e, RuntimeError):
        return False
    text = str(e).lower()
    return (isinstance(e.__context__, OSError) or isinstance(e.__cause__, OSError) or "write" in text
            or "unexpected pos" in text or "pytorchstreamwriter" in text)


def write_error(path: Path, e: BaseException) -> WriteError:
    return WriteError(
        f"could not write {path} ({_reason(path, e)}): free some space or fix the permissions, or choose "
        f"another --out; the file it replaces (if any) is intact, so re-run the same command (training commands "
        f"continue with --resume)")


def tmp_beside(path: Path, suffix: str = ".tmp") -> Path:
    """A hidden, unique sibling name for ``path`` (``.<name>.<random><suffix>``); the file is *not*
    created. Naming before creating matters: with ``mkstemp`` a Ctrl-C landing between its open and
    its return leaves a temp file whose name the caller never learnt, so nothing removes it."""
    path.parent.mkdir(parents=True, exist_ok=True)
    return path.with_name(f".{path.name}.{secrets.token_hex(6)}{suffix}")


def _fsync_dir(directory: Path) -> None:
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


@contextlib.contextmanager
def sigint_deferred() -> Generator[None]:
    """Hold a Ctrl-C (SIGINT) off until the block ends, then deliver it as usual.

    A KeyboardInterrupt raised inside ``torch.save``'s writer callback can abort the whole process
    in torch's C++ (a "Fatal Python error: Aborted", no clean-up at all), and anywhere else it
    tears the write; a checkpoint takes milliseconds to a second, so the interrupt waits for it
    (:class:`model._sigint.HeldSigint`; the main thread only, elsewhere the block runs unchanged)."""
    held = HeldSigint().start()
    try:
        yield
    finally:
        held.stop()
        held.deliver()


def atomic_write(path: Path, write: Callable[[Any], None]) -> None:
    """Write through ``write(file)`` to a temp file beside ``path``, fsync, rename: a reader sees
    the old file or the complete new one, never a part (a kill, a full disk, Ctrl-C: held off
    until the rename, :func:`sigint_deferred`). Failures to write become :class:`WriteError`; the
    temp file is removed either way."""
    with sigint_deferred():
        _atomic_write(Path(path), write)


def _atomic_write(path: Path, write: Callable[[Any], None]) -> None:
    tmp: Path | None = None
    try:
        tmp = tmp_beside(path)
        with open(tmp, "xb") as f:  # "x": a name clash is an error, never someone else's file
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
        tmp = None
        _fsync_dir(path.parent)
    except (OSError, RuntimeError) as e:  # torch.save reports a failed write as RuntimeError
        if isinstance(e, OSError) or _torch_write_failure(e):
            raise write_error(path, e) from None
        raise
    finally:
        if tmp is not None:  # also when the interrupt came before the file existed
            with contextlib.suppress(OSError):
                tmp.unlink()


def atomic_save(obj: Any, path: Path) -> None:
    """torch.save to a temp file in the same folder, fsync, then rename (a kill leaves the old file)."""
    atomic_write(path, lambda f: torch.save(obj, f))


def atomic_write_text(path: Path, text: str) -> None:
    data = text.encode()
    atomic_write(path, lambda f: f.write(data))


def atomic_write_json(path: Path, obj: Any) -> None:
    atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=True, default=_json_default) + "\n")


def _json_default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def library_versions() -> dict[str, str]:
    out = {"python": platform.python_version(), "platform": platform.platform()}
    for name in ("torch", "numpy", "pyarrow", "scikit-learn", "matplotlib", "typer", "rich"):
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "missing"
    out["cuda"] = torch.version.cuda or "none"
    # CPU float results (BLAS / oneDNN kernels) depend on the CPU model and its instruction set,
    # so a run says which one made it: training is bit-reproducible only on the same kind.
    out["cpu"] = cpu_model()
    out["torch_cpu_capability"] = torch.backends.cpu.get_cpu_capability()
    out["argv"] = " ".join(sys.argv)
    return out


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``; else :func:`platform.processor`)."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"
