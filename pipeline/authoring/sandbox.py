"""Run an untrusted candidate rule in a separate, limited process.

Containment, outermost first:

* a fresh interpreter (``python -B -s -m pipeline.authoring._sandbox_child``) in its own session,
  in an empty temporary directory with ``HOME`` there and a minimal environment;
* kernel limits set before exec: ``RLIMIT_CPU`` (CPU seconds), ``RLIMIT_AS`` (address space),
  ``RLIMIT_FSIZE = 0`` (no file may grow), ``RLIMIT_NOFILE``, ``RLIMIT_CORE = 0``, and
  ``RLIMIT_NPROC = 0`` (no fork, no threads) for a non-root child; started by root, the child
  first drops to ``nobody`` when ``nobody`` can read the interpreter, else it stays root (where
  NPROC does not bind) and ``SandboxResult.isolation`` says ``same-user``;
* a wall-clock timeout enforced by the parent (the whole process group is killed);
* inside the child, an audit hook and restricted builtins (see ``_sandbox_child``).

The contexts go to the child pickled (the parent is trusted); results come back as JSON only,
never pickle, and are validated here: each must be a bool array of shape [K].
"""

from __future__ import annotations

import contextlib
import json
import os
import pickle
import resource
import shutil
import signal
import site
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.authoring.static_check import Finding

_REPO_ROOT = Path(__file__).resolve().parents[2]
_NOBODY = 65534


@dataclass(frozen=True)
class SandboxLimits:
    """Resource limits of one sandbox run."""

    cpu_s: int = 30  # CPU seconds for the whole child (imports take ~1-2 s)
    wall_s: float = 90.0  # wall clock for the whole child
    per_call_s: float = 15.0  # wall clock for one check(ctx) call
    memory_mb: int = 2048  # address space: the child needs < 400 MB on the mini world
    max_files: int = 64


@dataclass
class SampleOutcome:
    index: int
    ok: bool
    compliant: np.ndarray | None = None  # bool [K] when ok
    error: dict | None = None  # {"type", "message", "lines"}
    cpu_s: float = 0.0


@dataclass
class SandboxResult:
    outcomes: list[SampleOutcome] = field(default_factory=list)
    blocked: list[str] = field(default_factory=list)  # operations the audit hook refused
    load_error: dict | None = None  # the module itself failed to run
    crash: str | None = None  # the child died or was killed (limit reached)
    stdout: str = ""
    wall_s: float = 0.0
    returncode: int | None = None
    n_contexts: int = 0
    isolation: str = ""  # "nobody" (privileges dropped) or "same-user"

    @property
    def ok(self) -> bool:
        return (self.crash is None and self.load_error is None and not self.blocked
                and len(self.outcomes) == self.n_contexts and all(o.ok for o in self.outcomes))

    def findings(self) -> list[Finding]:
        """What went wrong, as findings (fed back to the LLM and shown to the reviewer)."""
        out: list[Finding] = []
        if self.crash:
            out.append(Finding("sandbox-limit", self.crash))
        for b in self.blocked[:10]:
            out.append(Finding("sandbox-blocked", f"the sandbox blocked a forbidden operation: {b}"))
        if self.load_error:
            e = self.load_error
            out.append(Finding("module-error", f"running the module raised {e['type']}: {e['message']}",
                               (e.get("lines") or [0])[-1]))
        seen: set[tuple[str, str]] = set()
        for o in self.outcomes:
            if o.ok or not o.error:
                continue
            key = (o.error["type"], o.error["message"])
            if key in seen:
                continue
            seen.add(key)
            code = {"WrongReturnType": "wrong-return", "WrongReturnShape": "wrong-return",
                    "ContextMutated": "mutates-ctx", "MemoryError": "sandbox-limit"}.get(
                o.error["type"], "runtime-error")
            out.append(Finding(code, f"on trial sample {o.index}: {o.error['type']}: "
                                     f"{o.error['message']}", (o.error.get("lines") or [0])[-1]))
        if not out and len(self.outcomes) != self.n_contexts:
            out.append(Finding("sandbox-limit", f"only {len(self.outcomes)} of {self.n_contexts} "
                                                "samples reported"))
        return out


def _read_roots() -> list[str]:
    roots = {sys.prefix, sys.base_prefix, sys.exec_prefix, str(_REPO_ROOT / "pipeline")}
    roots.update(site.getsitepackages())
    return sorted({os.path.realpath(r) for r in roots})


def _world_accessible(path: str) -> bool:
    """True if every directory on the way to ``path`` is world-traversable and ``path`` readable."""
    p = Path(os.path.realpath(path))
    for d in [*reversed(p.parents), p]:
        try:
            mode = d.stat().st_mode
        except OSError:
            return False
        need = 0o005 if d.is_dir() else 0o004
        if mode & need != need:
            return False
    return True


def can_drop_privileges() -> bool:
    """Root can run the child as ``nobody`` only if ``nobody`` can read the interpreter and code."""
    if os.geteuid() != 0:
        return False
    return all(_world_accessible(p) for p in (sys.executable, *_read_roots()))


