"""Run loaded rules on one RuleContext: the call the labelling job makes per sample."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from pipeline.rulekit.api import RuleContext
from pipeline.rulekit.loader import LoadedRule, run_rule


def label_sample(rules: Sequence[LoadedRule] | Mapping[str, LoadedRule], ctx: RuleContext) -> dict[str, np.ndarray]:
    """``{rule_id: bool [K]}`` for every rule (validated by :func:`run_rule`, which raises
    RuleOutputError naming the rule on a malformed return). Exceptions from a rule propagate:
    the labeller records the sample in its failures table instead of writing a partial row."""
    items = rules.values() if isinstance(rules, Mapping) else rules
    return {rule.id: run_rule(rule, ctx) for rule in items}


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
