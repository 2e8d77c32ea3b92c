"""Which rules of a build each stage-1 task (the rule prior) trains on.

The rule sets are the build's: ``manifest.json``'s ``rule_sets`` (``{set: [rule ids]}``, written
by ``pipeline.rulekit.rule_sets``; this package never imports ``pipeline``). Only the names of the
paper's two sets are known here (:data:`model.data.schema.PAPER_RULE_SETS`: the presets' and
Table IV's ``stage1.rule_sets``); naming a set the build does not have is refused with the sets it
has. ``stage1.rule_sets`` and ``stage1.mode`` choose the tasks:

* ``unified`` naming every paper set (the default, the paper's unified prior): **one task on the
  AND of every rule of the build**. The named sets' rules come first, then every other rule in
  manifest order, e.g. a newly approved rule in the ``generated`` set; the task is named after all
  the sets it covers (``unified-drivability+stop+generated``). With only the paper's sets in the
  build (the shipped rules) this is exactly the named sets, as before.
* ``unified`` naming only some sets (Table IV's "only stop rules" / "only drivability rule"): the
  AND of the named sets' rules.
* ``chained``: one task per named set, in order.

Every rule of the build that is in no task is listed in :attr:`Stage1Plan.left_out`: the trainer
prints one ``warning:`` line naming them and records them as ``rules_not_in_prior`` in the stage's
run.json (and in the prior's meta, which stage 2 copies into its run.json). Nothing is dropped
silently.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from model.data.schema import PAPER_RULE_SETS

__all__ = ["RuleSetError", "Stage1Plan", "left_out_message", "manifest_rule_sets", "plan_stage1"]


class RuleSetError(ValueError):
    """``stage1.rule_sets`` names a set the build does not have (the message names the fix)."""


@dataclass(frozen=True)
class Stage1Plan:
    """The stage-1 tasks: ``names[i]`` (the sets task i covers) and ``groups[i]`` (its rule ids);
    ``joined``: rules of sets not named that the unified prior covers; ``left_out``: rules of the
    build in no task."""

    mode: str
    names: list[list[str]]
    groups: list[list[str]]
    joined: list[str] = field(default_factory=list)
    left_out: list[str] = field(default_factory=list)

    def task_names(self) -> list[str]:
        if self.mode == "unified":
            return [f"unified-{'+'.join(self.names[0])}"]
        return [f"chained{i}-{'+'.join(n)}" for i, n in enumerate(self.names)]


def manifest_rule_sets(manifest: dict[str, Any]) -> dict[str, list[str]]:
    """``{set: [rule ids]}`` of the build, as its manifest lists them."""
    sets = manifest.get("rule_sets") or {}
    return {str(k): [str(r) for r in v] for k, v in sets.items()} if isinstance(sets, dict) else {}


def _unknown_message(unknown: Sequence[str], sets: dict[str, list[str]], manifest: dict[str, Any],
                     key: str) -> str:
    have = ", ".join(f"{k} ({len(v)} rule{'s' if len(v) != 1 else ''})" for k, v in sets.items()) or "none"
    paper = [s for s in unknown if s in PAPER_RULE_SETS]
    why = (f" ({', '.join(paper)}: {'one' if len(paper) == 1 else 'some'} of the paper's rule sets "
           f"{', '.join(PAPER_RULE_SETS)}, which the presets and the ablation rows train on)") if paper else ""
    return (f"{key} names {list(unknown)}{why} but build {manifest.get('dataset_id', '?')} has no such rule set: "
            f"its manifest.json rule_sets are {have}; rebuild the labels with the rules of that set "
            f"(`shift-label build`) or train on the sets it has (--set {key}={','.join(sets) or '...'})")


def plan_stage1(mode: str, set_names: Sequence[str], manifest: dict[str, Any],
                key: str = "stage1.rule_sets") -> Stage1Plan:
    """The stage-1 tasks of ``mode`` ("unified"/"chained") over the sets ``set_names`` of the build
    described by ``manifest`` (see the module docstring). Raises RuleSetError for a set the
    manifest does not define."""
    sets = manifest_rule_sets(manifest)
    named = list(set_names)
    unknown = [s for s in named if s not in sets]
    if unknown:
        raise RuleSetError(_unknown_message(unknown, sets, manifest, key))
    every = [r["id"] for r in manifest.get("rules", []) if isinstance(r, dict) and "id" in r]
    joined: list[str] = []
    if mode == "unified":
        rules = list(dict.fromkeys(r for s in named for r in sets[s]))
        cover = list(named)
        if set(PAPER_RULE_SETS) <= set(named):  # the paper's unified prior: every rule of the build
            joined = [r for r in every if r not in rules]
            rules += joined
            cover += [s for s in sets if s not in named and any(r in joined for r in sets[s])]
        names, groups = [cover], [rules]
    else:
        names, groups = [[s] for s in named], [list(sets[s]) for s in named]
    covered = {r for g in groups for r in g}
    return Stage1Plan(mode, names, groups, joined, [r for r in every if r not in covered])


def left_out_message(plan: Stage1Plan, manifest: dict[str, Any], key: str = "stage1.rule_sets") -> str:
    """The one warning line for ``plan.left_out`` (empty string when every rule is in a task)."""
    if not plan.left_out:
        return ""
    set_of = {r: s for s, ids in manifest_rule_sets(manifest).items() for r in ids}
    listed = ", ".join(f"{r} ({set_of.get(r, 'no set')})" for r in plan.left_out)
    missing = list(dict.fromkeys(set_of[r] for r in plan.left_out if r in set_of))
    names = list(dict.fromkeys(n for ns in plan.names for n in ns))
    return (f"warning: stage 1 ({plan.mode}, {key}={','.join(names)}) trains no prior on {len(plan.left_out)} "
            f"rule(s) of build {manifest.get('dataset_id', '?')}: {listed}; they are not in any prior "
            f"(recorded as rules_not_in_prior in run.json); to include them add their set(s): "
            f"--set {key}={','.join(names + missing)}")
