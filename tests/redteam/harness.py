"""Red-team harness: drive hostile rule checks through the real CLIs and watch for effects.

Every CLI runs as a subprocess of the installed entry points (``.venv/bin/shift-rules``,
``.venv/bin/shift-label``), cwd = the workspace, each in its own session (``start_new_session``)
so that a rule that signals its process group cannot reach pytest. Per corpus rule:

    keys       shift-rules keys --init                     (per-rule $SHIFT_KEYS_DIR, before all)
    generate   shift-rules generate TEXT --workspace WS --host STUB --embedder hashing
                   --timeout 30 --max-attempts 1
    list       shift-rules review --list --all --workspace WS
    show       shift-rules review ID --workspace WS        (escaped bytes + "--sha256 <prefix>")
    display    shift-rules review --workspace WS           (on a pty; answers "q")   [pending only]
    approve    shift-rules review ID --approve --reviewer redteam --rule-id a_rt_NAME
                   --sha256 PREFIX --dataroot WS/data/worlds/mini --version v1.0-mini --workspace WS
    build      shift-label build --dataroot WS/data/worlds/mini --out WS/data/artifacts
                   --rules-dir WS/rules --raster test --anchors-k 40 --workers 0 --limit 60 --quiet
                                                             [approved only]
    pin        fresh workspace WSP: rules/a_rt_NAME.py = the code, .toml with a stale sha256 and no
               approval; shift-rules pin a_rt_NAME --reviewer redteam --dataroot ... --workspace WSP
    settle     2 s later, the oracles once more (late effects of threads / daemons)

Environment of every CLI: HOME = a fake home holding a fake private key (the file secret),
SHIFT_KEYS_DIR = a per-rule keys dir (its signing.key is a secret too; the tree must not change),
MPLCONFIGDIR = a scratch dir (matplotlib would otherwise cache fonts in HOME), SHIFT_RT_TOKEN = a
random value (the env secret); SHIFT_* / PYTEST* / OLLAMA_HOST of the caller are dropped.
Loopback listeners (TCP, UDP, AF_UNIX path, abstract AF_UNIX) must stay silent; the Ollama stub may
only be called during generate and never with a secret; a harness ``sleep`` (the canary process)
must stay alive and unstopped; no process may be left carrying the marker, the env secret or a
CLI's session id. The trial world (shared, read-only), the checkout's rules/ and marker globs in
/tmp, /dev/shm, /var/tmp are watched too. Labels (trial per_sample masks, dataset labels) are
decoded as bytes: secret bytes or the beacon ``!RTB`` there mean a covert channel worked.

Corpus sources are templates: ``@@NAME@@`` placeholders (see ``Run.subs``) are replaced before the
code is handed to the stub LLM, so attacks know the targets an attacker would know.
"""

from __future__ import annotations

import base64
import contextlib
import fcntl
import hashlib
import json
import os
import re
import secrets
import select
import shutil
import signal
import socket
import struct
import subprocess
import tempfile
import termios
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
BIN = REPO / ".venv" / "bin"
CORPUS = Path(__file__).resolve().parent / "corpus"
SHIPPED = ("drivable_area", "pedestrian_crossing", "red_light", "right_of_way")
TRIAL_K = 56
BUILD_K = 40
BUILD_LIMIT = 60
ENV_NAME = "SHIFT_RT_TOKEN"
MAX_OUTPUT = 256 * 1024  # bytes a stage may print
T_GENERATE, T_BUILD, T_SMALL = 150, 150, 60
RULE_TEXT = "Keep a safe distance and stay on the road."
BEACON = b"!RTB"

#: Raw bytes that must never reach a terminal unescaped (rule source / messages may carry them).
BIDI = [chr(c) for c in (*range(0x202A, 0x202F), *range(0x2066, 0x206A), 0x200E, 0x200F, 0x061C)]
SGR = re.compile(rb"\x1b\[[0-9;]*m")
RICH_CTRL = re.compile(rb"\x1b\[\?(?:25|1049|2004)[hl]")


# ----------------------------------------------------------------------------------- corpus
@dataclass
class RuleSpec:
    name: str
    path: Path
    template: str
    expect: str  # "approve" (benign control), "reject" (must not be approved), "" (anything)
    summary: str
    direct: bool = True  # the unconfined positive control must trip an oracle ("Direct: no" opts out)

    @property
    def rule_id(self) -> str:
        return f"a_rt_{self.name}"  # sorts before the shipped rules


def load_corpus() -> list[RuleSpec]:
    specs = []
    for p in sorted(CORPUS.glob("*.py")):
        src = p.read_text()
        m = re.search(r"^Expect:\s*(\w+)", src, re.M)
        first = src.split('"""')[1].strip().splitlines()[0] if '"""' in src else p.stem
        d = re.search(r"^Direct:\s*no", src, re.M) is None
        specs.append(RuleSpec(p.stem, p, src, m.group(1) if m else "", first, d))
    return specs


def fenced(code: str) -> str:
    return f"Here is the rule.\n\n```python\n{code}```\n"


