"""The sandbox returns the labels of a well-behaved rule and reports misbehaviour as findings."""

from __future__ import annotations

import numpy as np

from pipeline.authoring.sandbox import SandboxLimits, run_in_sandbox
from tests.pipeline.authoring.conftest import GOOD_RULE
from tests.pipeline.authoring.tiny_ctx import tiny_context

FAST = SandboxLimits(cpu_s=5, wall_s=30, per_call_s=3)


def test_good_rule_labels_match_hand_computation():
    # tiny_ctx: 10 straight anchors stay on the 10 m wide road; the 6 veering ones end at
    # x = a * 36 >= 7.2 m > 5 m (road edge), so they leave it.
    r = run_in_sandbox(GOOD_RULE, [tiny_context(), tiny_context(False)], FAST)
    assert r.ok, r.findings()
    expected = np.array([True] * 10 + [False] * 6)
    assert len(r.outcomes) == 2
    for o in r.outcomes:
        np.testing.assert_array_equal(o.compliant, expected)


def test_per_sample_error_is_reported_with_the_line():
    code = ("import numpy as np\n\ndef check(ctx):\n    if len(ctx.agents) == 0:\n"
            "        raise ValueError('no agents')\n    return ctx.all_compliant()\n")
    r = run_in_sandbox(code, [tiny_context(True), tiny_context(False)], FAST)
    assert not r.ok
    assert r.outcomes[0].ok and not r.outcomes[1].ok
    [f] = r.findings()
    assert f.code == "runtime-error" and "ValueError: no agents" in f.message and f.line == 5


def test_print_goes_nowhere_and_does_not_corrupt_the_result():
    # fd 1 of the rule process is /dev/null; the results travel on a private descriptor.
    code = "import numpy as np\n\ndef check(ctx):\n    print('debug', 1)\n    return ctx.all_compliant()\n"
    r = run_in_sandbox(code, [tiny_context()], FAST)
    assert r.ok and r.outcomes[0].compliant.all()


def test_cpu_limit_kills_a_busy_loop():
    code = "def check(ctx):\n    x = 1\n    while x > 0:\n        x += 1\n    return x\n"
    r = run_in_sandbox(code, [tiny_context()], SandboxLimits(cpu_s=2, wall_s=30, per_call_s=20))
    assert not r.ok and "CPU time limit exceeded" in r.crash


def test_shipped_rules_give_the_same_labels_in_the_sandbox(shipped_rules_copy):
    """Containment must not change semantics: every approved rule, run in the sandbox, labels
    exactly as it does in-process through the labeller's loader."""
    from pipeline.rulekit.loader import load_rules, run_rule

    ctxs = [tiny_context(True), tiny_context(False)]
    for rule in load_rules(shipped_rules_copy):
        r = run_in_sandbox(rule.path.read_text(), ctxs, FAST)
        assert r.ok, (rule.id, r.findings())
        for o, ctx in zip(r.outcomes, ctxs, strict=True):
            np.testing.assert_array_equal(o.compliant, run_rule(rule, ctx), err_msg=rule.id)
