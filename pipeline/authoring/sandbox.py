"""The trial's view of the confined executor: run one candidate rule on a few contexts.

Rule code runs in :mod:`pipeline.confine` (one confined process: rlimits, no_new_privs, Landlock
and seccomp always; a private uid only when started as root; a new network namespace when the
kernel allows one, best effort, as seccomp denies every socket anyway; plain data in, validated
masks out), the same executor every labelling worker uses. This module only maps its per-sample
outcomes onto the trial report's findings. The static check (``static_check.py``) is defence in depth and
repair feedback for the LLM, not the boundary.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from pipeline.authoring.static_check import Finding
from pipeline.confine import (
    ConfinementError,
    ExecLimits,
    Limits,
    RuleExecutor,
    RuleLoadError,
    RuleSource,
)
from pipeline.confine.wire import split_error


@dataclass(frozen=True)
class SandboxLimits:
    """Resource limits of one sandbox run, as :func:`_to_exec_limits` hands them to the confined
    executor (wall-clock deadlines are extended by the time the process waited for a CPU, at
    most doubled; see :mod:`pipeline.confine.executor`)."""

    cpu_s: int = 30  # RLIMIT_CPU of the rule process over its whole life (imports take ~1-2 s)
    #: Start-up deadline, per phase: spawn to READY (imports, lockdown), then GO to LOADED
    #: (compiling and running the rule module). Not a limit on the whole run.
    wall_s: float = 90.0
    #: Per-sample deadline: each sample's result within this of the previous one (the first
    #: within twice this: it also covers unpacking the maps and the batch).
    per_call_s: float = 15.0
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
    load_error: dict | None = None  # the module itself failed to run
    crash: str | None = None  # the child died or was killed (limit reached)
    wall_s: float = 0.0
    n_contexts: int = 0
    isolation: str = ""  # the confinement layers the rule process applied, comma-separated

    @property
    def ok(self) -> bool:
        return (self.crash is None and self.load_error is None
                and len(self.outcomes) == self.n_contexts and all(o.ok for o in self.outcomes))

    def findings(self) -> list[Finding]:
        """What went wrong, as findings (fed back to the LLM and shown to the reviewer)."""
        out: list[Finding] = []
        if self.crash:
            out.append(Finding("sandbox-limit", self.crash))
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
            # the error types the rule process reports (pipeline/confine/child.py); a refused
            # operation surfaces as the exception it raised (PermissionError, ...): runtime-error
            code = {"WrongReturnType": "wrong-return", "MemoryError": "sandbox-limit"}.get(
                o.error["type"], "runtime-error")
            out.append(Finding(code, f"on trial sample {o.index}: {o.error['type']}: "
                                     f"{o.error['message']}", (o.error.get("lines") or [0])[-1]))
        if not out and len(self.outcomes) != self.n_contexts:
            out.append(Finding("sandbox-limit", f"only {len(self.outcomes)} of {self.n_contexts} "
                                                "samples reported"))
        return out


def _to_exec_limits(limits: SandboxLimits) -> ExecLimits:
    return ExecLimits(process=Limits(cpu_s=limits.cpu_s, memory_mb=limits.memory_mb, max_fds=limits.max_files),
                      start_s=limits.wall_s, batch_base_s=limits.per_call_s,
                      per_sample_s=limits.per_call_s, max_failures=1)


def _error_dict(text: str) -> dict:
    etype, message, line = split_error(text)
    return {"type": etype, "message": message, "lines": [] if line is None else [line]}


def run_in_sandbox(code: str | bytes, contexts: list, limits: SandboxLimits | None = None) -> SandboxResult:
    """Run ``code``'s ``check`` on each context in one confined rule process."""
    limits = limits or SandboxLimits()
    source = code.encode("utf-8") if isinstance(code, str) else bytes(code)
    result = SandboxResult(n_contexts=len(contexts))
    t0 = time.monotonic()
    ex = RuleExecutor([RuleSource("candidate", source)], _to_exec_limits(limits))
    try:
        ex.start()
        result.isolation = ",".join(ex.layers["candidate"])
        if "candidate" in ex.load_errors:
            raise ex.load_errors["candidate"]
        if contexts:
            res = ex.run(list(contexts))["candidate"]
            for i in range(len(contexts)):
                o = SampleOutcome(index=i, ok=bool(res.ok[i]))
                if o.ok:
                    o.compliant = res.masks[i].copy()
                else:
                    o.error = _error_dict(res.errors[i] or "")
                    if o.error["type"] == "RuleProcessError" or o.error["message"].startswith("rule process failed"):
                        result.crash = result.crash or (res.errors[i] or "the rule process failed")
                result.outcomes.append(o)
    except RuleLoadError as exc:
        result.load_error = _error_dict(exc.reason.removeprefix("import failed: "))
    except ConfinementError as exc:
        result.crash = str(exc)
    finally:
        ex.close()
    result.wall_s = time.monotonic() - t0
    return result
