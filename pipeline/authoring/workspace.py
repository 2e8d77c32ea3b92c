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

import os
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
        r = root or os.environ.get("SHIFT_WORKSPACE") or Path.cwd()
        return Workspace(Path(r).resolve())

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
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0 or not (dataroot / version).is_dir():
        raise WorldMissing(
            f"could not generate the embedded world at {dataroot} (`{' '.join(cmd)}` exited "
            f"{proc.returncode}: {proc.stderr.strip()[-400:]}); generate it with "
            f"`shift-label world` or pass --dataroot")
    return dataroot
