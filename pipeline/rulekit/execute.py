"""Run approved rules on RuleContexts: always through the confined executor.

:func:`label_sample` / :func:`label_batch` keep a warm :class:`~pipeline.confine.RuleExecutor`
per set of rules (keyed by id and content hash), the 4 most recently used sets at most (the
least recently used is closed when a fifth starts; all are closed at interpreter exit), so
repeated calls (golden scenes, benches, the trial's comparison against approved rules) do not
pay the start-up of the rule processes each time. Nothing here imports or calls rule code in this process.
"""

from __future__ import annotations

import atexit
import threading
from collections import OrderedDict
from collections.abc import Mapping, Sequence

import numpy as np

from pipeline.rulekit.api import RuleContext
from pipeline.rulekit.loader import LoadedRule, RuleOutputError

_EXECUTORS: OrderedDict[tuple, object] = OrderedDict()
_LOCK = threading.Lock()
_MAX_EXECUTORS = 4


def _executor(rules: Sequence[LoadedRule]):
    from pipeline.confine import RuleExecutor

    key = tuple((r.id, r.sha256) for r in rules)
    with _LOCK:
        ex = _EXECUTORS.get(key)
        if ex is None:
            ex = RuleExecutor([r.to_source() for r in rules])
            ex.start()
            _EXECUTORS[key] = ex
            while len(_EXECUTORS) > _MAX_EXECUTORS:
                _EXECUTORS.popitem(last=False)[1].close()
        _EXECUTORS.move_to_end(key)
        return ex


def close_executors() -> None:
    """Stop every warm rule process of this module (also at interpreter exit)."""
    with _LOCK:
        while _EXECUTORS:
            _EXECUTORS.popitem()[1].close()


atexit.register(close_executors)


def label_batch(rules: Sequence[LoadedRule] | Mapping[str, LoadedRule], contexts: Sequence[RuleContext]):
    """``{rule_id: BatchResult}`` (masks bool [n, K], ok [n], errors) for every rule."""
    items = list(rules.values() if isinstance(rules, Mapping) else rules)
    return _executor(items).run(list(contexts))


def label_sample(rules: Sequence[LoadedRule] | Mapping[str, LoadedRule], ctx: RuleContext) -> dict[str, np.ndarray]:
    """``{rule_id: bool [K]}`` for every rule on one context. A rule that fails on it raises
    RuleOutputError naming the rule and the (escaped) reason."""
    out = {}
    for rid, res in label_batch(rules, [ctx]).items():
        if not res.ok[0]:
            raise RuleOutputError(f"rule {rid!r} failed: {res.errors[0]}")
        out[rid] = res.masks[0]
    return out


def is_active(mask: np.ndarray) -> bool:
    """A rule is *active* for a sample when it rules out at least one anchor (an inactive rule
    returns all True, see ``RuleContext.all_compliant``)."""
    return not bool(np.all(mask))


def combine(labels: Mapping[str, np.ndarray], rule_ids: Sequence[str]) -> np.ndarray:
    """Per-anchor AND over ``rule_ids`` (a rule set's unified label)."""
    out = None
    for rid in rule_ids:
        out = labels[rid].copy() if out is None else out & labels[rid]
    if out is None:
        raise ValueError("combine() needs at least one rule id")
    return out
