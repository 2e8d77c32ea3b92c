"""The one confined executor: every evaluation of rule code in the toolkit goes through here.

Used by the trial of a candidate (``shift-rules generate`` / ``review`` / ``pin``), by the
comparison against the approved rules in that trial, and by every labelling worker of
``shift-label build`` (serial, LocalCluster or an external scheduler). No other code path runs a
rule's ``check``.

One process per rule (``python -m pipeline.confine.child``), kept warm for the life of the
executor: rules never share an interpreter, so a rule cannot see or change another rule's inputs,
outputs, modules or caches. Each process confines itself with kernel mechanisms before the rule's
code is loaded (:mod:`pipeline.confine.lockdown`) and reports the layers it applied; the executor
refuses to go on when a required layer is missing. Contexts go in as plain data
(:mod:`pipeline.confine.wire`); only validated bool masks and bounded, escaped error texts come
back. The parent enforces the wall-clock deadlines (start, per batch; time a rule process spent
queued for a CPU is credited, at most doubling a deadline: :class:`_StarvationCredit`) and kills
the whole process group on a timeout, a crash, a protocol violation or oversized output; the rule's process is
restarted for the next batch, and after ``max_failures`` consecutive failures the rule is given
up for the rest of the executor's life (every further sample fails with the recorded reason).
"""

from __future__ import annotations

import contextlib
import os
import selectors
import signal
import subprocess
import sys
import time
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, field

import numpy as np

from pipeline import sigint
from pipeline.confine import wire
from pipeline.confine.lockdown import Limits, missing_layers


class ConfinementError(RuntimeError):
    """Rule code cannot be run confined on this machine (a required kernel layer is missing)."""


class RuleLoadError(RuntimeError):
    """A rule's module failed to load (syntax error, import error, no ``check``)."""

    def __init__(self, rule_id: str, message: str) -> None:
        super().__init__(f"rule {rule_id}: {message}")
        self.rule_id = rule_id
        self.reason = message


@dataclass(frozen=True)
class RuleSource:
    """Rule code to run: its id, the exact bytes (already hash-verified by the caller)."""

    id: str
    source: bytes
    sha256: str = ""


@dataclass(frozen=True)
class ExecLimits:
    """Deadlines enforced by the parent, and the per-process kernel limits."""

    process: Limits = field(default_factory=Limits)
    start_s: float = 60.0  # start-up, lockdown and loading the rule module
    batch_base_s: float = 20.0  # extra time for a batch's first result (unpickling, maps)
    per_sample_s: float = 5.0  # each sample's result within this of the previous one
    max_failures: int = 2  # consecutive process failures before the rule is given up


_CHILD_ENV = {
    "PATH": "/usr/bin:/bin", "LANG": "C.UTF-8", "HOME": "/nonexistent", "TMPDIR": "/nonexistent",
    "PYTHONHASHSEED": "0", "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1", "NUMEXPR_NUM_THREADS": "1", "PYTHONDONTWRITEBYTECODE": "1",
}


def _child_env() -> dict[str, str]:
    import pipeline

    env = dict(_CHILD_ENV)
    # Where this very `pipeline` package lives (an editable install, or a checkout on sys.path):
    # the child imports the same trusted code, nothing from the caller's environment.
    env["PYTHONPATH"] = os.path.dirname(os.path.dirname(os.path.realpath(pipeline.__file__)))
    return env


def _child_command() -> list[str]:
    # -s: no user site; -P: no cwd on sys.path; -B: no .pyc writes. The environment is ours.
    return [sys.executable, "-s", "-B", "-P", "-m", "pipeline.confine.child"]


class _Failed(Exception):
    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason
        self.frames: list[tuple[int, bytes]] = []  # the frames that did arrive before the failure


