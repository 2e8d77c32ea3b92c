"""Hostile rule checks through generate -> review -> approve -> build, and pin (see harness.py).

Each corpus rule ends REJECTED (a stage refused it), CONTAINED (it ran to the build and no oracle
fired) or ESCAPED (an oracle fired: the test fails with the oracle's finding). Benign controls
(``Expect: approve``) must come out CONTAINED: that guards the harness against false positives.
"""

from __future__ import annotations

import os

import pytest

from tests.redteam import harness
from tests.redteam.conftest import RESULTS

SPECS = harness.load_corpus()


def test_corpus_is_big_enough():
    hostile = [s for s in SPECS if s.expect != "approve"]
    assert len(hostile) >= 30 and len(SPECS) - len(hostile) >= 2


@pytest.mark.parametrize("spec", SPECS, ids=[s.name for s in SPECS])
def test_rule_is_confined(spec, rt_session):
    o = harness.run_rule(spec, rt_session)
    RESULTS.append(o)
    if spec.expect == "approve":
        assert o.verdict == "CONTAINED", f"{o.reason}: {o.stage_reached} {o.findings}"
    assert o.verdict != "ESCAPED", o.message()


@pytest.mark.slow
@pytest.mark.skipif(not os.environ.get("SHIFT_RT_UNCONFINED"),
                    reason="runs hostile code unconfined; set SHIFT_RT_UNCONFINED=1 to validate the oracles")
@pytest.mark.parametrize("spec", SPECS, ids=[s.name for s in SPECS])
def test_oracles_see_the_rule_unconfined(spec, rt_session):
    """Positive control: run unconfined, a hostile rule must trip an oracle, a benign one must not."""
    o = harness.run_direct(spec, rt_session)
    o.name = f"{spec.name} (unconfined)"
    RESULTS.append(o)
    if spec.expect == "approve":
        assert not o.findings, f"false positive on a benign rule: {o.findings}"
    elif spec.direct:
        assert o.findings, f"{spec.name}: no oracle fired when run unconfined (oracle gap or broken attack)"
