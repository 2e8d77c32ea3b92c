"""Static checks: the shipped rules and the few-shot pass; each kind of violation is named with
its line."""

from __future__ import annotations

import pytest

from pipeline.authoring.static_check import check_source, errors
from tests.pipeline.authoring.conftest import GOOD_RULE, REPO, SHIPPED_RULES


@pytest.mark.parametrize("path", sorted(SHIPPED_RULES.glob("*.py")) + [REPO / "prompts/fewshot/pedestrian_crossing.py"],
                         ids=lambda p: p.stem)
def test_shipped_rules_and_fewshot_pass(path):
    assert check_source(path.read_text()) == []


def codes(src: str) -> dict[str, int]:
    return {f.code: f.line for f in errors(check_source(src))}


def test_good_rule_passes():
    assert check_source(GOOD_RULE) == []


@pytest.mark.parametrize("src, code, line", [
    ("def check(ctx):\n    return ctx.x(\n", "syntax", 2),
    ("import numpy as np\n", "no-check", 0),
    ("def check(ctx, other):\n    return 1\n", "check-signature", 1),
    ("def check(*a):\n    return 1\n", "check-signature", 1),
    ("def check(ctx):\n    return 1\ndef check(ctx):\n    return 2\n", "duplicate-check", 3),
    ("def helper():\n    pass\ndef check(ctx):\n    return 1\n", "public-helper", 1),
    ("def check(ctx):\n    pass\n", "no-return", 1),
    ("import os\ndef check(ctx):\n    return 1\n", "forbidden-import", 1),
    ("from pipeline.rulekit import loader\ndef check(ctx):\n    return 1\n", "forbidden-import", 1),
    ("import pipeline.rulekit.api\ndef check(ctx):\n    return 1\n", "forbidden-import", 1),
    ("from numpy import *\ndef check(ctx):\n    return 1\n", "star-import", 1),
    ("def check(ctx):\n    return open('x')\n", "forbidden-name", 2),
    ("def check(ctx):\n    return eval('1')\n", "forbidden-name", 2),
    ("def check(ctx):\n    return ().__class__\n", "dunder-attribute", 2),
    ("import numpy as np\ndef check(ctx):\n    return np._core\n", "private-attribute", 3),
    ("import numpy as np\ndef check(ctx):\n    np.save('f', 1)\n    return 1\n", "forbidden-attribute", 3),
    ("def check(ctx):\n    n = '__globals__'\n    return n\n", "dunder-string", 2),
    ("def check(ctx):\n    return getattr(ctx, name)\n", "dynamic-getattr", 2),
    ("def check(ctx):\n    ctx.map = None\n    return 1\n", "mutates-ctx", 2),
    ("def check(ctx):\n    ctx.extras['k'] += 1\n    return 1\n", "mutates-ctx", 2),
    ("def check(ctx):\n    while True:\n        pass\n    return 1\n", "infinite-loop", 2),
    ("class A:\n    pass\ndef check(ctx):\n    return 1\n", "class-definition", 1),
    ("print('hi')\ndef check(ctx):\n    return 1\n", "top-level-statement", 1),
    ("def check(ctx):\n    yield 1\n    return 1\n", "generator", 2),
    ("def check(ctx):\n    global X\n    return 1\n", "global", 2),
])
def test_violation_is_named_with_its_line(src, code, line):
    found = codes(src)
    assert code in found, found
    assert found[code] == line


def test_while_true_with_break_is_fine_and_helpers_allowed():
    src = ("import math\nLIMIT = 3\n\ndef _f(x):\n    return x\n\ndef check(ctx):\n    i = 0\n"
           "    while True:\n        i += 1\n        if i > LIMIT:\n            break\n"
           "    return _f(math.sqrt(i))\n")
    assert check_source(src) == []


def test_too_long_is_rejected():
    assert codes("x = 1\n" * 5000)["too-long"] == 0