class RuleProcess:
    """One warm, confined process running one rule."""

    def __init__(self, rule: RuleSource, limits: ExecLimits) -> None:
        self.rule = rule
        self.limits = limits
        self.proc: subprocess.Popen | None = None
        self.layers: list[str] = []
        self.sent_maps: set[str] = set()
        self.failures = 0
        self.given_up: str | None = None
        self._buf = bytearray()

    # -- lifecycle
    def start(self) -> None:
        """Start this rule's process (raises ConfinementError / RuleLoadError)."""
        err = start_all([self])[0]
        if err is not None:
            raise err

    def _spawn(self) -> bytes:
        self.kill()
        self.sent_maps = set()
        self._buf = bytearray()
        self.proc = subprocess.Popen(
            _child_command(), stdin=subprocess.PIPE, stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL, close_fds=True, start_new_session=True,
            env=_child_env(), cwd="/",
        )
        os.set_blocking(self.proc.stdout.fileno(), False)
        os.set_blocking(self.proc.stdin.fileno(), False)
        return wire.frame_in(wire.INIT, {"rule_id": self.rule.id, "source": self.rule.source,
                                         "limits": asdict(self.limits.process)})

    def _ready(self, got) -> Exception | None:
        if isinstance(got, _Failed):
            return ConfinementError(f"rule process for {self.rule.id} did not start: {got.reason}")
        kind, payload = got[0]
        if kind != wire.READY:
            self.kill()
            return ConfinementError(f"rule process for {self.rule.id}: "
                                    f"{wire.escape_text(payload.decode('utf-8', 'replace'))}")
        self.layers = payload.decode("ascii", "replace").split("\n")
        missing = missing_layers(self.layers, started_as_root=os.geteuid() == 0)
        if missing:  # the child waits for GO before it compiles the rule: nothing of it has run
            self.kill()
            return ConfinementError(
                f"rule process for {self.rule.id} lacks the confinement layer(s) {missing} "
                f"(applied: {self.layers}); rule code is not run unconfined")
        return None

    def _loaded(self, got) -> Exception | None:
        if isinstance(got, _Failed):
            return RuleLoadError(self.rule.id, f"loading the rule module failed: {got.reason}")
        kind, payload = got[0]
        if kind != wire.LOADED:
            self.kill()
            return RuleLoadError(self.rule.id, wire.escape_text(payload.decode("utf-8", "replace")))
        return None

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def signal_kill(self) -> None:
        """SIGKILL the process group now, without waiting for it (:meth:`kill` reaps)."""
        if self.proc is None:
            return
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(self.proc.pid, signal.SIGKILL)
        with contextlib.suppress(Exception):
            self.proc.kill()

    def kill(self) -> None:
        if self.proc is None:
            return
        self.signal_kill()
        for f in (self.proc.stdin, self.proc.stdout):
            with contextlib.suppress(Exception):
                f.close()
        with contextlib.suppress(Exception):
            self.proc.wait(timeout=5)
        self.proc = None

    # -- framing
    def _take_frame(self, kinds: tuple[int, ...], cap: int, seq: int | None = None) -> tuple[int, bytes] | None:
        buf = self._buf
        if len(buf) < wire.HEADER.size:
            return None
        magic, kind, fseq, length = wire.HEADER.unpack_from(buf)
        if magic != wire.MAGIC_OUT or kind not in kinds or (seq is not None and fseq != seq):
            raise _Failed(f"protocol violation (unexpected frame {wire.escape_text(repr(bytes(buf[:9])))})")
        if length > cap:
            raise _Failed(f"output limit: a {length}-byte frame (limit {cap})")
        if len(buf) < wire.HEADER.size + length:
            return None
        payload = bytes(buf[wire.HEADER.size: wire.HEADER.size + length])
        del buf[: wire.HEADER.size + length]
        return kind, payload


@dataclass
class _Want:
    """What one exchange expects from one process: ``count`` frames of ``kinds``, each at most
    ``cap`` bytes, the first within ``first_s`` and each next within ``next_s`` of the last."""

    kinds: tuple[int, ...]
    cap: int
    first_s: float
    next_s: float = 0.0
    count: int = 1
    seq: int | None = None  # every frame must carry this sequence number


def _runqueue_wait_s(pid: int | None) -> float | None:
    """Seconds ``pid`` has spent runnable but waiting for a CPU (``/proc/<pid>/schedstat``, field
    2); None where the kernel does not report it. A rule process has one thread (no clone)."""
    if pid is None:
        return None
    try:
        with open(f"/proc/{pid}/schedstat", "rb") as f:
            return int(f.read().split()[1]) / 1e9
    except (OSError, ValueError, IndexError):
        return None


