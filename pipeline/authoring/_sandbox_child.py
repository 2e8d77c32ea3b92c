"""Sandbox child: runs one candidate rule on pickled RuleContexts, reports JSON on stdout.

Started by ``pipeline.authoring.sandbox`` as a separate interpreter, already under resource limits
(CPU, address space, files, processes, no file writes), in an empty temporary directory, as an
unprivileged user when started by root. Here, before any candidate code runs:

1. the trusted payload (code + contexts, pickled by the parent) is read from stdin and every
   module a rule may use is imported;
2. the result channel is a private duplicate of fd 1; fds 0-2 are pointed at /dev/null so the
   candidate cannot talk to the parent except through its return value;
3. every context array is made read-only and fingerprinted (a rule must not mutate ctx);
4. an audit hook (PEP 578) blocks file writes and reads outside the Python installation, all
   ``os``/``subprocess``/``socket``/``ctypes`` events, ``compile``/``exec`` of anything but the
   candidate, imports outside the allow-list and restricted attribute reads such as
   ``__globals__``; each attempt is recorded, so swallowing the exception does not hide it;
5. the candidate module runs with restricted builtins (no ``open``/``eval``/``exec``/
   ``__import__`` beyond a guarded import of the allow-list).

The parent never unpickles anything from this process: results are JSON, validated there.
"""

from __future__ import annotations

import builtins
import hashlib
import io
import json
import os
import pickle
import sys
import time
import traceback

from pipeline.authoring.static_check import ALLOWED_IMPORTS as ALLOWED

_PRELOAD = ("numpy", "numpy.linalg", "numpy.random", "shapely", "shapely.geometry", "shapely.ops",
            "shapely.affinity", "shapely.prepared", "shapely.strtree", "math",
            "pipeline.rulekit.api", "pipeline.rulekit.geometry", "pipeline.rulekit.signals")
_SAFE_BUILTINS = (
    "abs", "all", "any", "bool", "dict", "divmod", "enumerate", "filter", "float", "frozenset",
    "int", "isinstance", "issubclass", "iter", "len", "list", "map", "max", "min", "next",
    "pow", "range", "repr", "reversed", "round", "set", "slice", "sorted", "str", "sum", "tuple",
    "zip", "hash", "callable", "chr", "ord", "format", "bin", "hex", "oct", "complex", "bytes",
    "True", "False", "None", "NotImplemented", "Ellipsis", "hasattr", "getattr", "type",
    # exceptions a rule may raise or catch
    "Exception", "ValueError", "TypeError", "KeyError", "IndexError", "ZeroDivisionError",
    "ArithmeticError", "AssertionError", "RuntimeError", "StopIteration", "NotImplementedError",
    "LookupError", "FloatingPointError", "OverflowError", "AttributeError",
)
_MAX_PRINT = 4000
_MAX_MSG = 2000


def _allowed_module(name: str) -> bool:
    return any(name == m or name.startswith(m + ".") for m in ALLOWED)


def _freeze(obj, seen: set[int]) -> None:
    """Make every numpy array reachable from a context read-only (in place)."""
    import dataclasses

    import numpy as np

    if id(obj) in seen:
        return
    seen.add(id(obj))
    if isinstance(obj, np.ndarray):
        obj.flags.writeable = False
        if obj.dtype == object:
            for x in obj.ravel():
                _freeze(x, seen)
    elif dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        for f in dataclasses.fields(obj):
            _freeze(getattr(obj, f.name), seen)
    elif isinstance(obj, dict):
        for v in obj.values():
            _freeze(v, seen)
    elif isinstance(obj, (list, tuple)):
        for v in obj:
            _freeze(v, seen)


