"""Where the authoring tool reads and writes, relative to one workspace root.

The root is ``--workspace``, else ``$SHIFT_WORKSPACE``, else the current directory (the
repository checkout). Everything below it is a relative, documented path:

=================================  ==========================================================
``rules/``                         approved rules (written on approval)
``prompts/``                       prompt templates and few-shot examples (falls back to the
                                   package checkout's ``prompts/`` if the workspace has none)
``data/worlds/mini``               the embedded trial world (``v1.0-mini``), generated on demand
``data/rag/chroma``                the persistent retrieval index
``data/rule_candidates/<id>/``     generated candidates (``candidate.json``, ``candidate.py``,
                                   ``trial.png``)
=================================  ==========================================================
"""

from __future__ import annotations

import errno
import os
import shutil
import signal
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

_CHECKOUT = Path(__file__).resolve().parents[2]
DEFAULT_DATAROOT = Path("data/worlds/mini")
DEFAULT_VERSION = "v1.0-mini"


@dataclass(frozen=True)
class Workspace:
    root: Path

    @staticmethod
    def resolve(root: str | Path | None = None) -> Workspace:
        """``root`` (``--workspace``), else ``$SHIFT_WORKSPACE``, else the current directory; an
        existing directory (a missing one or a file is an OSError naming it, one line in the CLI)."""
        given = root or os.environ.get("SHIFT_WORKSPACE")
        path = Path(given or Path.cwd()).resolve()
        if given and not path.is_dir():
            code = errno.ENOTDIR if path.exists() else errno.ENOENT
            raise OSError(code, "not a workspace directory: pass --workspace DIR (an existing folder; its "
                                "rules/ and data/ are created as needed)", str(given))
        return Workspace(path)

    @property
    def rules_dir(self) -> Path:
        return self.root / "rules"

    @property
    def prompts_dir(self) -> Path:
        own = self.root / "prompts"
        return own if (own / "system.md").is_file() else _CHECKOUT / "prompts"

    @property
    def index_dir(self) -> Path:
        return self.root / "data" / "rag" / "chroma"

    @property
    def candidates_dir(self) -> Path:
        return self.root / "data" / "rule_candidates"

    def dataroot(self, given: str | Path | None) -> Path:
        p = Path(given) if given else DEFAULT_DATAROOT
        return p if p.is_absolute() else self.root / p


class WorldMissing(RuntimeError):
    pass


def ensure_world(dataroot: Path, version: str, *, is_default: bool) -> Path:
    """The trial world's dataroot; the default embedded world is generated if it is missing."""
    if (dataroot / version).is_dir():
        return dataroot
    if not is_default:
        raise WorldMissing(
            f"no nuScenes tables at {dataroot / version}: pass --dataroot DIR (the folder that "
            f"holds {version}/ and maps/) and --version, or omit both to use the embedded world")
    cmd = [sys.executable, "-m", "pipeline.world", "--preset", "mini", "--out", str(dataroot), "--quiet"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        _, stderr = proc.communicate()
    except KeyboardInterrupt:
        _stop_world_child(proc, dataroot)
        raise KeyboardInterrupt("the embedded trial world was not finished and nothing of it was "
                                "kept: re-run the same command") from None
    if proc.returncode != 0 or not (dataroot / version).is_dir():
        raise WorldMissing(
            f"could not generate the embedded world at {dataroot} (`{' '.join(cmd)}` exited "
            f"{proc.returncode}: {stderr.strip()[-400:]}); generate it with "
            f"`shift-label world` or pass --dataroot")
    return dataroot


def _stop_world_child(proc: subprocess.Popen, dataroot: Path) -> None:
    """After a Ctrl-C: let the world generator remove its partial output (it had the same SIGINT,
    or gets it now), kill it if it takes long, and remove whatever partial directory it left.
    A second Ctrl-C meanwhile is delivered once this is done."""
    from pipeline import sigint

    with sigint.held():
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        for partial in dataroot.parent.glob(f".{dataroot.name}.partial-{proc.pid}-*"):
            shutil.rmtree(partial, ignore_errors=True)