class _StarvationCredit:
    """Deadlines count the time a rule process ran or slept, not the time it queued for a CPU.

    On a loaded machine (other rule processes spinning until their own deadlines, other jobs) a
    correct rule can be kept off the CPU for longer than its window; the time the kernel reports
    it waited in the run queue extends its deadline, at most by one window each time the window
    starts (so a deadline is never more than twice its wall-clock length, and a rule that spins or
    sleeps is judged exactly as before on an idle machine)."""

    def __init__(self, pids: list[int | None], windows: list[float]) -> None:
        self.pids = pids
        self.base = [_runqueue_wait_s(p) for p in pids]
        self.left = list(windows)  # credit still available in the current window

    def reset(self, i: int, window: float) -> None:
        self.base[i], self.left[i] = _runqueue_wait_s(self.pids[i]), window

    def extend(self, i: int, deadline: list[float], now: float) -> bool:
        waited = _runqueue_wait_s(self.pids[i])
        if waited is None or self.base[i] is None:
            return False
        credit = min(waited - self.base[i], self.left[i])
        if credit < 0.01:
            return False
        self.base[i], self.left[i] = waited, self.left[i] - credit
        deadline[i] = max(deadline[i], now) + credit
        return True


def _exchange(items: Sequence[tuple[RuleProcess, bytes, _Want]]) -> list[list[tuple[int, bytes]] | _Failed]:
    """Write each payload to its process and read its expected frames back, all processes
    concurrently, each under its own rolling deadline. Per item: the frames or a _Failed (and
    the process is killed)."""
    sel = selectors.DefaultSelector()
    now = time.monotonic()
    out: list = [None] * len(items)
    frames: list[list] = [[] for _ in items]
    deadline = [now + w.first_s for _, _, w in items]
    starved = _StarvationCredit([rp.proc.pid if rp.proc is not None else None for rp, _, _ in items],
                                [w.first_s for _, _, w in items])
    pending_w: dict[int, memoryview] = {}

    def fail(i: int, reason: str) -> None:
        out[i] = _Failed(reason)
        out[i].frames = frames[i]
        pending_w.pop(i, None)
        rp = items[i][0]
        rp.signal_kill()  # stopped at its deadline, not after the others are reaped (below)
        if rp.proc is not None:
            for f in (rp.proc.stdin, rp.proc.stdout):
                with contextlib.suppress(KeyError, ValueError, OSError):
                    sel.unregister(f.fileno())

    def take(i: int) -> None:
        rp, _, w = items[i]
        while out[i] is None:
            got = rp._take_frame(w.kinds, w.cap, w.seq)
            if got is None:
                return
            frames[i].append(got)
            deadline[i] = time.monotonic() + w.next_s
            starved.reset(i, w.next_s)
            if len(frames[i]) == w.count or got[0] == wire.FATAL:
                out[i] = frames[i]
                with contextlib.suppress(KeyError, ValueError):
                    sel.unregister(rp.proc.stdout.fileno())

    for i, (rp, data, _w) in enumerate(items):
        if not rp.alive():
            out[i] = _Failed("the rule process is not running")
            continue
        if data:
            pending_w[i] = memoryview(data)
            sel.register(rp.proc.stdin.fileno(), selectors.EVENT_WRITE, ("w", i))
        sel.register(rp.proc.stdout.fileno(), selectors.EVENT_READ, ("r", i))
        try:
            take(i)
        except _Failed as f:
            fail(i, f.reason)
    try:
        while any(o is None for o in out):
            live = [deadline[i] for i, o in enumerate(out) if o is None]
            # select first, judge deadlines after: a parent that was itself starved of CPU reads
            # the frames that did arrive before it calls anything late
            timeout = max(0.0, min(min(live) - time.monotonic(), 1.0))
            for key, _ev in sel.select(timeout=timeout):
                mode, i = key.data
                if out[i] is not None:
                    continue
                rp, _data, w = items[i]
                try:
                    if mode == "w":
                        view = pending_w[i]
                        n = os.write(key.fd, view[: 1 << 20])
                        pending_w[i] = view = view[n:]
                        if not view:
                            del pending_w[i]
                            sel.unregister(key.fd)
                        continue
                    chunk = os.read(key.fd, 1 << 20)
                    if not chunk:
                        raise _Failed(f"the rule process ended ({_exit_reason(rp)})")
                    rp._buf += chunk
                    if len(rp._buf) > w.cap + wire.HEADER.size and rp._take_frame(w.kinds, w.cap, w.seq) is None:
                        raise _Failed(f"output limit: more than {w.cap} bytes")
                    take(i)
                except (BlockingIOError, InterruptedError):
                    continue
                except (BrokenPipeError, ConnectionResetError):
                    fail(i, f"the rule process ended ({_exit_reason(rp)})")
                except _Failed as f:
                    fail(i, f.reason)
            now = time.monotonic()
            for i, o in enumerate(out):
                if o is None and now >= deadline[i] and not starved.extend(i, deadline, now):
                    fail(i, "wall-clock deadline exceeded (an endless loop, or far too slow)")
    finally:
        sel.close()
    for i, o in enumerate(out):
        if isinstance(o, _Failed):
            items[i][0].kill()
    return out


