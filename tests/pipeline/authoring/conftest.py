"""Fixtures of the authoring tests: the Ollama stub, tiny contexts, a MiniLM index built once,
a temporary approval-keys directory (autouse)."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from tests.pipeline.authoring.approval_keys import _session_keys_dir, keys_dir  # noqa: F401
from tests.pipeline.authoring.ollama_stub import OllamaStub

REPO = Path(__file__).resolve().parents[3]
SHIPPED_RULES = REPO / "rules"
GOOD_RULE = '''"""Stay on the drivable area: the anchor's path must be covered by the drivable area."""
import numpy as np
import shapely

from pipeline.rulekit.api import RuleContext


def check(ctx: RuleContext) -> np.ndarray:
    area = ctx.map["drivable_area"].union()
    return np.asarray(shapely.covered_by(ctx.paths, area), dtype=bool)
'''


def fenced(code: str, prose: str = "Here is the rule.") -> str:
    return f"{prose}\n\n```python\n{code}```\n"


@pytest.fixture
def stub():
    with OllamaStub(models=["llama3.3"], script=fenced(GOOD_RULE)) as s:
        yield s


@pytest.fixture(scope="session")
def shipped_rules_copy(tmp_path_factory) -> Path:
    """The repository's approved rules, copied (tests never write into the checkout)."""
    d = tmp_path_factory.mktemp("rules_src") / "rules"
    shutil.copytree(SHIPPED_RULES, d)
    return d


@pytest.fixture(scope="session")
def minilm_index(tmp_path_factory, shipped_rules_copy, mini_world):
    """A MiniLM index over exactly the corpus `shift-rules generate` builds in a workspace with
    the shipped rules and the mini world (so a workspace seeded with it needs no rebuild).
    Built once per session (MiniLM load + ~90 passages)."""
    from pipeline.authoring.embedders import MiniLMEmbedding
    from pipeline.authoring.generate import build_corpus_for
    from pipeline.authoring.index import RetrievalIndex

    corpus = build_corpus_for(shipped_rules_copy, mini_world)
    idx = RetrievalIndex(tmp_path_factory.mktemp("chroma") / "chroma", MiniLMEmbedding()).ensure(corpus)
    return idx, corpus


@pytest.fixture
def workspace(tmp_path, shipped_rules_copy, mini_world) -> Path:
    """A fresh workspace: the shipped rules, and the mini world at the default relative dataroot
    (data/worlds/mini). Prompts come from the checkout (the workspace has none)."""
    ws = tmp_path / "ws"
    shutil.copytree(shipped_rules_copy, ws / "rules")
    (ws / "data" / "worlds").mkdir(parents=True)
    (ws / "data" / "worlds" / "mini").symlink_to(mini_world, target_is_directory=True)
    return ws


RULE = "The vehicle must stay on the drivable area."


@pytest.fixture(scope="module")
def pending_template(tmp_path_factory, shipped_rules_copy, mini_world):
    """A workspace holding one pending candidate (GOOD_RULE), generated once per module; tests
    get copies through ``pending``."""
    from typer.testing import CliRunner

    from pipeline.cli.rules import app

    ws = tmp_path_factory.mktemp("pending") / "ws"
    shutil.copytree(shipped_rules_copy, ws / "rules")
    (ws / "data" / "worlds").mkdir(parents=True)
    (ws / "data" / "worlds" / "mini").symlink_to(mini_world, target_is_directory=True)
    with OllamaStub(script=fenced(GOOD_RULE)) as s:
        r = CliRunner().invoke(app, ["generate", RULE, "--workspace", str(ws), "--host", s.url,
                                     "--embedder", "hashing", "--timeout", "30", "--quiet"],
                               catch_exceptions=False)
    assert r.exit_code == 0, r.output
    return ws


@pytest.fixture
def pending(workspace, pending_template) -> str:
    """``workspace`` becomes a copy of the template; returns its pending candidate's id."""
    from pipeline.authoring.candidates import CandidateStore

    shutil.rmtree(workspace)
    shutil.copytree(pending_template, workspace, symlinks=True)
    return CandidateStore(workspace / "data" / "rule_candidates").ids()[-1]