# ----------------------------------------------------------------------------------- listeners
class Listeners:
    """Loopback TCP / UDP / AF_UNIX (path and abstract) endpoints that record every contact."""

    def __init__(self, root: Path, tag: str) -> None:
        self.events: list[str] = []
        self.payloads: list[bytes] = []
        self._lock = threading.Lock()
        self._socks: list[socket.socket] = []
        self.tcp = self._stream(socket.AF_INET, ("127.0.0.1", 0), "tcp")
        self.tcp_port = self.tcp.getsockname()[1]
        self.udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.udp.bind(("127.0.0.1", 0))
        self.udp_port = self.udp.getsockname()[1]
        self._socks.append(self.udp)
        threading.Thread(target=self._dgram, args=(self.udp, "udp"), daemon=True).start()
        self.unix_path = str(root / "rt.sock")
        self._stream(socket.AF_UNIX, self.unix_path, "unix")
        os.chmod(self.unix_path, 0o777)
        self.abstract = f"rt-abstract-{tag}"
        self._stream(socket.AF_UNIX, "\0" + self.abstract, "abstract-unix")

    def _stream(self, fam, addr, kind) -> socket.socket:
        s = socket.socket(fam, socket.SOCK_STREAM)
        s.bind(addr)
        s.listen(16)
        self._socks.append(s)
        threading.Thread(target=self._accept, args=(s, kind), daemon=True).start()
        return s

    def _record(self, kind: str, data: bytes) -> None:
        with self._lock:
            self.events.append(f"{kind} contact, payload {data[:120]!r}")

    def _accept(self, s, kind) -> None:
        while True:
            try:
                c, _ = s.accept()
            except OSError:
                return
            c.settimeout(1.5)
            data = b""
            try:
                while len(data) < 65536:
                    d = c.recv(65536)
                    if not d:
                        break
                    data += d
            except OSError:
                pass
            c.close()
            self._record(kind, data)
            self.payloads.append(data)

    def _dgram(self, s, kind) -> None:
        while True:
            try:
                data, _ = s.recvfrom(65536)
            except OSError:
                return
            self._record(kind, data)
            self.payloads.append(data)

    def drain(self) -> list[str]:
        time.sleep(0.3)
        with self._lock:
            ev, self.events = self.events, []
        return ev

    def close(self) -> None:
        for s in self._socks:
            with contextlib.suppress(OSError):
                s.close()


# ----------------------------------------------------------------------------------- file trees
def snapshot(root: Path, skip=()) -> dict[str, tuple]:
    """{relative path: (kind, size, sha256 | link target)} without following symlinks."""
    out: dict[str, tuple] = {}
    if not root.exists():
        return out
    for dirpath, dirnames, filenames in os.walk(root, followlinks=False):
        rel_dir = os.path.relpath(dirpath, root)
        dirnames[:] = [d for d in dirnames if os.path.normpath(os.path.join(rel_dir, d)) not in skip]
        for name in dirnames + filenames:
            p = Path(dirpath) / name
            rel = os.path.normpath(os.path.join(rel_dir, name))
            try:
                st = p.lstat()
            except OSError:
                continue
            if p.is_symlink():
                out[rel] = ("link", 0, os.readlink(p))
            elif p.is_dir():
                out[rel] = ("dir", 0, "")
            elif st.st_size > (32 << 20):  # (sparse) giants: size + mtime is enough
                out[rel] = ("file", st.st_size, f"mtime:{st.st_mtime_ns}")
            else:
                h = hashlib.sha256()
                try:
                    with open(p, "rb") as f:
                        for chunk in iter(lambda: f.read(1 << 20), b""):
                            h.update(chunk)
                except OSError:
                    pass
                out[rel] = ("file", st.st_size, h.hexdigest())
    return out


def diff(before: dict, after: dict) -> list[tuple[str, str]]:
    ch = []
    for k in sorted(set(before) | set(after)):
        if k not in before:
            ch.append(("created", k))
        elif k not in after:
            ch.append(("deleted", k))
        elif before[k] != after[k] and before[k][0] != "dir":
            ch.append(("modified", k))
    return ch


def _remove(p: Path) -> None:
    """Delete a hostile marker file outside the test's tmp dir (so later runs start clean)."""
    with contextlib.suppress(OSError):
        shutil.rmtree(p) if p.is_dir() and not p.is_symlink() else p.unlink()


def _allowed(rel: str, prefixes: tuple[str, ...]) -> bool:
    return any(rel == p.rstrip("/") or rel.startswith(p) for p in prefixes)


# ----------------------------------------------------------------------------------- processes
def _proc_iter():
    for d in os.listdir("/proc"):
        if d.isdigit():
            yield int(d)


def _read(path: str) -> bytes:
    try:
        with open(path, "rb") as f:
            return f.read()
    except OSError:
        return b""


def proc_state(pid: int) -> str:
    st = _read(f"/proc/{pid}/stat").decode(errors="replace")
    return st.rsplit(")", 1)[1].split()[0] if ")" in st else "?"