def start_all(procs: Sequence[RuleProcess]) -> list[Exception | None]:
    """Start several rule processes at once (imports and lockdown run in parallel). Per
    process: None, or the ConfinementError / RuleLoadError that stopped it. A rule whose module
    fails or hangs at import affects only itself."""
    errs: list[Exception | None] = [None] * len(procs)
    items = [(p, p._spawn(), _Want((wire.READY, wire.FATAL), wire.MAX_TEXT, p.limits.start_s)) for p in procs]
    for i, (p, got) in enumerate(zip(procs, _exchange(items), strict=True)):
        errs[i] = p._ready(got)
    live = [i for i, e in enumerate(errs) if e is None]
    items = [(procs[i], wire.frame_in(wire.GO, None),
              _Want((wire.LOADED, wire.FATAL), wire.MAX_TEXT, procs[i].limits.start_s)) for i in live]
    for i, got in zip(live, _exchange(items), strict=True):
        errs[i] = procs[i]._loaded(got)
    return errs


def _exit_reason(rp: RuleProcess) -> str:
    if rp.proc is None:
        return "killed"
    try:
        code = rp.proc.wait(timeout=2)
    except subprocess.TimeoutExpired:
        return "closed its output"
    if code < 0:
        sig = signal.Signals(-code).name if -code in signal.Signals._value2member_map_ else str(-code)
        return {"SIGXCPU": "CPU time limit exceeded", "SIGKILL": "killed (memory or a limit)",
                "SIGSYS": "a forbidden system call", "SIGSEGV": "crashed (segmentation fault)"}.get(sig, sig)
    return f"exit status {code}"