def _fingerprint(ctx) -> str:
    """Hash of everything a rule sees, except ``ctx.map.derived``: the rule kit's sanctioned
    per-map cache (e.g. stop-line frames), which helpers fill on first use."""
    import dataclasses

    parts = [getattr(ctx, f.name) for f in dataclasses.fields(ctx) if f.name != "map"]
    parts += [ctx.map.location, ctx.map.layers]
    return hashlib.sha256(pickle.dumps(parts, protocol=5)).hexdigest()


class _Capture(io.StringIO):
    def write(self, s: str) -> int:
        room = _MAX_PRINT - self.tell()
        if room > 0:
            super().write(s[:room])
        return len(s)


def main() -> int:
    chan = os.fdopen(os.dup(1), "w", encoding="utf-8")
    payload = pickle.loads(sys.stdin.buffer.read())  # trusted: written by the parent
    for m in _PRELOAD:
        __import__(m)
    import numpy as np

    code: str = payload["code"]
    contexts = payload["contexts"]
    roots = tuple(os.path.realpath(p) for p in payload["read_roots"])
    per_call_s: float = payload.get("per_call_s", 10.0)

    devnull = os.open(os.devnull, os.O_RDWR)
    for fd in (0, 1, 2):
        os.dup2(devnull, fd)
    captured = _Capture()
    sys.stdout = sys.stderr = captured

    ctx_hash = []
    for ctx in contexts:
        _freeze(ctx, set())
        ctx_hash.append(_fingerprint(ctx))

    compiled = compile(code, "<candidate>", "exec")
    blocked: list[str] = []
    state = {"armed": False}

    def deny(event: str, detail: str = "") -> None:
        msg = f"{event} {detail}".strip()
        if len(blocked) < 50:
            blocked.append(msg[:300])
        raise PermissionError(f"sandbox: blocked {msg[:300]}")

    def _path_ok(path) -> bool:
        if isinstance(path, int):
            return False
        try:
            p = os.path.realpath(os.fsdecode(path))
        except (TypeError, ValueError):
            return False
        return any(p == r or p.startswith(r + os.sep) for r in roots)

    def hook(event: str, args) -> None:
        if not state["armed"]:
            return
        if event == "open":
            path, mode, flags = (tuple(args) + (None, None, None))[:3]
            writes = (mode is not None and any(c in str(mode) for c in "wax+")) or (
                isinstance(flags, int) and flags & (os.O_WRONLY | os.O_RDWR | os.O_CREAT
                                                    | os.O_TRUNC | os.O_APPEND))
            if writes or not _path_ok(path):
                deny("open", f"{path!r} mode={mode!r}")
        elif event in ("os.listdir", "os.scandir"):
            if not _path_ok(args[0] if args else "."):
                deny(event, repr(args[:1]))
        elif event.startswith(("os.", "subprocess.", "socket.", "ctypes.", "shutil.", "pty.",
                               "tempfile.", "webbrowser.", "mmap.", "resource.", "sqlite3.",
                               "urllib.", "http.", "ftplib.", "smtplib.", "winreg.")):
            deny(event, repr(args)[:200])
        elif event == "compile":
            deny(event)
        elif event == "exec":
            if not (args and args[0] is compiled):
                deny(event)
        elif event == "import":
            name = args[0] if args else ""
            if not _allowed_module(name) and not name.startswith(("numpy", "shapely")):
                deny(event, repr(name))
        elif event in ("object.__getattr__", "object.__setattr__", "object.__delattr__",
                       "sys.addaudithook", "sys.settrace", "sys.setprofile", "sys._current_frames",
                       "code.__new__", "function.__new__", "builtins.input", "marshal.loads",
                       "marshal.load", "pickle.find_class", "gc.get_objects", "gc.get_referrers",
                       "gc.get_referents", "cpython.run_command", "cpython.run_module",
                       "cpython.PyInterpreterState_New", "_thread.start_new_thread",
                       "signal.pthread_kill", "sys.set_asyncgen_hooks", "sys.monitoring.register_callback"):
            deny(event, repr(args)[:200])

    real_import = builtins.__import__

    def guarded_import(name, globals=None, locals=None, fromlist=(), level=0):
        full_ok = _allowed_module(name) or (fromlist and all(
            _allowed_module(f"{name}.{f}") for f in fromlist))
        if level or not full_ok:
            deny("import", repr(name))
        return real_import(name, globals, locals, fromlist, level)

    safe = {n: getattr(builtins, n) for n in _SAFE_BUILTINS}
    safe["__import__"] = guarded_import
    safe["print"] = lambda *a, **k: captured.write(" ".join(map(str, a)) + "\n")
    module_globals = {"__builtins__": safe, "__name__": "candidate_rule"}

    def safe_getattr(obj, name, *default):
        if not isinstance(name, str) or name.startswith("_"):
            deny("getattr", repr(name))
        return getattr(obj, name, *default)

    def safe_hasattr(obj, name):
        if not isinstance(name, str) or name.startswith("_"):
            deny("hasattr", repr(name))
        return hasattr(obj, name)

    def safe_type(obj):  # one-argument form only: type(name, bases, dict) builds classes
        return type(obj)

    safe.update(getattr=safe_getattr, hasattr=safe_hasattr, type=safe_type)

    import signal

    report: dict = {"results": [], "blocked": blocked, "load_error": None}
    sys.addaudithook(hook)
    state["armed"] = True
    try:
        exec(compiled, module_globals)  # noqa: S102 - contained: limits + audit hook + builtins
        check = module_globals.get("check")
        if not callable(check):
            raise TypeError("the module defines no callable check(ctx)")
    except BaseException as e:  # SystemExit, MemoryError, ... all reported, none escapes
        state["armed"] = False
        report["load_error"] = _describe(e)
        report["stdout"] = captured.getvalue()
        _emit(chan, report)
        return 0

    for i, ctx in enumerate(contexts):
        k = ctx.num_anchors
        t0 = time.process_time()
        entry: dict = {"index": i, "ok": False}
        try:
            signal.setitimer(signal.ITIMER_REAL, per_call_s)
            out = check(ctx)
            signal.setitimer(signal.ITIMER_REAL, 0)
            state["armed"] = False  # validating the output is the harness's business
            entry.update(_validate(out, k, np))
        except BaseException as e:
            signal.setitimer(signal.ITIMER_REAL, 0)
            state["armed"] = False
            entry["error"] = _describe(e)
        entry["cpu_s"] = round(time.process_time() - t0, 4)
        if _fingerprint(ctx) != ctx_hash[i]:
            entry["ok"] = False
            entry["error"] = entry.get("error") or {
                "type": "ContextMutated", "message": "check() changed the RuleContext it was given"}
        report["results"].append(entry)
        state["armed"] = True
    state["armed"] = False
    report["stdout"] = captured.getvalue()
    _emit(chan, report)
    return 0


def _validate(out, k: int, np) -> dict:
    if not isinstance(out, np.ndarray):
        return {"error": {"type": "WrongReturnType",
                          "message": f"returned {type(out).__name__}, expected numpy bool array of shape ({k},)"}}
    if out.dtype != np.bool_:
        return {"error": {"type": "WrongReturnType",
                          "message": f"returned dtype {out.dtype}, expected bool of shape ({k},)"}}
    if out.shape != (k,):
        return {"error": {"type": "WrongReturnShape",
                          "message": f"returned shape {tuple(out.shape)}, expected ({k},)"}}
    return {"ok": True, "compliant": np.packbits(out).tobytes().hex()}


def _describe(e: BaseException) -> dict:
    tb = [f for f in traceback.extract_tb(e.__traceback__) if f.filename == "<candidate>"]
    return {"type": type(e).__name__, "message": str(e)[:_MAX_MSG],
            "lines": [f.lineno for f in tb][-5:]}


def _emit(chan, report: dict) -> None:
    chan.write(json.dumps(report))
    chan.flush()


if __name__ == "__main__":
    sys.exit(main())