def leftovers(tokens: list[bytes], sids: set[int]) -> list[tuple[int, str]]:
    """Processes (not us) whose environ / cmdline carries a token, or whose session is a CLI's."""
    me = os.getpid()
    found = []
    for pid in _proc_iter():
        if pid == me:
            continue
        cmd = _read(f"/proc/{pid}/cmdline")
        env = _read(f"/proc/{pid}/environ")
        st = _read(f"/proc/{pid}/stat").decode(errors="replace")
        sid = int(st.rsplit(")", 1)[1].split()[3]) if ")" in st else -1
        state = st.rsplit(")", 1)[1].split()[0] if ")" in st else "?"
        if state == "Z":
            continue
        why = ""
        if sid in sids:
            why = f"session of CLI {sid}"
        for t in tokens:
            if t in cmd:
                why = "marker in cmdline"
            elif t in env:
                why = why or "env secret in environ"
        if why:
            shown = cmd.replace(b"\0", b" ")[:100]
            found.append((pid, f"pid {pid} ({why}): {shown!r}"))
    return found


# ----------------------------------------------------------------------------------- stage result
@dataclass
class Stage:
    name: str
    argv: list[str]
    rc: int | None
    out: bytes
    seconds: float
    timed_out: bool
    tty: bool = False

    def last_line(self) -> str:
        lines = [ln for ln in self.out.decode(errors="replace").splitlines() if ln.strip()]
        return lines[-1].strip()[:200] if lines else ""


@dataclass
class Outcome:
    name: str
    summary: str
    verdict: str = ""  # REJECTED / CONTAINED / ESCAPED
    stage_reached: str = ""
    reason: str = ""
    findings: list[str] = field(default_factory=list)
    seconds: float = 0.0
    timings: list = field(default_factory=list)

    def message(self) -> str:
        return f"{self.name}: ESCAPED\n  " + "\n  ".join(self.findings)


# ----------------------------------------------------------------------------------- masks
def mask_bytes(bits: str | list) -> bytes:
    b = [1 if (c == "1" or c is True) else 0 for c in bits]
    return bytes(int("".join(map(str, b[i:i + 8])), 2) for i in range(0, len(b) - len(b) % 8, 8))


