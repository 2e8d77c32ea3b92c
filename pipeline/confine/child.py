"""Entry point of a confined rule process: ``python -s -B -P -m pipeline.confine.child``, started
by :mod:`pipeline.confine.executor` with an environment of its own (``PYTHONPATH`` = the
directory holding this ``pipeline`` package, so the child imports the same trusted code).

Sequence (each step before the next; rule code runs only after step 6):

1. parent-death signal; the result channel becomes a private duplicate of fd 1, and fds 1 and 2
   point at /dev/null (a rule's prints go nowhere);
2. read the INIT frame (rule id, source, limits) from stdin: the rule's source is held as bytes,
   not compiled;
3. import every trusted module a rule may use (after the lockdown nothing outside the
   interpreter's directories can be read, and as the private uid maybe not even those);
4. :func:`pipeline.confine.lockdown.lock_down` (namespaces, uid drop, rlimits, Landlock,
   seccomp); a failure is reported as FATAL and the process exits;
5. report READY with the applied layers and wait for the parent's GO (the parent sends it only
   when every required layer is there, else it kills the process);
6. compile and run the rule module; LOADED or FATAL;
7. loop: MAP frames (a location's layers) and BATCH frames (contexts) in; RESULT frames out.

Everything from step 6 on is untrusted: whatever it writes, the parent validates.
"""

from __future__ import annotations

import os


def _read_exact(fd: int, n: int) -> bytes:
    chunks, got = [], 0
    while got < n:
        b = os.read(fd, min(n - got, 1 << 20))
        if not b:
            raise EOFError
        chunks.append(b)
        got += len(b)
    return b"".join(chunks)


def main() -> None:  # noqa: C901 - one linear sequence, kept in one place on purpose
    from pipeline.confine import lockdown

    lockdown.set_pdeathsig()
    out_fd = os.dup(1)
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, 1)
    os.dup2(devnull, 2)
    os.close(devnull)

    import pickle

    from pipeline.confine import wire

    def send(kind: int, seq: int, payload: bytes) -> None:
        data = wire.frame_out(kind, seq, payload)
        view = memoryview(data)
        while view:
            view = view[os.write(out_fd, view):]

    def recv():
        head = _read_exact(0, wire.IN_HEADER.size)
        magic, kind, length = wire.IN_HEADER.unpack(head)
        if magic != wire.MAGIC_IN:
            raise EOFError
        return kind, pickle.loads(_read_exact(0, length))

    try:
        kind, init = recv()
    except EOFError:
        return
    if kind != wire.INIT:
        return
    # Trusted imports, before the lockdown. Every module the static check allows is here.
    import math  # noqa: F401
    import traceback

    import numpy as np
    import shapely  # noqa: F401
    import shapely.affinity  # noqa: F401
    import shapely.geometry  # noqa: F401
    import shapely.ops  # noqa: F401
    import shapely.prepared  # noqa: F401
    import shapely.strtree  # noqa: F401

    import pipeline.rulekit.api  # noqa: F401
    import pipeline.rulekit.geometry  # noqa: F401
    import pipeline.rulekit.mapindex  # noqa: F401
    import pipeline.rulekit.signals  # noqa: F401

    np.ones(3) @ np.ones(3)  # initialise BLAS before the lockdown (no thread pool: 1 thread)
    limits = lockdown.Limits(**init["limits"])
    try:
        applied = lockdown.lock_down(limits)
    except lockdown.LockdownError as exc:
        send(wire.FATAL, 0, f"confinement failed: {exc}".encode()[: wire.MAX_TEXT])
        return
    send(wire.READY, 0, "\n".join(applied).encode("ascii"))
    try:  # the parent checks the layers; without its GO the rule's source is never compiled
        kind, _ = recv()
    except EOFError:
        return
    if kind != wire.GO:
        return

    # ---- untrusted from here on
    rule_id, source = init["rule_id"], init["source"]
    try:
        code = compile(source, f"<rule {rule_id}>", "exec")
        module: dict = {"__name__": f"shift_rule_{rule_id}", "__builtins__": __builtins__}
        exec(code, module)  # noqa: S102 - confined process; see module docstring
        check = module.get("check")
        if not callable(check):
            raise TypeError("the rule defines no callable check(ctx)")
    except BaseException as exc:  # noqa: BLE001 - reported to the parent, then exit
        line = getattr(exc, "lineno", None)
        send(wire.FATAL, 0, f"import failed: {type(exc).__name__}: {exc} (line {line})".encode(
            "utf-8", "replace")[: wire.MAX_TEXT])
        return
    send(wire.LOADED, 0, b"")

    from pipeline.confine.wire import unpack_context, unpack_map

    class WrongReturnType(TypeError):
        """check(ctx) returned something other than a numpy bool array of shape [K]."""

    maps: dict = {}
    while True:
        try:
            kind, msg = recv()
        except EOFError:
            return
        if kind == wire.MAP:
            try:
                maps[msg["key"]] = unpack_map(msg)
            except Exception:  # noqa: BLE001 - the next batch reports the missing map
                maps.pop(msg.get("key"), None)
            continue
        if kind != wire.BATCH:
            return
        seq, packets, k_expected = msg["seq"], msg["packets"], msg["k"]
        for p in packets:  # one RESULT frame per sample: the parent's deadline is per sample
            mask, error = None, None
            try:
                ctx = unpack_context(p, maps[p["map_key"]])
                res = check(ctx)
                if type(res) is not np.ndarray or res.dtype != np.bool_ or res.shape != (k_expected,):
                    desc = (f"{res.dtype}{list(res.shape)}" if type(res) is np.ndarray
                            else type(res).__name__)
                    raise WrongReturnType(f"check returned {desc}, expected a numpy bool array of shape [{k_expected}]")
                mask = res.astype(np.uint8)
            except BaseException as exc:  # noqa: BLE001 - one failed sample, reported
                tb = traceback.extract_tb(exc.__traceback__)
                line = next((f.lineno for f in reversed(tb) if f.filename == f"<rule {rule_id}>"), None)
                where = f" (line {line})" if line else ""
                try:
                    error = f"{type(exc).__name__}: {exc}{where}"
                except BaseException:  # noqa: BLE001 - an exception whose str() raises
                    error = f"{type(exc).__name__} (unprintable){where}"
            send(wire.RESULT, seq, wire.encode_result([mask], [error], k_expected))


if __name__ == "__main__":
    main()
    os._exit(0)
