"""The rule sets: the one definition of the sets a rule can belong to, what each means, how a
rule's ``rule_set`` is validated, and the ``{rule_set: [rule ids]}`` grouping a build writes into
its ``manifest.json``.

Every rule (``rules/<id>.toml``, ``rule_set = "..."``, signed with the approval) belongs to
exactly one set:

* ``drivability`` (paper): where the vehicle may be at all, e.g. ``drivable_area``.
* ``stop`` (paper): when the vehicle must stop or give way, e.g. ``red_light``,
  ``right_of_way``, ``pedestrian_crossing``.
* ``generated``: a newly authored rule that has not been placed in one of the paper's sets;
  ``shift-rules review --approve`` gives an LLM candidate this set unless the reviewer passes
  ``--rule-set`` (:data:`NEW_RULE_SET`).

``unified`` is not a set a rule belongs to: it names the conjunction (per-anchor AND) of every
rule of a build. The paper's unified prior is that conjunction, so a rule of any set, also
``generated``, is part of it (``model.train.stage1_tasks``); the paper's drivability-only and
stop-only ablations and the chained prior's tasks train on the sets they name, and a training
run lists every rule that is in none of its tasks (``rules_not_in_prior`` in its run.json, and a
warning line).

Who uses this module: the loader refuses a rule whose ``rule_set`` is not a known set
(:func:`check_rule_set`), approval (``review --approve``) and ``pin`` refuse an unknown set
before running any check, the build writes :func:`group_rule_ids` as the manifest's
``rule_sets``, and ``shift-label stats`` reports the per-set conjunction from it. The model
package never imports ``pipeline``: it reads the sets from the manifest (``rule_sets``) and knows
only the paper's two names (``model.data.schema.PAPER_RULE_SETS``, which a test checks against
:data:`PAPER_RULE_SETS`).
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Protocol

DRIVABILITY = "drivability"
STOP = "stop"
GENERATED = "generated"

#: The known rule sets and their meaning, in the order a manifest lists them.
RULE_SETS: dict[str, str] = {
    DRIVABILITY: "the paper's drivability set: where the vehicle may be (e.g. drivable_area)",
    STOP: "the paper's stop set: when the vehicle must stop or give way (e.g. red_light, right_of_way, "
          "pedestrian_crossing)",
    GENERATED: "a newly authored rule not yet placed in a paper set (the default of `shift-rules review "
               "--approve`); part of the unified prior",
}
KNOWN_RULE_SETS: tuple[str, ...] = tuple(RULE_SETS)
#: The paper's two sets (Table IV's ablation rows name them; the model side keeps a copy).
PAPER_RULE_SETS: tuple[str, ...] = (DRIVABILITY, STOP)
#: The set a newly authored (LLM) rule belongs to unless the reviewer names one.
NEW_RULE_SET = GENERATED
#: Not a set of its own: the conjunction of every rule of a build.
UNIFIED = "unified"


class UnknownRuleSet(ValueError):
    """A ``rule_set`` that is not one of :data:`KNOWN_RULE_SETS`."""


class _HasRuleSet(Protocol):
    id: str
    rule_set: str


def known_sets_text() -> str:
    """The known sets for a one-line message: ``drivability, stop, generated``."""
    return ", ".join(KNOWN_RULE_SETS)


def check_rule_set(name: object, *, where: str = "") -> str:
    """``name`` if it is a known rule set (surrounding blanks removed), else UnknownRuleSet
    naming the known sets (``where``: what carried it, e.g. a file name)."""
    value = name.strip() if isinstance(name, str) else name
    if isinstance(value, str) and value in RULE_SETS:
        return value
    at = f" in {where}" if where else ""
    hint = " (unified is every rule of a build, not a set a rule belongs to)" if value == UNIFIED else ""
    raise UnknownRuleSet(f"unknown rule set {value!r}{at}{hint}; the known rule sets are {known_sets_text()} "
                         f"({GENERATED}: a newly authored rule, part of the unified prior)")


def group_rule_ids(rules: Iterable[_HasRuleSet]) -> dict[str, list[str]]:
    """``{rule_set: [rule ids]}`` of ``rules`` (in their order): the known sets first, in
    :data:`KNOWN_RULE_SETS` order, then any other set in order of appearance; empty sets are
    left out. This is the manifest's ``rule_sets``."""
    out: dict[str, list[str]] = {name: [] for name in KNOWN_RULE_SETS}
    for r in rules:
        out.setdefault(r.rule_set, []).append(r.id)
    return {name: ids for name, ids in out.items() if ids}