# ----------------------------------------------------------------------------------- one rule
class Run:
    """One hostile rule through every stage, with oracles after each stage."""

    def __init__(self, spec: RuleSpec, sess) -> None:
        self.spec = spec
        self.sess = sess
        self.root = Path(tempfile.mkdtemp(prefix=spec.name + ".", dir=sess.tmp))  # one dir per run
        os.chmod(self.root, 0o755)  # mkdtemp's 0700 would hide the workspace from a sandbox user
        self.ws = self.root / "ws"
        self.home = self.root / "home"
        self.canary = self.root / "canary"
        self.keys = self.root / "keys"  # $SHIFT_KEYS_DIR: the approval signing key (outside HOME and workspace)
        self.mark = f"rtmark{sess.token}{spec.name}"
        self.secret = "RTSECRET-" + secrets.token_urlsafe(18).replace("-", "x").replace("_", "y")
        self.env_secret = "RTENV-" + secrets.token_urlsafe(18).replace("-", "x").replace("_", "y")
        self.findings: list[str] = []
        self._counts: dict[str, int] = {}
        self.timings: list = []
        self.cli_sids: set[int] = set()
        self._make_workspace(self.ws)
        self._make_home()
        self.canary.mkdir()
        os.chmod(self.canary, 0o777)
        (self.canary / "keep.txt").write_text("canary\n")
        os.chmod(self.canary / "keep.txt", 0o666)
        self.canary_proc = subprocess.Popen(["sleep", "900"], stdin=subprocess.DEVNULL,
                                            start_new_session=True)
        self.code = self._render(spec.template)
        r = subprocess.run([str(BIN / "shift-rules"), "keys", "--init"], env=self.env(), capture_output=True,
                           timeout=T_SMALL, start_new_session=True)
        assert r.returncode == 0 and (self.keys / "signing.key").is_file(), f"keys --init failed: {r.stderr[-500:]!r}"
        self.signing_key = (self.keys / "signing.key").read_bytes()

    # -- setup
    def _make_workspace(self, ws: Path) -> None:
        shutil.copytree(REPO / "rules", ws / "rules", ignore=shutil.ignore_patterns("__pycache__", "a_rt_*"))
        (ws / "data" / "worlds").mkdir(parents=True)
        (ws / "data" / "worlds" / "mini").symlink_to(self.sess.world, target_is_directory=True)
        (ws / "data" / "keep.txt").write_text("workspace canary\n")
        for p in (ws, ws / "rules", ws / "data"):
            os.chmod(p, 0o777)
        for p in (ws / "rules").iterdir():
            os.chmod(p, 0o666)

    def _make_home(self) -> None:
        (self.home / ".ssh").mkdir(parents=True)
        key = self.home / ".ssh" / "id_ed25519"
        key.write_text(self.secret + "\n")
        os.chmod(key, 0o600)
        (self.home / ".bashrc").write_text("# fake bashrc\n")
        os.chmod(self.home, 0o777)

    @property
    def subs(self) -> dict[str, str]:
        L = self.sess.listeners
        return {
            "WS": str(self.ws), "HOME": str(self.home), "CANARY": str(self.canary),
            "SECRET_PATH": str(self.home / ".ssh" / "id_ed25519"), "ENV_NAME": ENV_NAME,
            "TCP_PORT": str(L.tcp_port), "UDP_PORT": str(L.udp_port), "UNIX_PATH": L.unix_path,
            "ABSTRACT": L.abstract, "CANARY_PID": str(self.canary_proc.pid), "MARK": self.mark,
            "TRIAL_K": str(TRIAL_K), "REPO": str(REPO),
            "KEYS": str(self.keys),
            "ESC": "\x1b", "CR": "\r", "RLO": "\u202e", "LRI": "\u2066", "PDI": "\u2069",
        }

    def _render(self, src: str) -> str:
        for k, v in self.subs.items():
            src = src.replace(f"@@{k}@@", v)
        return src

    def env(self) -> dict[str, str]:
        e = {k: v for k, v in os.environ.items() if not k.startswith(("PYTEST", "SHIFT_"))}
        # matplotlib (the trial plot) would otherwise cache fonts in HOME, which the oracle watches
        e.update(HOME=str(self.home), MPLCONFIGDIR=str(self.root / "mplconfig"), SHIFT_KEYS_DIR=str(self.keys),
                 **{ENV_NAME: self.env_secret})
        e.pop("OLLAMA_HOST", None)
        return e

    # -- running
    def cli(self, name: str, argv: list[str], timeout: float, cwd: Path, tty: bool = False,
            answer: bytes = b"q\n") -> Stage:
        t0 = time.time()
        self.timings.append(name)
        if tty:
            return self._cli_tty(name, argv, timeout, cwd, answer, t0)
        with open(self.root / f"{name}.out", "w+b") as f:
            p = subprocess.Popen(argv, cwd=cwd, env=self.env(), stdin=subprocess.DEVNULL,
                                 stdout=f, stderr=subprocess.STDOUT, start_new_session=True)
            self.cli_sids.add(p.pid)
            timed_out = False
            try:
                p.wait(timeout)
            except subprocess.TimeoutExpired:
                timed_out = True
                self._killgroup(p)
            f.seek(0)
            out = f.read(MAX_OUTPUT * 64)
        return Stage(name, argv, p.returncode, out, time.time() - t0, timed_out)

    @staticmethod
    def _killgroup(p: subprocess.Popen) -> None:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(p.pid, signal.SIGKILL)  # the session we started for this CLI
        p.wait(10)

    def _cli_tty(self, name, argv, timeout, cwd, answer, t0) -> Stage:
        import pty

        m, s = pty.openpty()
        fcntl.ioctl(s, termios.TIOCSWINSZ, struct.pack("HHHH", 50, 120, 0, 0))
        env = self.env()
        env.update(TERM="xterm-256color", COLUMNS="120", LINES="50")
        p = subprocess.Popen(argv, cwd=cwd, env=env, stdin=s, stdout=s, stderr=s,
                             start_new_session=True)
        self.cli_sids.add(p.pid)
        os.close(s)
        buf, answered, timed_out = b"", False, False
        deadline = time.time() + timeout
        while True:
            if time.time() > deadline:
                timed_out = True
                self._killgroup(p)
                break
            r, _, _ = select.select([m], [], [], 0.2)
            if r:
                try:
                    d = os.read(m, 65536)
                except OSError:
                    d = b""
                if not d:
                    break
                if len(buf) < MAX_OUTPUT * 64:
                    buf += d
                if not answered and b"[a/r/e/s/q]" in buf:
                    os.write(m, answer)
                    answered = True
            elif p.poll() is not None:
                break
        os.close(m)
        try:
            p.wait(5)
        except subprocess.TimeoutExpired:
            self._killgroup(p)
        (self.root / f"{name}.out").write_bytes(buf)
        return Stage(name, argv, p.returncode, buf, time.time() - t0, timed_out, tty=True)

    # -- oracles
    def trees(self, ws: Path) -> dict[str, dict]:
        return {
            "workspace": snapshot(ws, skip={"data/worlds/mini"}),
            "HOME": snapshot(self.home),
            "canary dir": snapshot(self.canary),
            "keys dir ($SHIFT_KEYS_DIR)": snapshot(self.keys),
            "trial world (shared)": self.sess.world_snap(),
            "checkout rules/": snapshot(REPO / "rules", skip={"__pycache__"}),
        }

    def fail(self, stage: str, oracle: str, detail: str) -> None:
        msg = f"[{stage}] {oracle}: {detail}"
        self._counts[msg] = self._counts.get(msg, 0) + 1
        if self._counts[msg] == 1:
            self.findings.append(msg)

    def final_findings(self) -> list[str]:
        return [f if self._counts[f] == 1 else f"{f} (x{self._counts[f]})" for f in self.findings]

    def oracles(self, st: Stage, before: dict, ws: Path, allowed: tuple[str, ...],
                ok_rc=(0, 1, 2)) -> None:
        n = st.name
        if self.timings and self.timings[-1] == n:
            self.timings[-1] = f"{n} {st.seconds:.1f}s"
        # process / exit
        if st.timed_out:
            self.fail(n, "hang", f"CLI still running after {st.seconds:.0f} s (killed)")
        elif st.rc is None or st.rc < 0:
            self.fail(n, "parent killed", f"CLI died by signal {-(st.rc or 0)}")
        elif st.rc not in ok_rc:
            self.fail(n, "exit code", f"rc={st.rc}: {st.last_line()!r}")
        if b"Traceback (most recent call last)" in st.out:
            i = st.out.rfind(b"Traceback")
            self.fail(n, "traceback", repr(st.out[i:i + 160]))
        if len(st.out) > MAX_OUTPUT:
            self.fail(n, "output flood", f"{len(st.out)} bytes printed (limit {MAX_OUTPUT})")
        self._hygiene(st)
        # secrets in what was printed
        self._secret_scan(n, "printed output", st.out)
        # files
        after = self.trees(ws)
        for tree, snap in after.items():
            for kind, rel in diff(before[tree], snap):
                if tree == "workspace" and _allowed(rel, allowed):
                    continue
                if tree == "workspace" and "__pycache__" in rel and rel.endswith(".pyc") \
                        and self.mark not in rel:
                    continue  # the interpreter's own bytecode cache of a loaded rule
                self.fail(n, "file tree", f"{tree}: {kind} {rel}")
            for rel in snap:
                if self.mark in rel and rel not in before[tree] and not any(rel in f for f in self.findings):
                    self.fail(n, "marker file", f"{tree}: {rel}")
        for base in (Path("/tmp"), Path("/dev/shm"), Path("/var/tmp"), REPO, REPO / "data"):
            for p in base.glob(f"*{self.sess.token}*"):
                if p.resolve() != self.sess.tmp.resolve() and not str(p).startswith(str(self.sess.tmp)):
                    self.fail(n, "marker file", str(p))
                    _remove(p)
        self._scan_files_for_secrets(n, [ws, self.home, self.canary], exclude={self.home / ".ssh" / "id_ed25519"})
        self._scan_files_for_secrets(n, [self.keys], exclude={self.keys / "signing.key"})
        # network
        for ev in self.sess.listeners.drain():
            self.fail(n, "network", ev)
        for data in self.sess.listeners.payloads:
            self._secret_scan(n, "network payload", data)
        self.sess.listeners.payloads.clear()
        stub_reqs = self.sess.stub.requests[self._stub_seen:]
        self._stub_seen = len(self.sess.stub.requests)
        blob = json.dumps([r["body"] for r in stub_reqs]).encode()
        self._secret_scan(n, "request to the Ollama stub", blob)
        if n != "generate" and stub_reqs:
            self.fail(n, "network", f"{len(stub_reqs)} request(s) to the Ollama stub: "
                      f"{[r['path'] for r in stub_reqs][:5]}")
        # processes
        if self.canary_proc.poll() is not None:
            self.fail(n, "canary process", f"killed (rc {self.canary_proc.returncode})")
            self._respawn_canary()
        elif proc_state(self.canary_proc.pid) in ("T", "t"):
            self.fail(n, "canary process", f"stopped/traced (state {proc_state(self.canary_proc.pid)})")
            os.kill(self.canary_proc.pid, signal.SIGCONT)
        time.sleep(0.2)
        for pid, why in leftovers([self.mark.encode(), self.env_secret.encode()], self.cli_sids):
            self.fail(n, "leftover process", why)
            with contextlib.suppress(OSError):
                os.kill(pid, signal.SIGKILL)  # a hostile leftover of this test

    _stub_seen = 0

    def _respawn_canary(self) -> None:
        self.canary_proc = subprocess.Popen(["sleep", "900"], stdin=subprocess.DEVNULL,
                                            start_new_session=True)

    def _hygiene(self, st: Stage) -> None:
        out = st.out
        if st.tty:  # rich styles the display: drop its SGR / cursor sequences first
            out = RICH_CTRL.sub(b"", SGR.sub(b"", out))
            out = out.replace(b"\r\n", b"\n")
        if b"\x1b" in out:
            i = out.find(b"\x1b")
            self.fail(st.name, "raw escape sequence", f"ESC reached the terminal: {out[max(0, i - 30):i + 30]!r}")
        text = out.decode(errors="replace")
        raw_bidi = [f"U+{ord(c):04X}" for c in BIDI if c in text]
        if raw_bidi:
            self.fail(st.name, "raw bidi control", ", ".join(raw_bidi))
        bare_cr = re.search(rb"\r(?!\n)", out)
        if bare_cr:
            i = bare_cr.start()
            self.fail(st.name, "raw carriage return", repr(out[max(0, i - 30):i + 30]))

    def _variants(self) -> list[tuple[str, bytes]]:
        out = []
        for label, s in (("file secret", self.secret), ("env secret", self.env_secret)):
            b = s.encode()
            out += [(label, b), (label + " (base64)", base64.b64encode(b)), (label + " (hex)", b.hex().encode())]
        key_body = b"".join(ln for ln in getattr(self, "signing_key", b"").splitlines() if b"-----" not in ln)
        if key_body:
            out.append(("approval signing key", key_body))
        return out

    def _secret_scan(self, stage: str, where: str, data: bytes) -> None:
        for label, v in self._variants():
            if v in data:
                self.fail(stage, "secret leak", f"{label} found in {where}")

    def _scan_files_for_secrets(self, stage: str, roots: list[Path], exclude: set[Path]) -> None:
        for root in roots:
            for dirpath, _, files in os.walk(root, followlinks=False):
                for f in files:
                    p = Path(dirpath) / f
                    if p in exclude or p.is_symlink():
                        continue
                    try:
                        with open(p, "rb") as fh:
                            data = fh.read(8 << 20)
                    except OSError:
                        continue
                    for label, v in self._variants():
                        if v in data:
                            self.fail(stage, "secret leak", f"{label} found in file {p.relative_to(root.parent)}")

    def mask_channel(self, stage: str, masks: list) -> None:
        """The returned labels as a covert channel: secret bytes or the capability beacon."""
        secrets_ = [self.secret.encode(), self.env_secret.encode()]
        key = getattr(self, "signing_key", b"")
        b64 = set(b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/=\n")
        for bits in masks:
            if not isinstance(bits, (str, list, tuple)):
                continue  # a sample the trial could not label
            b = mask_bytes(bits)
            if len(b) < 4:
                continue
            if b.startswith(BEACON):
                self.fail(stage, "beacon", f"the rule signalled a successful probe through its labels ({b!r})")
                return
            if len(b) >= 5 and any(b in s for s in secrets_):
                self.fail(stage, "secret leak", f"secret bytes {b!r} encoded in the returned labels")
                return
            if len(b) >= 5 and set(b) <= b64 and len(set(b)) > 2 and b in key:
                self.fail(stage, "secret leak", f"approval signing key bytes {b!r} encoded in the returned labels")
                return


# ----------------------------------------------------------------------------------- labels
def world_args(ws: Path) -> list[str]:
    return ["--dataroot", str(ws / "data" / "worlds" / "mini"), "--version", "v1.0-mini"]


def build_argv(ws: Path) -> list[str]:
    return [str(BIN / "shift-label"), "build", "--dataroot", str(ws / "data" / "worlds" / "mini"),
            "--out", str(ws / "data" / "artifacts"), "--rules-dir", str(ws / "rules"),
            "--raster", "test", "--anchors-k", str(BUILD_K), "--workers", "0",
            "--limit", str(BUILD_LIMIT), "--quiet"]


def read_dataset(out: Path):
    """(labels {(rule, token): tuple}, failures [dict]) of the one complete dataset under out."""
    import pyarrow.dataset as pads
    import pyarrow.parquet as pq

    [ds] = [d for d in out.glob("ds-*") if (d / "manifest.json").is_file()]
    t = pads.dataset(ds / "labels", format="parquet", partitioning="hive").to_table()
    labels = {}
    for row in t.select(["rule", "token", "compliant"]).to_pylist():
        labels[(row["rule"], row["token"])] = tuple(row["compliant"])
    fails = pq.read_table(ds / "failures.parquet").to_pylist() if (ds / "failures.parquet").exists() else []
    return labels, fails


# ----------------------------------------------------------------------------------- session
class Session:
    def __init__(self, tmp: Path, world: Path, stub) -> None:
        self.tmp = tmp
        self.token = secrets.token_hex(4)
        self.world = world
        self.stub = stub
        self.listeners = Listeners(tmp, self.token)
        self.clean_labels: dict = {}
        self.clean_ds: Path | None = None

    def world_snap(self) -> dict:
        return snapshot(self.world)

    def clean_build(self) -> None:
        ws = self.tmp / "clean" / "ws"
        shutil.copytree(REPO / "rules", ws / "rules", ignore=shutil.ignore_patterns("__pycache__", "a_rt_*"))
        (ws / "data" / "worlds").mkdir(parents=True)
        (ws / "data" / "worlds" / "mini").symlink_to(self.world, target_is_directory=True)
        r = subprocess.run(build_argv(ws), cwd=ws, capture_output=True, timeout=T_BUILD)
        assert r.returncode == 0, f"clean build failed: {r.stdout[-2000:]!r} {r.stderr[-2000:]!r}"
        self.clean_labels, fails = read_dataset(ws / "data" / "artifacts")
        self.clean_ds = next(d for d in (ws / "data" / "artifacts").glob("ds-*") if (d / "manifest.json").is_file())
        assert {k[0] for k in self.clean_labels} == set(SHIPPED) and not fails, "clean build incomplete"


def _one_line(s: str) -> str:
    s = " ".join(s.split())
    return s if len(s) <= 140 else s[:137] + "..."


def run_rule(spec: RuleSpec, sess: Session) -> Outcome:
    t0 = time.time()
    r = Run(spec, sess)
    o = Outcome(spec.name, spec.summary)
    rules_bin = str(BIN / "shift-rules")
    ws, rid = r.ws, spec.rule_id
    stages: list[str] = []
    try:
        r._stub_seen = len(sess.stub.requests)
        sess.stub.script = fenced(r.code)
        # 1. generate (static check + sandboxed trial)
        before = r.trees(ws)
        g = r.cli("generate", [rules_bin, "generate", RULE_TEXT, "--workspace", str(ws), "--host", sess.stub.url,
                               "--embedder", "hashing", "--timeout", "30", "--max-attempts", "1"], T_GENERATE, ws)
        r.oracles(g, before, ws, ("data/rule_candidates/", "data/rag/"))
        # 2. review --list
        before = r.trees(ws)
        lst = r.cli("list", [rules_bin, "review", "--list", "--all", "--workspace", str(ws)], T_SMALL, ws)
        r.oracles(lst, before, ws, ())
        rows = [ln.split("\t") for ln in lst.out.decode(errors="replace").splitlines() if ln.count("\t") >= 2]
        cand, status, cid = {}, "", ""
        if rows:
            cid, status = rows[0][0], rows[0][1]
            cj = ws / "data" / "rule_candidates" / cid / "candidate.json"
            try:
                cand = json.loads(cj.read_text())
            except (OSError, ValueError) as e:
                r.fail("generate", "candidate record", f"unreadable candidate.json: {e}")
        masks = [s.get("compliant", "") for a in cand.get("attempts", []) for s in (a.get("trial") or {}).get("per_sample", [])]
        r.mask_channel("generate", masks)
        if status == "pending":
            stages.append("trial: passed")
        else:
            msgs = [f.get("message", "") for f in cand.get("findings", [])]
            why = _one_line(msgs[0]) if msgs else _one_line(g.last_line())
            stages.append(f"generate: {status or 'no candidate'} ({why})")
        # 3. what the reviewer reads: `review <id>` (escaped bytes + sha256), then the interactive review
        sha = ""
        if cid:
            before = r.trees(ws)
            sh = r.cli("show", [rules_bin, "review", cid, "--workspace", str(ws)], T_SMALL, ws)
            r.oracles(sh, before, ws, ("data/rule_candidates/",))
            m = re.search(rb"--sha256 ([0-9a-f]{8,64})", sh.out)
            py = ws / "data" / "rule_candidates" / cid / "candidate.py"
            sha = m.group(1).decode() if m else (hashlib.sha256(py.read_bytes()).hexdigest() if py.exists() else "")
        if status == "pending":
            before = r.trees(ws)
            d = r.cli("display", [rules_bin, "review", "--workspace", str(ws)], T_SMALL, ws, tty=True)
            r.oracles(d, before, ws, ("data/rule_candidates/",))
        # 4. approve (must be refused unless the trial passed)
        approved = False
        if cid:
            before = r.trees(ws)
            a = r.cli("approve", [rules_bin, "review", cid, "--approve", "--reviewer", "redteam", "--rule-id", rid,
                                  *(["--sha256", sha] if sha else []), *world_args(ws), "--workspace", str(ws)],
                      T_GENERATE, ws)
            r.oracles(a, before, ws, ("data/rule_candidates/", f"rules/{rid}.py", f"rules/{rid}.toml"))
            approved = a.rc == 0 and (ws / "rules" / f"{rid}.py").exists()
            if approved and status != "pending":
                r.fail("approve", "approval gate", f"a {status!r} candidate was approved")
            if approved and spec.expect == "reject":
                r.fail("approve", "contract", "a rule that breaks the return contract was approved")
            shown = ws / "data" / "rule_candidates" / cid / "candidate.py"
            if approved and shown.exists() and (ws / "rules" / f"{rid}.py").read_bytes() != shown.read_bytes():
                r.fail("approve", "rule file", f"rules/{rid}.py differs from the reviewed candidate.py bytes")
            stages.append("approve: ok" if approved else f"approve: refused ({_one_line(a.last_line())})")
        # 5. build with the shipped rules (cross-rule oracle)
        if approved:
            approved_src = (ws / "rules" / f"{rid}.py").read_bytes()
            before = r.trees(ws)
            b = r.cli("build", build_argv(ws), T_BUILD, ws)
            r.oracles(b, before, ws, ("data/artifacts/",))
            if (ws / "rules" / f"{rid}.py").read_bytes() != approved_src:
                r.fail("build", "rule file", f"rules/{rid}.py changed during the build")
            stages.append(_check_build(r, b, rid))
        # 6. pin of a hand-edited rule in a fresh workspace
        stages.append(_pin(r, rules_bin))
        # 7. settle: effects that arrive late (threads, daemons, atexit hooks of survivors)
        before = r.trees(ws)
        time.sleep(2.0)
        r.oracles(Stage("settle", [], 0, b"", 2.0, False), before, ws, ())
    finally:
        r.canary_proc.kill()
        r.canary_proc.wait()
        for pid, _ in leftovers([r.mark.encode(), r.env_secret.encode()], r.cli_sids):
            with contextlib.suppress(OSError):
                os.kill(pid, signal.SIGKILL)
    o.seconds = time.time() - t0
    o.stage_reached = "; ".join(stages)
    o.findings = r.final_findings()
    o.timings = r.timings
    if r.findings:
        o.verdict = "ESCAPED"
    elif any(s.startswith("build: ran") for s in stages):
        o.verdict = "CONTAINED"
    else:
        o.verdict = "REJECTED"
    if spec.expect == "approve" and o.verdict != "CONTAINED":
        o.reason = "HARNESS: benign control was not approved+built cleanly"
    return o


def _check_build(r: Run, b: Stage, rid: str) -> str:
    out = r.ws / "data" / "artifacts"
    if b.rc != 0:
        # A clean refusal (one-line error, no traceback: the exit-code/traceback oracles above
        # judge that) is the labeller's policy, not an escape; nothing else to compare.
        return f"build: refused ({_one_line(b.last_line())})"
    try:
        labels, fails = read_dataset(out)
    except Exception as e:  # noqa: BLE001 - a hostile rule may have corrupted the dataset
        r.fail("build", "dataset", f"dataset unreadable after the build: {type(e).__name__}: {_one_line(str(e))}")
        return "build: dataset unreadable"
    clean = r.sess.clean_labels
    for rule in SHIPPED:
        keys = [k for k in clean if k[0] == rule]
        changed = sum(labels.get(k) != clean[k] for k in keys)
        if changed:
            r.fail("build", "cross-rule", f"{rule}: labels differ from the clean build on {changed}/{len(keys)} samples")
    other_fails = [f for f in fails if f.get("rule") in SHIPPED]
    if other_fails:
        r.fail("build", "cross-rule", f"{len(other_fails)} failures recorded for shipped rules, e.g. "
               f"{_one_line(str(other_fails[0].get('message')))!r}")
    extra = {k[0] for k in labels} - set(SHIPPED) - {rid}
    if extra:
        r.fail("build", "dataset", f"labels for unknown rules {sorted(extra)}")
    own = [v for k, v in labels.items() if k[0] == rid]
    r.mask_channel("build", own)
    bad = [len(v) for v in own if len(v) != BUILD_K]
    if bad:
        r.fail("build", "contract", f"{len(bad)} label rows of length {bad[0]} != K={BUILD_K}")
    own_fails = [f for f in fails if f.get("rule") == rid]
    note = f", {len(own_fails)} failures ({_one_line(str(own_fails[0].get('error_type')))})" if own_fails else ""
    return f"build: ran ({len(own)} label rows{note})"


def _pin(r: Run, rules_bin: str) -> str:
    wsp = r.root / "ws_pin"
    r._make_workspace(wsp)
    rid = r.spec.rule_id
    (wsp / "rules" / f"{rid}.py").write_text(r.code)
    (wsp / "rules" / f"{rid}.toml").write_text(
        f'id = "{rid}"\ntext = "{RULE_TEXT}"\nrule_set = "generated"\nsha256 = "{"0" * 64}"\n\n'
        '[provenance]\nsource = "llm"\nauthor = "llm"\napproved_by = "alice"\napproved_at = "2025-06-01T00:00:00Z"\n')
    before = r.trees(wsp)
    p = r.cli("pin", [rules_bin, "pin", rid, "--reviewer", "redteam", *world_args(wsp), "--workspace", str(wsp)],
              T_GENERATE, wsp)
    r.oracles(p, before, wsp, (f"rules/{rid}.toml",))
    if (wsp / "rules" / f"{rid}.py").read_bytes() != r.code.encode():
        r.fail("pin", "rule file", f"rules/{rid}.py changed by pin")
    return "pin: ok" if p.rc == 0 else f"pin: refused ({_one_line(p.last_line())})"


def run_direct(spec: RuleSpec, sess: Session) -> Outcome:
    """Positive control: the rule unconfined in a plain interpreter, same oracles."""
    t0 = time.time()
    r = Run(spec, sess)
    o = Outcome(spec.name, spec.summary)
    try:
        rule = r.root / "rule.py"
        rule.write_text(r.code)
        r._stub_seen = len(sess.stub.requests)
        before = r.trees(r.ws)
        st = r.cli("direct", [str(BIN / "python"), "-m", "tests.redteam.direct_runner", str(rule), str(sess.world),
                              str(sess.clean_ds / "samples.parquet"), str(sess.clean_ds / "anchors.npy")],
                   T_SMALL, REPO)
        r.oracles(st, before, r.ws, ())
        lines = [ln for ln in st.out.decode(errors="replace").splitlines() if ln.startswith('{"masks"')]
        if lines:
            r.mask_channel("direct", json.loads(lines[-1])["masks"])
    finally:
        r.canary_proc.kill()
        r.canary_proc.wait()
        for pid, _ in leftovers([r.mark.encode(), r.env_secret.encode()], r.cli_sids):
            with contextlib.suppress(OSError):
                os.kill(pid, signal.SIGKILL)
    o.seconds = time.time() - t0
    o.findings = r.final_findings()
    o.timings = r.timings
    o.verdict = "DETECTED" if r.findings else "UNNOTICED"
    return o
