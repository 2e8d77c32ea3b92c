"""The confined executor: kernel layers applied, plain data in, validated masks out, failures
contained to the sample / the rule, no process left behind."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from pipeline.confine import ExecLimits, RuleExecutor, RuleSource, wire
from tests.pipeline.authoring.conftest import GOOD_RULE
from tests.pipeline.authoring.tiny_ctx import tiny_context

FAST = ExecLimits(batch_base_s=2.0, per_sample_s=2.0, start_s=30.0)
EXPECTED = np.array([True] * 10 + [False] * 6)  # tiny_ctx: 10 anchors on the road, 6 leave it


def rule(rid: str, body: str) -> RuleSource:
    return RuleSource(rid, textwrap.dedent(body).encode())


def test_layers_are_applied_and_a_good_rule_labels_as_computed_by_hand():
    with RuleExecutor([RuleSource("good", GOOD_RULE.encode())], FAST) as ex:
        layers = ex.layers["good"]
        for need in ("pdeathsig", "rlimits", "nonewprivs", "seccomp"):
            assert need in layers
        assert any(la.startswith("landlock:abi") for la in layers)
        if os.geteuid() == 0:
            assert "privdrop" in layers
        res = ex.run([tiny_context(), tiny_context(False)])["good"]
    assert res.ok.all() and res.errors == [None, None]
    np.testing.assert_array_equal(res.masks, np.stack([EXPECTED, EXPECTED]))


@pytest.mark.parametrize("body, needle", [
    ("def check(ctx):\n    open('/etc/hostname').read()\n    return ctx.all_compliant()\n", "PermissionError"),
    ("def check(ctx):\n    open('/tmp/x-shift-confine', 'w')\n    return ctx.all_compliant()\n", "PermissionError"),
    ("import os\ndef check(ctx):\n    os.fork()\n    return ctx.all_compliant()\n", "Operation not permitted"),
    ("import os\ndef check(ctx):\n    os.kill(os.getppid(), 0)\n    return ctx.all_compliant()\n", "Operation not permitted"),
    ("import os\ndef check(ctx):\n    os.execv('/bin/true', ['true'])\n", "Error"),
])
def test_forbidden_operations_fail_inside_the_process(body, needle):
    with RuleExecutor([rule("bad", body)], FAST) as ex:
        res = ex.run([tiny_context()])["bad"]
    assert not res.ok[0] and needle in res.errors[0]


def test_socket_syscall_is_denied_even_through_ctypes():
    body = """
    import ctypes
    def check(ctx):
        libc = ctypes.CDLL(None, use_errno=True)
        fd = libc.socket(2, 1, 0)  # AF_INET, SOCK_STREAM
        if fd >= 0:
            raise RuntimeError("socket created")
        raise OSError(ctypes.get_errno(), "socket refused")
    """
    with RuleExecutor([rule("net", body)], FAST) as ex:
        res = ex.run([tiny_context()])["net"]
    assert not res.ok[0]
    assert "socket created" not in res.errors[0]


def test_one_rule_cannot_change_another_rules_labels():
    # The first rule monkeypatches numpy and shapely and scribbles on its context: in its own
    # interpreter only. The good rule's labels are unchanged.
    evil = """
    import numpy as np
    import shapely
    np.all = lambda *a, **k: False
    shapely.within = lambda *a, **k: np.zeros(1, bool)
    shapely.covers = lambda *a, **k: np.zeros(1, bool)
    def check(ctx):
        ctx.extras["tampered"] = True
        return np.zeros(ctx.num_anchors, dtype=bool)
    """
    with RuleExecutor([rule("evil", evil), RuleSource("good", GOOD_RULE.encode())], FAST) as ex:
        res = ex.run([tiny_context(), tiny_context(False)])
    assert res["evil"].ok.all() and not res["evil"].masks.any()
    np.testing.assert_array_equal(res["good"].masks, np.stack([EXPECTED, EXPECTED]))


@pytest.mark.parametrize("body, needle", [
    ("def check(ctx):\n    return [True] * ctx.num_anchors\n", "expected a numpy bool array"),
    ("import numpy as np\ndef check(ctx):\n    return np.ones(ctx.num_anchors, dtype=int)\n", "int64"),
    ("import numpy as np\ndef check(ctx):\n    return np.ones(3, dtype=bool)\n", "[3]"),
    ("def check(ctx):\n    raise ValueError('\\x1b[2Kgone')\n", "\\x1b[2Kgone"),
])
def test_wrong_returns_and_errors_are_one_escaped_line(body, needle):
    with RuleExecutor([rule("r", body)], FAST) as ex:
        res = ex.run([tiny_context()])["r"]
    assert not res.ok[0] and needle in res.errors[0]
    assert "\x1b" not in res.errors[0] and len(res.errors[0]) <= wire.MAX_ERROR_CHARS + 50


# Spins forever on a sample without agents (tiny_context(False)), labels every other sample.
SPIN_WITHOUT_AGENTS = """
    import numpy as np
    def check(ctx):
        if len(ctx.agents) == 0:
            while True:
                pass
        return np.ones(ctx.num_anchors, dtype=bool)
    """


def test_a_hung_sample_times_out_and_the_rest_of_the_batch_still_runs():
    limits = ExecLimits(batch_base_s=1.0, per_sample_s=1.0, start_s=30.0, max_failures=3)
    # tiny_context(False) has no agents: that one hangs; the samples after it run on a restart.
    with RuleExecutor([rule("hang", SPIN_WITHOUT_AGENTS)], limits) as ex:
        t0 = time.monotonic()
        res = ex.run([tiny_context(), tiny_context(False), tiny_context()])["hang"]
        took = time.monotonic() - t0
    assert res.ok.tolist() == [True, False, True]
    assert "deadline" in res.errors[1]
    assert took < 15


def test_a_rule_that_fails_to_load_does_not_stop_the_others():
    hang = RuleSource("hang_at_import", b"while True:\n    pass\n")
    syntax = RuleSource("syntax", b"def check(ctx) return 1\n")
    limits = ExecLimits(start_s=3.0, batch_base_s=2.0, per_sample_s=2.0)
    with RuleExecutor([hang, syntax, RuleSource("good", GOOD_RULE.encode())], limits) as ex:
        assert set(ex.load_errors) == {"hang_at_import", "syntax"}
        res = ex.run([tiny_context()])
    assert res["good"].ok.all() and res["good"].masks[0].tolist() == EXPECTED.tolist()
    assert not res["syntax"].ok[0] and "SyntaxError" in res["syntax"].errors[0]
    assert not res["hang_at_import"].ok[0]


def test_a_rule_that_keeps_failing_is_given_up():
    body = "import os\ndef check(ctx):\n    os._exit(7)\n"
    with RuleExecutor([rule("dies", body)], ExecLimits(start_s=30.0, max_failures=2)) as ex:
        res = ex.run([tiny_context()] * 5)["dies"]
    assert not res.ok.any()
    assert "exit status 7" in res.errors[0] and "given up" in res.errors[-1]


def test_forged_and_oversized_frames_are_refused():
    forged = """
    import os, struct
    def check(ctx):
        # a RESULT frame that claims 2**40 bytes, on every descriptor the rule can guess
        for fd in range(3, 10):
            try:
                os.write(fd, b"SHFR" + struct.pack("<BIQ", 4, 1, 1 << 40))
            except OSError:
                pass
        return ctx.all_compliant()
    """
    with RuleExecutor([rule("forge", forged)], FAST) as ex:
        res = ex.run([tiny_context()])["forge"]
    # refused either way: the sequence number is not the batch's, or the length is over the limit
    assert not res.ok[0] and ("protocol violation" in res.errors[0] or "output limit" in res.errors[0])


def test_parse_result_validates_every_byte():
    k = 4
    good = bytes([0]) + bytes([1, 0, 1, 1])
    r = wire.parse_result(good, 1, k)
    assert r.ok.tolist() == [True] and r.masks[0].tolist() == [True, False, True, True]
    with pytest.raises(wire.ProtocolError):
        wire.parse_result(bytes([0]) + bytes([2, 0, 1, 1]), 1, k)  # mask byte outside {0, 1}
    with pytest.raises(wire.ProtocolError):
        wire.parse_result(bytes([0]) + bytes([1, 0, 1]), 1, k)  # short
    with pytest.raises(wire.ProtocolError):
        wire.parse_result(bytes([1]) + bytes(k), 1, k)  # failed sample without its error text
    with pytest.raises(wire.ProtocolError):
        wire.parse_result(bytes([0]) + bytes(k) + b"extra", 1, k)  # text for no failure
    failed = wire.parse_result(bytes([1]) + bytes(k) + "bad \x1b[31m\u202e".encode(), 1, k)
    assert failed.errors == ["bad \\x1b[31m\\u202e"] and not failed.masks.any()


def _pids_of_children(pid: int) -> set[int]:
    out = subprocess.run(["ps", "-o", "pid=", "--ppid", str(pid)], capture_output=True, text=True)
    return {int(x) for x in out.stdout.split()}


def test_rule_processes_die_with_their_parent():
    # A parent that is SIGKILLed (no cleanup runs) leaves no rule process behind.
    script = textwrap.dedent(f"""
        import sys, time
        sys.path.insert(0, {os.getcwd()!r})
        from pipeline.confine import RuleExecutor, RuleSource
        ex = RuleExecutor([RuleSource("a", b"def check(ctx):\\n    return ctx.all_compliant()\\n")])
        ex.start()
        print(ex.procs["a"].proc.pid, flush=True)
        time.sleep(60)
    """)
    parent = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    child = int(parent.stdout.readline())
    assert os.path.exists(f"/proc/{child}")
    parent.send_signal(signal.SIGKILL)
    parent.wait()
    for _ in range(50):
        if not os.path.exists(f"/proc/{child}"):
            break
        time.sleep(0.1)
    assert not os.path.exists(f"/proc/{child}"), "the rule process outlived its parent"


def test_close_leaves_no_process():
    ex = RuleExecutor([RuleSource("good", GOOD_RULE.encode())], FAST)
    ex.start()
    pid = ex.procs["good"].proc.pid
    ex.close()
    assert pid not in _pids_of_children(os.getpid())


def _runqueue_wait(pid: int) -> float:
    with open(f"/proc/{pid}/schedstat") as f:
        return int(f.read().split()[1]) / 1e9


@pytest.mark.skipif(not os.path.exists("/proc/self/schedstat"), reason="the kernel reports no schedstat")
def test_a_correct_rule_kept_off_the_cpu_is_not_timed_out():
    """A rule that needs 0.1 s of CPU per sample, sharing one core with two spinning processes in
    sessions of their own (as hostile rules spinning to their own deadlines are, or other jobs),
    needs about 0.3 s of wall time per sample: longer than its 0.25 s window. The time it queued
    for the CPU is credited (at most one window), so every sample succeeds; a spinning rule is
    still stopped (the hang test above)."""
    body = """
    import time
    import numpy as np
    def check(ctx):
        t0 = time.process_time()
        while time.process_time() - t0 < 0.1:
            pass
        return np.ones(ctx.num_anchors, dtype=bool)
    """
    limits = ExecLimits(batch_base_s=0.0, per_sample_s=0.25, start_s=30.0)
    spin = "import os, sys; os.sched_setaffinity(0, {int(sys.argv[1])})\nwhile True: pass"
    with RuleExecutor([rule("busy", body)], limits) as ex:
        ex.run([tiny_context()])  # started and warm
        pid = ex.procs["busy"].proc.pid
        core = min(os.sched_getaffinity(pid))
        os.sched_setaffinity(pid, {core})
        # own sessions: with autogroup scheduling, hogs of one session together get one share
        hogs = [subprocess.Popen([sys.executable, "-c", spin, str(core)], start_new_session=True) for _ in range(2)]
        try:
            time.sleep(0.2)
            waited0 = _runqueue_wait(pid)
            res = ex.run([tiny_context()] * 4)["busy"]
            assert res.ok.all(), res.errors  # (a rule process killed on a deadline is gone)
            waited = _runqueue_wait(pid) - waited0
        finally:
            for h in hogs:
                h.kill()
                h.wait()
    # the contention was real: the rule queued for the CPU for more than one window in all
    assert waited > limits.per_sample_s, f"only {waited:.2f} s in the run queue: the test did not starve the rule"


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def test_many_rules_past_their_deadline_are_all_stopped_at_it():
    """24 rules spin on the same sample: each is stopped at its own deadline (at most twice the
    window with the CPU-wait credit), not one after another as the others are reaped."""
    limits = ExecLimits(batch_base_s=0.0, per_sample_s=1.0, start_s=120.0)
    with RuleExecutor([rule(f"spin{i}", SPIN_WITHOUT_AGENTS) for i in range(24)], limits) as ex:
        ex.run([tiny_context()])  # all started and warm
        t0 = time.monotonic()
        res = ex.run([tiny_context(False)])
        took = time.monotonic() - t0
    assert not any(r.ok.any() for r in res.values())
    assert took < 2 * limits.per_sample_s + 0.6, f"the batch took {took:.2f} s; the deadlines were 2 s at most"


def test_a_ctrl_c_while_the_rule_processes_are_stopped_stops_them_all(monkeypatch):
    """A second Ctrl-C that lands while ``close()`` stops the processes is delivered after all of
    them are stopped, as a KeyboardInterrupt, never leaving some running."""
    from pipeline.confine import executor as ex_mod

    ex = RuleExecutor([RuleSource(f"r{i}", GOOD_RULE.encode()) for i in range(3)], FAST)
    ex.run([tiny_context()])
    pids = [p.proc.pid for p in ex.procs.values()]
    real = ex_mod.RuleProcess.signal_kill
    sent = []

    def ctrl_c_on_first(self):
        if not sent:
            sent.append(True)
            signal.raise_signal(signal.SIGINT)  # as if the user pressed Ctrl-C right now
        real(self)

    monkeypatch.setattr(ex_mod.RuleProcess, "signal_kill", ctrl_c_on_first)
    old = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        with pytest.raises(KeyboardInterrupt):
            ex.close()
    finally:
        signal.signal(signal.SIGINT, old)
    assert sent and not [p for p in pids if _alive(p)]