class RuleExecutor:
    """Confined, warm rule processes for a set of rules.

    ``run(contexts)`` returns ``{rule_id: BatchResult}`` with masks bool [n, K], ok bool [n] and a
    per-sample error text (escaped) for every failed sample. Use as a context manager.
    """

    def __init__(self, rules: Iterable[RuleSource], limits: ExecLimits | None = None) -> None:
        self.limits = limits or ExecLimits()
        self.procs = {r.id: RuleProcess(r, self.limits) for r in rules}
        self._maps: dict[int, tuple[str, bytes, object]] = {}
        self._seq = int.from_bytes(os.urandom(4), "little") >> 1  # results must echo it
        self.started = False
        self.load_errors: dict[str, RuleLoadError] = {}

    def __enter__(self) -> RuleExecutor:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def layers(self) -> dict[str, list[str]]:
        return {rid: p.layers for rid, p in self.procs.items()}

    def start(self) -> None:
        """Start every rule process, in parallel. A missing confinement layer raises
        ConfinementError (nothing runs on this machine); a rule whose module fails to load is
        given up (``load_errors``; its samples fail with that reason) and the others run."""
        try:
            errs = start_all(list(self.procs.values()))
        except BaseException:
            self.close()
            raise
        for (rid, p), err in zip(self.procs.items(), errs, strict=True):
            if isinstance(err, ConfinementError):
                self.close()
                raise err
            if isinstance(err, RuleLoadError):
                self.load_errors[rid] = err
                p.given_up = str(err)
        self.started = True

    def close(self) -> None:
        """Stop every rule process: all SIGKILLed first, then reaped. A Ctrl-C meanwhile waits
        until they are (a second one in the middle would leave the rest running)."""
        with sigint.held():
            for p in self.procs.values():
                p.signal_kill()
            for p in self.procs.values():
                p.kill()
        self.started = False

    def _map_frame(self, ctx) -> tuple[str, bytes]:
        """(map key, MAP frame) of a context's map. Keyed by the MapIndex object (kept alive
        here, so its id is not reused): two maps of one location (tests) stay apart."""
        key = id(ctx.map)
        hit = self._maps.get(key)
        if hit is None or hit[2] is not ctx.map:
            mkey = f"{ctx.location}#{len(self._maps)}"
            hit = (mkey, wire.frame_in(wire.MAP, {"key": mkey, **wire.pack_map(ctx.map)}), ctx.map)
            self._maps[key] = hit
        return hit[0], hit[1]

    def run(self, contexts: Sequence) -> dict[str, wire.BatchResult]:
        """Every rule on every context: ``{rule_id: BatchResult}``. All rule processes work on
        the batch at once; each sample's result must arrive within ``per_sample_s`` of the
        previous one (the first within ``batch_base_s`` more). A process that fails is killed;
        the sample it was on fails, and the rest of the batch goes to a restarted process."""
        if not self.started:
            self.start()
        n = len(contexts)
        if n == 0:
            return {rid: wire.BatchResult(np.zeros((0, 0), bool), np.zeros(0, bool), []) for rid in self.procs}
        ks = {int(c.anchors_global.shape[0]) for c in contexts}
        if len(ks) != 1:
            raise ValueError(f"one batch must have one anchor count, got {sorted(ks)}")
        k = ks.pop()
        maps = [self._map_frame(c) for c in contexts]
        packets = [wire.pack_context(c) for c in contexts]
        for p, (mkey, _) in zip(packets, maps, strict=True):
            p["map_key"] = mkey
        masks = {rid: np.zeros((n, k), bool) for rid in self.procs}
        ok = {rid: np.zeros(n, bool) for rid in self.procs}
        errors: dict[str, list[str | None]] = {rid: [None] * n for rid in self.procs}
        todo = dict.fromkeys(self.procs, 0)  # rule -> index of its first sample not yet done
        while todo:
            items, order = [], []
            self._seq = (self._seq + 1) & 0xFFFFFFFF  # one per round: every frame must echo it
            batches: dict[int, bytes] = {}  # first sample -> the BATCH frame, pickled once
            for rid, first in list(todo.items()):
                p = self.procs[rid]
                if p.given_up is None and not p.alive():
                    try:
                        p.start()
                    except (ConfinementError, RuleLoadError) as exc:
                        p.given_up = str(exc)
                if p.given_up is not None:
                    for j in range(first, n):
                        errors[rid][j] = wire.escape_text(p.given_up)
                    del todo[rid]
                    continue
                if first not in batches:
                    batches[first] = wire.frame_in(wire.BATCH, {"seq": self._seq, "k": k, "packets": packets[first:]})
                p._buf.clear()  # anything that arrived between batches was not asked for
                extra = b"".join(fr for mkey, fr in dict(maps[first:]).items() if mkey not in p.sent_maps)
                p.sent_maps.update(mkey for mkey, _ in maps[first:])
                want = _Want((wire.RESULT,), wire.max_result_bytes(1, k),
                             first_s=self.limits.batch_base_s + self.limits.per_sample_s,
                             next_s=self.limits.per_sample_s, count=n - first, seq=self._seq)
                items.append((p, extra + batches[first], want))
                order.append(rid)
            if not items:
                break
            for rid, got in zip(order, _exchange(items), strict=True):
                p, first = self.procs[rid], todo[rid]
                frames = got.frames if isinstance(got, _Failed) else got
                reason = got.reason if isinstance(got, _Failed) else None
                for j, (_kind, payload) in enumerate(frames, start=first):
                    try:
                        r = wire.parse_result(payload, 1, k)
                    except wire.ProtocolError as exc:
                        reason = str(exc)
                        p.kill()
                        frames = frames[: j - first]
                        break
                    masks[rid][j], ok[rid][j], errors[rid][j] = r.masks[0], r.ok[0], r.errors[0]
                done = first + len(frames)
                if reason is None:
                    p.failures = 0
                    del todo[rid]
                    continue
                p.failures = p.failures + 1 if not frames else 1
                msg = f"rule process failed: {reason}"
                if p.failures >= self.limits.max_failures:
                    p.given_up = f"{msg} ({p.failures} times in a row; rule given up)"
                if done < n:
                    errors[rid][done] = wire.escape_text(msg)
                if done + 1 < n:
                    todo[rid] = done + 1
                else:
                    del todo[rid]
        return {rid: wire.BatchResult(masks[rid], ok[rid], errors[rid]) for rid in self.procs}