def _preexec(limits: SandboxLimits, drop_to_nobody: bool):
    def apply() -> None:
        mem = limits.memory_mb * 1024 * 1024
        resource.setrlimit(resource.RLIMIT_CPU, (limits.cpu_s, limits.cpu_s + 1))
        resource.setrlimit(resource.RLIMIT_AS, (mem, mem))
        resource.setrlimit(resource.RLIMIT_FSIZE, (0, 0))
        resource.setrlimit(resource.RLIMIT_CORE, (0, 0))
        resource.setrlimit(resource.RLIMIT_NOFILE, (limits.max_files, limits.max_files))
        if drop_to_nobody:
            os.setgroups([])
            os.setgid(_NOBODY)
            os.setuid(_NOBODY)
        if os.geteuid() != 0:
            # No new processes or threads (root ignores this limit). Set after any setuid, so
            # exec itself is not refused; numpy starts no threads with OPENBLAS_NUM_THREADS=1.
            resource.setrlimit(resource.RLIMIT_NPROC, (0, 0))
    return apply


_SIGNALS = {
    signal.SIGXCPU: "CPU time limit of {cpu} s exceeded (an endless loop, or far too slow)",
    signal.SIGALRM: "one check(ctx) call ran longer than {call} s",
    signal.SIGXFSZ: "tried to write a file (file size limit 0)",
    signal.SIGSEGV: "the child crashed (segmentation fault)",
    signal.SIGABRT: "the child aborted (often memory exhaustion inside a C library)",
    signal.SIGBUS: "the child crashed (bus error)",
}


def run_in_sandbox(code: str, contexts: list, limits: SandboxLimits | None = None) -> SandboxResult:
    """Run ``code``'s ``check`` on each context in a limited child process."""
    limits = limits or SandboxLimits()
    drop = can_drop_privileges()
    workdir = Path(tempfile.mkdtemp(prefix="shift-sandbox-"))
    os.chmod(workdir, 0o755)  # nobody may enter it, not write it
    payload = pickle.dumps({"code": code, "contexts": list(contexts), "read_roots": _read_roots(),
                            "per_call_s": limits.per_call_s}, protocol=5)
    env = {
        "PATH": "/usr/bin:/bin", "HOME": str(workdir), "PYTHONPATH": str(_REPO_ROOT),
        "PYTHONHASHSEED": "0", "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1",
        "MKL_NUM_THREADS": "1", "LANG": "C.UTF-8", "PYTHONDONTWRITEBYTECODE": "1",
    }
    result = SandboxResult(n_contexts=len(contexts), isolation="nobody" if drop else "same-user")
    t0 = time.monotonic()
    try:
        proc = subprocess.Popen(
            [sys.executable, "-B", "-s", "-m", "pipeline.authoring._sandbox_child"],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
            cwd=workdir, env=env, preexec_fn=_preexec(limits, drop), start_new_session=True,
            close_fds=True,
        )
        try:
            out, err = proc.communicate(payload, timeout=limits.wall_s)
        except subprocess.TimeoutExpired:
            _kill_group(proc)
            out, err = proc.communicate()
            result.crash = f"wall-clock limit of {limits.wall_s:g} s exceeded"
        result.returncode = proc.returncode
    finally:
        shutil.rmtree(workdir, ignore_errors=True)
    result.wall_s = time.monotonic() - t0

    rc = result.returncode
    if result.crash is None and rc is not None and rc < 0:
        sig = -rc
        template = _SIGNALS.get(sig, "the child was killed by signal {sig} (memory exhaustion?)")
        result.crash = template.format(cpu=limits.cpu_s, call=limits.per_call_s, sig=sig)
    if result.crash is None and rc != 0:
        tail = err.decode("utf-8", "replace").strip().splitlines()[-3:]
        result.crash = f"the sandbox child exited with status {rc}: {' | '.join(tail)[:500]}"
    if out:
        _parse_report(out, result, [int(c.num_anchors) for c in contexts])
    elif result.crash is None:
        result.crash = "the sandbox child returned no report"
    return result


def _parse_report(out: bytes, result: SandboxResult, ks: list[int]) -> None:
    try:
        report = json.loads(out.decode("utf-8"))
        result.blocked = [str(b) for b in report.get("blocked", [])][:50]
        result.load_error = report.get("load_error")
        result.stdout = str(report.get("stdout", ""))[:4000]
        for r in report.get("results", [])[: result.n_contexts]:
            o = SampleOutcome(index=int(r["index"]), ok=bool(r.get("ok")), error=r.get("error"),
                              cpu_s=float(r.get("cpu_s", 0.0)))
            if o.ok:
                o.compliant = np.unpackbits(np.frombuffer(bytes.fromhex(r["compliant"]),
                                                          dtype=np.uint8)).astype(bool)[: ks[o.index]]
            result.outcomes.append(o)
    except (ValueError, KeyError, TypeError) as e:
        result.crash = result.crash or f"the sandbox report is malformed ({type(e).__name__}: {e})"


def _kill_group(proc: subprocess.Popen) -> None:
    with contextlib.suppress(ProcessLookupError):  # already gone
        os.killpg(proc.pid, signal.SIGKILL)
