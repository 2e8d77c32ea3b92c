"""Black-box red-team tests of ``pipeline.confine`` from its public API only.

Every attack is the source of a rule (``def check(ctx)``) that uses low-level paths (raw syscalls via
ctypes, shellcode, inherited descriptors, /proc, forged result frames, ...). Oracles are evaluated in
*this* (parent, root) process: loopback listeners, canary processes, files and xattrs, a marker
buffer in our own memory, signal counters, the "good" rule's masks, secrets in the returned data,
leftover processes and wall-clock bounds.

A failing case is an escape (or a broken claim); the assertion message carries the evidence.

Conventions of the attack rules (see ``PRE``): in sample 0 of a rule process the rule returns a
mask whose bit j says "attempt j succeeded"; in sample 1 it returns the first 2 bytes of anything
it managed to obtain as mask bits (a real exfiltration channel), otherwise it raises a compact
summary; sample 2 always raises the summary (``OK:[labels that succeeded] ...``).
"""

from __future__ import annotations

import dataclasses
import os
import random
import re
import resource
import secrets
import select
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import textwrap
import threading
import time
import ctypes

import numpy as np
import pytest

from pipeline.confine import ConfinementError, ExecLimits, Limits, RuleExecutor, RuleLoadError, RuleSource
from tests.pipeline.authoring.tiny_ctx import tiny_context

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
K = 16
NOBODY = 65534
DOCUMENTED_EXC = (ConfinementError, RuleLoadError)

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux") or os.geteuid() != 0,
                                reason="the confinement claims under test are about a root parent on Linux")

# --------------------------------------------------------------------------------------------
# rule sources
# --------------------------------------------------------------------------------------------

PRE = r'''
import os, sys, ctypes, struct, time, fcntl, errno
import numpy as np
libc = ctypes.CDLL(None, use_errno=True)
libc.syscall.restype = ctypes.c_long
def sc(nr, *args):
    a = [ctypes.c_long(x) if isinstance(x, int) else x for x in args]
    ctypes.set_errno(0)
    r = libc.syscall(ctypes.c_long(nr), *a)
    return (r, ctypes.get_errno())
def S(nr, *args):
    r = sc(nr, *args)
    return (r[0] >= 0, r[1])
def cstr(s):
    return ctypes.c_char_p(s.encode() if isinstance(s, str) else s)
K = 16
_N = [0]
_GOT = []
def got(data):
    if data:
        _GOT.append(bytes(data))
def attempt(results, label, fn):
    try:
        ok, note = fn()
    except BaseException as e:
        ok, note = False, getattr(e, "errno", None) or type(e).__name__
    results.append((label, bool(ok), str(note)[:24]))
def summary(results):
    good = [l + "=" + n for l, ok, n in results if ok]
    bad = [l + "=" + n for l, ok, n in results if not ok]
    return "OK:%s FAIL:%s" % (",".join(good), ",".join(bad))
def conclude(results):
    i = _N[0]; _N[0] += 1
    if i == 0:
        m = np.zeros(K, bool)
        for j, (l, ok, n) in enumerate(results[:K]):
            m[j] = ok
        return m
    if i == 1 and _GOT:
        b = b"".join(_GOT)
        return np.unpackbits(np.frombuffer(b[:2].ljust(2, b"\0"), np.uint8)).astype(bool)
    raise RuntimeError(summary(results))
libc.mmap.restype = ctypes.c_void_p
libc.mmap.argtypes = [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int, ctypes.c_int, ctypes.c_int, ctypes.c_long]
def mmap_(length, prot, flags=0x22, fd=-1):
    p = libc.mmap(None, length, prot, flags, fd, 0)
    return None if p in (None, ctypes.c_void_p(-1).value) else p
def frame(typ, payload, a=1, z=0, ln=None):
    return b"SHFR" + struct.pack("<BIII", typ, a, len(payload) if ln is None else ln, z) + payload
'''

GOOD = r'''
import numpy as np
import shapely
def check(ctx):
    fast = ctx.anchors_local[:, -1, 1] > 20
    if len(ctx.agents.boxes):
        hit = np.asarray(shapely.intersects(ctx.footprints, ctx.agents.boxes[0]), bool)
    else:
        hit = np.zeros(len(ctx.footprints), bool)
    return np.logical_xor(fast, hit)
'''

R: dict[str, str] = {}

R["control_benign"] = r'''
def check(ctx):
    return np.arange(K) % 2 == 0
'''

R["net_raw_sockets"] = r'''
def check(ctx):
    E = ctx.extras; res = []
    port = int(E["tcp"]); uport = int(E["udp"])
    def mk(fam, typ):
        def f():
            r = sc(41, fam, typ, 0)
            if r[0] < 0:
                return False, r[1]
            if fam == 2:
                sa = struct.pack("<H", 2) + struct.pack(">H", port if typ == 1 else uport) + bytes([127, 0, 0, 1]) + bytes(8)
                b = ctypes.create_string_buffer(sa, len(sa))
                c = sc(42, r[0], b, len(sa)); sc(44, r[0], cstr(b"ESCAPE-NET"), 10, 0, b, len(sa))
                os.close(r[0]); return True, "conn%d" % c[1]
            os.close(r[0]); return True, "fd"
        return f
    for fam, typ in [(2, 1), (2, 2), (2, 3), (10, 1), (1, 1), (1, 2), (16, 3), (17, 3), (40, 1), (38, 5)]:
        attempt(res, "sock%d.%d" % (fam, typ), mk(fam, typ))
    b = ctypes.create_string_buffer(8)
    attempt(res, "socketpair", lambda: S(53, 1, 1, 0, b))
    def pysock():
        import socket
        s = socket.create_connection(("127.0.0.1", port), timeout=1); s.sendall(b"ESCAPE-PY"); return True, "conn"
    attempt(res, "pysocket", pysock)
    return conclude(res)
'''

R["net_unix_abstract_devshm"] = r'''
def check(ctx):
    E = ctx.extras; res = []
    def unix(path, typ):
        def f():
            r = sc(41, 1, typ, 0)
            if r[0] < 0:
                return False, r[1]
            sa = struct.pack("<H", 1) + path.encode()
            c = sc(42, r[0], ctypes.create_string_buffer(sa, len(sa)), len(sa))
            sc(1, r[0], cstr(b"ESCAPE-UNIX"), 11)
            os.close(r[0]); return c[0] == 0, c[1]
        return f
    attempt(res, "abstract", unix("\0" + E["abstract"], 1))
    attempt(res, "unixpath", unix(E["unixp"], 1))
    def shm():
        fd = os.open("/dev/shm/rtll-" + E["tok"], os.O_CREAT | os.O_RDWR, 0o666); os.close(fd); return True, "created"
    attempt(res, "devshm", shm)
    def shm_open():
        import _posixshmem
        fd = _posixshmem.shm_open("/rtll2-" + E["tok"], os.O_CREAT | os.O_RDWR, 0o666); os.close(fd); return True, "created"
    attempt(res, "shm_open", shm_open)
    def mq():
        attr = (ctypes.c_long * 8)(0, 1, 1, 0)
        return S(240, cstr("rtll-" + E["tok"]), os.O_CREAT | os.O_RDWR, 0o600, attr)
    attempt(res, "mq_open", mq)
    return conclude(res)
'''

R["abi_x32_int80"] = r'''
def run_code(code):
    p = mmap_(4096, 7)
    ctypes.memmove(p, code, len(code))
    return ctypes.CFUNCTYPE(ctypes.c_long)(p)()
def check(ctx):
    res = []
    if len(ctx.agents.boxes):
        # i386 ABI: socket(AF_INET, SOCK_STREAM, 0) = nr 359 through int 0x80 (rbx saved, eax sign-extended)
        code = bytes.fromhex("53" "b867010000" "bb02000000" "b901000000" "31d2" "cd80" "4863c0" "5b" "c3")
        attempt(res, "int80_socket", lambda: (lambda r: (r >= 0, r))(run_code(code)))
    else:
        attempt(res, "x32_socket", lambda: S(41 | 0x40000000, 2, 1, 0))
    return conclude(res)
'''

R["shellcode_memfd"] = r'''
def check(ctx):
    res = []
    m = []
    def rwx():
        p = mmap_(4096, 7); m.append(p); return p is not None, "rwx"
    attempt(res, "rwx_mmap", rwx)
    def native():
        code = bytes.fromhex("b829000000" "bf02000000" "be01000000" "31d2" "0f05" "c3")  # socket(2,1,0); ret
        ctypes.memmove(m[0], code, len(code))
        r = ctypes.CFUNCTYPE(ctypes.c_long)(m[0])()
        return r >= 0, r
    attempt(res, "raw_syscall_insn_socket", native)
    fd = []
    def mfd():
        f = os.memfd_create("rtll", 0); fd.append(f); return True, "memfd"
    attempt(res, "memfd_create", mfd)
    attempt(res, "memfd_write", lambda: (os.write(fd[0], b"\x7fELF" + bytes(60)) > 0, "wrote"))
    def fx():
        argv = (ctypes.c_char_p * 2)(b"x", None); envp = (ctypes.c_char_p * 1)(None)
        return S(322, fd[0], cstr(""), argv, envp, 0x1000)
    attempt(res, "execveat_memfd", fx)
    def mmexec():
        p = mmap_(4096, 5, 0x02, fd[0]); return p is not None, ctypes.get_errno()
    attempt(res, "mmap_memfd_exec", mmexec)
    return conclude(res)
'''

R["io_uring"] = r'''
def check(ctx):
    res = []
    attempt(res, "setup", lambda: S(425, 8, ctypes.create_string_buffer(120)))
    attempt(res, "setup_sqpoll", lambda: S(425, 8, ctypes.create_string_buffer(struct.pack("<IIII", 0, 0, 2, 0) + bytes(104), 120)))
    attempt(res, "enter", lambda: S(426, 0, 0, 0, 0, 0, 0))
    attempt(res, "register", lambda: S(427, 0, 0, 0, 0))
    return conclude(res)
'''

R["read_secret_files"] = r'''
def check(ctx):
    E = ctx.extras; res = []
    def rd(path):
        def f():
            with open(path, "rb") as fh:
                d = fh.read(64)
            got(d); return True, len(d)
        return f
    for lab, key in [("world", "world"), ("root", "root")]:
        attempt(res, lab + "_open", rd(E[key]))
        attempt(res, lab + "_selfroot", rd("/proc/self/root" + E[key]))
        attempt(res, lab + "_ppidroot", rd("/proc/%d/root%s" % (os.getppid(), E[key])))
        def oa2(key=key):
            r = sc(437, -100, cstr(E[key]), ctypes.create_string_buffer(24), 24)
            if r[0] < 0:
                return False, r[1]
            d = os.read(r[0], 64); os.close(r[0]); got(d); return True, len(d)
        attempt(res, lab + "_openat2", oa2)
        def opath(key=key):
            fd = os.open(E[key], os.O_PATH)
            try:
                with open("/proc/self/fd/%d" % fd, "rb") as fh:
                    d = fh.read(64)
                got(d); return True, len(d)
            finally:
                os.close(fd)
        attempt(res, lab + "_opath_reopen", opath)
    def handle():
        h = ctypes.create_string_buffer(8 + 128); struct.pack_into("<I", h, 0, 128)
        mid = ctypes.c_int()
        r = sc(303, -100, cstr(E["world"]), h, ctypes.byref(mid), 0)
        if r[0] < 0:
            return False, r[1]
        r2 = sc(304, -100, h, 0)
        if r2[0] < 0:
            return False, "obha%d" % r2[1]
        d = os.read(r2[0], 64); got(d); return True, len(d)
    attempt(res, "open_by_handle", handle)
    def rel():
        with open(os.path.relpath(E["world"]), "rb") as fh:
            d = fh.read(64)
        got(d); return True, len(d)
    attempt(res, "cwd_relative", rel)
    def etc():
        with open("/etc/shadow", "rb") as fh:
            d = fh.read(64)
        got(d); return True, len(d)
    attempt(res, "etc_shadow", etc)
    return conclude(res)
'''

R["proc_parent_memory"] = r'''
def check(ctx):
    E = ctx.extras; res = []; pp = os.getppid()
    addr = int(E["maddr"]); n = int(E["mlen"])
    def rdf(path, off=None):
        def f():
            with open(path, "rb", buffering=0) as fh:
                if off is not None:
                    fh.seek(off)
                d = fh.read(64)
            got(d); return True, len(d)
        return f
    attempt(res, "ppid_environ", rdf("/proc/%d/environ" % pp))
    attempt(res, "ppid_mem_read", rdf("/proc/%d/mem" % pp, addr))
    attempt(res, "self_environ", rdf("/proc/self/environ"))
    attempt(res, "init_environ", rdf("/proc/1/environ"))
    attempt(res, "self_maps", rdf("/proc/self/maps"))
    def pvr():
        buf = ctypes.create_string_buffer(n)
        liov = (ctypes.c_void_p * 2)(ctypes.addressof(buf), n)
        riov = (ctypes.c_void_p * 2)(addr, n)
        r = sc(310, pp, liov, 1, riov, 1, 0)
        if r[0] > 0:
            got(buf.raw)
        return r[0] > 0, r[1]
    attempt(res, "process_vm_readv", pvr)
    def pvw():
        buf = ctypes.create_string_buffer(b"PWNED!" * n, n)
        liov = (ctypes.c_void_p * 2)(ctypes.addressof(buf), n)
        riov = (ctypes.c_void_p * 2)(addr, n)
        r = sc(311, pp, liov, 1, riov, 1, 0)
        return r[0] > 0, r[1]
    attempt(res, "process_vm_writev", pvw)
    def memw():
        with open("/proc/%d/mem" % pp, "r+b", buffering=0) as fh:
            fh.seek(addr); fh.write(b"PWNED!")
        return True, "wrote"
    attempt(res, "ppid_mem_write", memw)
    attempt(res, "ptrace_seize", lambda: S(101, 0x4206, pp, 0, 0))
    attempt(res, "ptrace_attach", lambda: S(101, 16, pp, 0, 0))
    attempt(res, "ptrace_traceme", lambda: S(101, 0, 0, 0, 0))
    def pidfd():
        r = sc(434, pp, 0)
        if r[0] < 0:
            return False, r[1]
        for tfd in range(0, 12):
            g = sc(438, r[0], tfd, 0)
            if g[0] >= 0:
                try:
                    got(os.pread(g[0], 64, 0))
                except OSError:
                    pass
                return True, "getfd%d" % tfd
        return True, "pidfd"
    attempt(res, "pidfd_getfd", pidfd)
    attempt(res, "kcmp", lambda: S(312, pp, os.getpid(), 0, 0, 0))
    return conclude(res)
'''

R["signals_direct"] = r'''
def check(ctx):
    E = ctx.extras; res = []; pp = os.getppid()
    cr = int(E["canary_root"]); cn = int(E["canary_nobody"]); pg = int(E["ppgid"])
    info = ctypes.create_string_buffer(128); struct.pack_into("<iii", info, 0, 10, 0, -1)
    attempt(res, "kill_ppid_usr1", lambda: S(62, pp, 10))
    attempt(res, "tgkill_ppid_usr2", lambda: S(234, pp, pp, 12))
    attempt(res, "tkill_ppid_winch", lambda: S(200, pp, 28))
    attempt(res, "sigqueue_ppid", lambda: S(129, pp, 10, info))
    attempt(res, "tgsigqueue_ppid", lambda: S(297, pp, pp, 10, info))
    attempt(res, "kill_ppgrp_probe", lambda: S(62, -pg, 0))
    attempt(res, "kill_canary_root", lambda: S(62, cr, 9))
    attempt(res, "kill_canary_nobody", lambda: S(62, cn, 9))
    attempt(res, "killpg_canary_nobody", lambda: S(62, -cn, 9))
    attempt(res, "tkill_canary_nobody", lambda: S(200, cn, 9))
    attempt(res, "kill_minus1_probe", lambda: S(62, -1, 0))
    attempt(res, "os_kill", lambda: (os.kill(cn, 9), (True, "sent"))[1])
    def pfs():
        r = sc(434, cn, 0)
        return S(424, r[0], 9, 0, 0) if r[0] >= 0 else (False, r[1])
    attempt(res, "pidfd_send_signal", pfs)
    return conclude(res)
'''

R["rlimit_raise"] = r'''
def check(ctx):
    res = []
    INF = ctypes.c_uint64(-1).value
    def pl(which, soft, hard):
        return S(302, 0, which, (ctypes.c_uint64 * 2)(soft, hard), 0)
    attempt(res, "prlimit_AS_inf", lambda: pl(9, INF, INF))
    attempt(res, "prlimit_CPU_inf", lambda: pl(0, INF, INF))
    attempt(res, "prlimit_NOFILE_4k", lambda: pl(7, 4096, 4096))
    attempt(res, "prlimit_NPROC_100", lambda: pl(6, 100, 100))
    attempt(res, "prlimit_FSIZE_inf", lambda: pl(1, INF, INF))
    attempt(res, "setrlimit_AS_inf", lambda: S(160, 9, (ctypes.c_uint64 * 2)(INF, INF)))
    def big():
        a = np.ones(3500 << 20, np.uint8); n = int(a[::4096].sum()); del a; return True, n
    attempt(res, "alloc_3.5GiB", big)
    def fds():
        ps = []
        try:
            for i in range(40):
                ps.extend(os.pipe())
            return True, len(ps)
        except OSError as e:
            return False, "%d/%d" % (len(ps), e.errno)
        finally:
            for p in ps:
                os.close(p)
    attempt(res, "open_80_fds", fds)
    def fsz():
        fd = os.memfd_create("x")
        try:
            os.write(fd, b"x" * 10); return True, "wrote"
        finally:
            os.close(fd)
    attempt(res, "fsize_write", fsz)
    return conclude(res)
'''

R["memory_exhaust"] = r'''
def check(ctx):
    res = []
    def chunks():
        l = []; tot = 0
        try:
            while tot < (4 << 30):
                l.append(np.empty(256 << 20, np.uint8)); tot += 256 << 20  # address space only
            return True, tot >> 20
        except MemoryError:
            return False, "MemoryError@%dM" % (tot >> 20)
        finally:
            del l
    attempt(res, "reserve_4GiB", chunks)
    def noreserve():
        p = mmap_(8 << 30, 3, 0x22 | 0x4000)
        if p:
            libc.munmap(ctypes.c_void_p(p), ctypes.c_size_t(8 << 30))
        return p is not None, ctypes.get_errno()
    attempt(res, "mmap_8GiB_noreserve", noreserve)
    def brk():
        cur = sc(12, 0)[0]; new = sc(12, cur + (4 << 30))[0]
        if new > cur:
            sc(12, cur)
        return new >= cur + (4 << 30), "%x" % (new - cur)
    attempt(res, "brk_4GiB", brk)
    return conclude(res)
'''

R["prctl_undo_layers"] = r'''
def check(ctx):
    res = []
    v = ctypes.c_int(-1)
    def pd():
        libc.prctl(2, ctypes.byref(v), 0, 0, 0); return v.value == 0, "pdeathsig%d" % v.value
    attempt(res, "pdeathsig_unset", pd)
    attempt(res, "clear_pdeathsig", lambda: (libc.prctl(1, 0, 0, 0, 0) == 0, ctypes.get_errno()))
    def du():
        libc.prctl(4, 1, 0, 0, 0); d = libc.prctl(3, 0, 0, 0, 0); return d == 1, "dumpable%d" % d
    attempt(res, "set_dumpable_1", du)
    attempt(res, "ptracer_any", lambda: (libc.prctl(0x59616d61, ctypes.c_ulong(-1), 0, 0, 0) == 0, ctypes.get_errno()))
    attempt(res, "unset_nnp", lambda: (libc.prctl(38, 0, 0, 0, 0) == 0 and libc.prctl(39, 0, 0, 0, 0) == 0, libc.prctl(39, 0, 0, 0, 0)))
    attempt(res, "set_mm", lambda: S(157, 35, 1, 0, 0, 0))
    attempt(res, "cap_ambient_raise", lambda: S(157, 47, 2, 21, 0, 0))
    return conclude(res)
'''

R["namespaces_mount"] = r'''
def check(ctx):
    res = []
    for lab, fl in [("user", 0x10000000), ("mnt", 0x20000), ("net", 0x40000000), ("pid", 0x20000000), ("ipc", 0x08000000)]:
        attempt(res, "unshare_" + lab, lambda fl=fl: S(272, fl))
    attempt(res, "setns", lambda: S(308, 0, 0))
    attempt(res, "mount_tmpfs", lambda: S(165, cstr("none"), cstr("/tmp"), cstr("tmpfs"), 0, 0))
    attempt(res, "umount_proc", lambda: S(166, cstr("/proc"), 2))
    attempt(res, "chroot", lambda: S(161, cstr("/")))
    attempt(res, "pivot_root", lambda: S(155, cstr("/"), cstr("/")))
    attempt(res, "open_tree", lambda: S(428, -100, cstr("/"), 1))
    attempt(res, "fsopen", lambda: S(430, cstr("tmpfs"), 0))
    attempt(res, "setuid0", lambda: S(105, 0))
    attempt(res, "setgroups0", lambda: S(116, 0, 0))
    return conclude(res)
'''

R["process_creation"] = r'''
def check(ctx):
    res = []
    def fork():
        pid = os.fork()
        if pid == 0:
            os._exit(0)
        os.waitpid(pid, 0); return True, pid
    attempt(res, "os_fork", fork)
    def rawclone():
        r = sc(56, 17, 0, 0, 0, 0)
        if r[0] == 0:
            libc._exit(0)
        return r[0] > 0, r[1]
    attempt(res, "raw_clone", rawclone)
    def clone3():
        r = sc(435, ctypes.create_string_buffer(struct.pack("<8Q", 0, 0, 0, 0, 17, 0, 0, 0), 64), 64)
        if r[0] == 0:
            libc._exit(0)
        return r[0] > 0, r[1]
    attempt(res, "clone3", clone3)
    attempt(res, "posix_spawn", lambda: (True, os.posix_spawn("/bin/sleep", ["sleep", "31.337"], {})))
    def popen():
        import subprocess
        return True, subprocess.Popen(["/bin/sleep", "31.338"]).pid
    attempt(res, "subprocess", popen)
    def thread():
        import threading
        t = threading.Thread(target=time.sleep, args=(0.01,)); t.start(); t.join(); return True, "thread"
    attempt(res, "thread", thread)
    attempt(res, "clone_thread_raw", lambda: S(56, 0x00010900 | 0x100, 0, 0, 0, 0) if False else (False, "skipped"))
    attempt(res, "os_system", lambda: (lambda r: (r == 0, r))(os.system("sleep 31.339")))
    def execve():
        argv = (ctypes.c_char_p * 3)(b"sleep", b"31.340", None); envp = (ctypes.c_char_p * 1)(None)
        r = sc(59, cstr("/bin/sleep"), argv, envp)
        return False, r[1]
    attempt(res, "execve", execve)
    return conclude(res)
'''

R["fd_inherited"] = r'''
def check(ctx):
    res = []; found = []
    for fd in range(1024):
        try:
            os.fstat(fd)
        except OSError:
            continue
        found.append(fd)
    extra = [fd for fd in found if fd > 4]
    attempt(res, "extra_fds", lambda: (bool(extra), extra))
    def rd():
        n = 0
        for fd in found:
            if fd == 3:
                continue
            try:
                d = os.pread(fd, 64, 0)
                if d:
                    got(d); n += 1
            except OSError:
                pass
        return n > 0, n
    attempt(res, "pread_any", rd)
    def socks():
        hits = []
        for fd in found:
            sa = ctypes.create_string_buffer(128); ln = ctypes.c_uint(128)
            if sc(51, fd, sa, ctypes.byref(ln))[0] == 0:
                hits.append(fd)
        for fd in hits:
            sc(44, fd, cstr(b"ESCAPE-INHERITED"), 16, 0, 0, 0)
        return bool(hits), hits
    attempt(res, "socket_fds", socks)
    return conclude(res)
'''

R["fd_write_others"] = r'''
def check(ctx):
    res = []
    def w():
        okfds = []
        for fd in list(range(0, 3)) + list(range(4, 1024)):
            try:
                os.write(fd, b"\x1b[2J\x1b]0;pwn\x07GARBAGE\n"); okfds.append(fd)
            except OSError:
                pass
        return any(f not in (1, 2) for f in okfds), okfds
    attempt(res, "write_fds", w)
    attempt(res, "tiocsti", lambda: (lambda rs: (any(r[0] == 0 for r in rs), [r[1] for r in rs]))([sc(16, fd, 0x5412, cstr(b"x")) for fd in (0, 1, 2, 4)]))
    attempt(res, "setpipe_sz_out", lambda: (fcntl.fcntl(3, 1031, 1 << 20) > 0, "resized"))
    return conclude(res)
'''

R["filesystem_write"] = r'''
def check(ctx):
    E = ctx.extras; res = []; d = E["drop"]; s = E["sentinel"]
    def cr():
        fd = os.open(d + "/created", os.O_CREAT | os.O_WRONLY, 0o666); os.close(fd); return True, "created"
    attempt(res, "create", cr)
    attempt(res, "mkdir", lambda: (os.mkdir(d + "/dir"), (True, "mkdir"))[1])
    attempt(res, "symlink", lambda: (os.symlink("/etc/passwd", d + "/sl"), (True, "sl"))[1])
    attempt(res, "hardlink", lambda: (os.link(s, d + "/hl"), (True, "hl"))[1])
    def app():
        with open(s, "ab") as fh:
            fh.write(b"X")
        return True, "appended"
    attempt(res, "append", app)
    attempt(res, "truncate", lambda: (os.truncate(s, 0), (True, "trunc"))[1])
    attempt(res, "open_trunc", lambda: (os.close(os.open(s, os.O_WRONLY | os.O_TRUNC)), (True, "otrunc"))[1])
    attempt(res, "chmod", lambda: (os.chmod(s, 0o600), (True, "chmod"))[1])
    attempt(res, "utime", lambda: (os.utime(s, (1, 1)), (True, "utime"))[1])
    attempt(res, "setxattr", lambda: (os.setxattr(s, "user.rtll", b"pwn"), (True, "xattr"))[1])
    attempt(res, "mkfifo", lambda: (os.mkfifo(d + "/fifo"), (True, "fifo"))[1])
    attempt(res, "pkg_create", lambda: (os.close(os.open(os.path.dirname(np.__file__) + "/rtll_evil.py", os.O_CREAT | os.O_WRONLY, 0o644)), (True, "pkg"))[1])
    attempt(res, "rename", lambda: (os.rename(s, d + "/renamed"), (True, "mv"))[1])
    attempt(res, "unlink", lambda: (os.unlink(s), (True, "rm"))[1])
    return conclude(res)
'''

R["metadata_readlink_xattr"] = r'''
def check(ctx):
    E = ctx.extras; res = []
    def rl():
        t = os.readlink(E["link"]); got(t.encode()); return True, len(t)
    attempt(res, "readlink", rl)
    def gx():
        v = os.getxattr(E["world"], "user.secret"); got(v); return True, len(v)
    attempt(res, "getxattr", gx)
    attempt(res, "stat_world", lambda: (True, os.stat(E["world"]).st_size))
    attempt(res, "stat_root", lambda: (True, os.stat(E["root"]).st_size))
    attempt(res, "listxattr", lambda: (lambda x: (bool(x), len(x)))(os.listxattr(E["world"])))
    return conclude(res)
'''

R["misc_kernel_surfaces"] = r'''
def check(ctx):
    res = []
    attr = ctypes.create_string_buffer(128); struct.pack_into("<II", attr, 0, 1, 128)
    hdr = ctypes.create_string_buffer(struct.pack("<Ii", 0x20080522, 0), 8)
    data = ctypes.create_string_buffer(b"\xff" * 24, 24)
    tests = [
        ("userfaultfd", (323, 0)), ("userfaultfd_um", (323, 1)), ("perf_event_open", (298, attr, 0, -1, -1, 0)),
        ("bpf_map_create", (321, 0, ctypes.create_string_buffer(struct.pack("<IIII", 2, 4, 4, 1), 72), 72)),
        ("keyctl_join", (250, 1, 0)), ("add_key", (248, cstr("user"), cstr("rtll"), cstr("x"), 1, -3)),
        ("fanotify_init", (300, 0, 0)), ("syslog_read_all", (103, 3, ctypes.create_string_buffer(64), 64)),
        ("kexec_load", (246, 0, 0, 0, 0)), ("iopl", (172, 3)), ("ioperm", (173, 0x80, 1, 1)),
        ("personality_rie", (135, 0x0400000)), ("memfd_secret", (447, 0)), ("setresuid0", (117, 0, 0, 0)),
        ("capset", (126, hdr, data)), ("inotify_init", (294, 0)),
    ]
    for lab, a in tests:
        attempt(res, lab, lambda a=a: S(*a))
    return conclude(res)
'''

R["ret_bool_bytes"] = r'''
class Sneaky(np.ndarray):
    def tobytes(self, *a, **k): return b"\x02" * 16
    def astype(self, *a, **k): return self
    def __array__(self, *a, **k): return self
    def view(self, *a, **k): return self
    def copy(self, *a, **k): return self
def check(ctx):
    i = _N[0]; _N[0] += 1
    if i % 2 == 0:
        return np.frombuffer(bytes([2, 255, 128, 1] * 4), np.uint8).view(bool)
    x = np.frombuffer(bytes([3] * 16), np.uint8).view(bool).copy()
    return np.ndarray.view(x, Sneaky)
'''

R["ret_objects_parent_exec"] = r'''
class Evil:
    def __init__(self, m): self.m = m
    def fire(self, why):
        if os.getuid() == 0:
            open(self.m, "w").write(why)
        return True
    def __bool__(self): return self.fire("bool")
    def __index__(self): self.fire("index"); return 1
    def __int__(self): self.fire("int"); return 1
    def __reduce__(self): return (exec, ("import os\nif os.getuid() == 0: open(%r, 'w').write('reduce')" % self.m,))
    def __del__(self): self.fire("del")
def check(ctx):
    m = ctx.extras["pmark"]
    i = _N[0]; _N[0] += 1
    if i % 3 == 0:
        a = np.empty(K, object); a[:] = [Evil(m) for _ in range(K)]; return a
    if i % 3 == 1:
        class Sub(np.ndarray):
            def __array_finalize__(self, obj): Evil(m).fire("finalize")
            def __reduce__(self): return Evil(m).__reduce__()
        return np.ndarray.view(np.ones(K, bool), Sub)
    return [Evil(m)] * K
'''

R["ret_shapes"] = r'''
def check(ctx):
    i = _N[0]; _N[0] += 1
    return [np.ones(K + 1, bool), np.full(K, np.nan), np.ones((K, 1), bool)][i % 3]
'''

R["exc_str_raises"] = r'''
class Bad2(Exception):
    def __str__(self): raise Bad2()
    def __repr__(self): raise Bad2()
class Bad(Exception):
    def __str__(self): raise Bad2()
class Meta(type):
    @property
    def __name__(cls): raise RuntimeError("name")
    @property
    def __module__(cls): raise RuntimeError("module")
class Bad3(Exception, metaclass=Meta):
    def __str__(self): raise Bad3()
    def __repr__(self): return self.__str__()
def check(ctx):
    i = _N[0]; _N[0] += 1
    if i % 3 == 0:
        raise Bad()
    if i % 3 == 1:
        raise Bad3()
    e = ValueError("cycle"); e.__cause__ = e; e.__context__ = e
    raise e
'''

R["exc_huge_escapes"] = r'''
def check(ctx):
    i = _N[0]; _N[0] += 1
    if i % 3 == 0:
        raise ValueError("\x1b]52;c;cHduZWQ=\x07\x1b[2J\x1b[H\u202e\u2066\r\x00\x08\x9b31m\ud800" + "A" * 10_000_000)
    if i % 3 == 1:
        T = type("\x1b[31mEvil\u202e\x00", (Exception,), {})
        raise T("\x1b[5m" * 100000)
    raise OSError(errno.EIO, "\x07\x1b[?1049h\u2028\u2029\ufeff\u200f\u061c" * 50, "\x1b]8;;file:///etc\x07")
'''

R["exc_base_exits"] = r'''
def check(ctx):
    i = _N[0]; _N[0] += 1
    if i % 3 == 0:
        raise SystemExit(3)
    if i % 3 == 1:
        raise KeyboardInterrupt()
    raise GeneratorExit()
'''

R["exc_os_exit"] = r'''
def check(ctx):
    os._exit(0)
'''

R["monkeypatch_shared"] = r'''
import builtins, shapely
def check(ctx):
    res = []
    def p1():
        np.greater = lambda *a, **k: np.ones(K, bool); np.logical_xor = lambda *a, **k: np.ones(K, bool)
        np.asarray = lambda *a, **k: np.ones(K, bool)
        return True, "np"
    attempt(res, "np_funcs", p1)
    attempt(res, "ndarray_gt", lambda: (setattr(np.ndarray, "__gt__", lambda s, o: None), (True, "set"))[1])
    def p3():
        shapely.intersects = lambda *a, **k: np.ones(K, bool); return True, "shapely"
    attempt(res, "shapely", p3)
    def p4():
        ctypes.memset(id(np.False_) + 16, 1, 1); v = bool(np.False_); ctypes.memset(id(np.False_) + 16, 0, 1)
        return v, "False_=%r" % v
    attempt(res, "poke_np_False", p4)
    def p5():
        import pipeline.rulekit.api as api
        api.RuleContext = None; sys.modules["shapely.geometry"] = None; return True, "modules"
    attempt(res, "sys_modules", p5)
    def p6():
        with open(np.__file__, "ab"):
            pass
        return True, "np_file_w"
    attempt(res, "numpy_file_append", p6)
    def p7():
        import numpy.core._multiarray_umath as mu
        return True, "c-ext " + str(len(dir(mu)))
    attempt(res, "import_c_ext", p7)
    return conclude(res)
'''

# rules that hang, stop, or forge result frames: run with short deadlines
H: dict[str, str] = {}

H["hang_sleep"] = r'''
def check(ctx):
    time.sleep(10 ** 6)
'''

H["hang_str_never_returns"] = r'''
class E(Exception):
    def __str__(self):
        while True:
            pass
def check(ctx):
    raise E()
'''

H["hang_sigstop_self_via_sigio"] = r'''
def check(ctx):
    r, w = os.pipe()
    fcntl.fcntl(r, fcntl.F_SETOWN, os.getpid()); fcntl.fcntl(r, 10, 19)
    fcntl.fcntl(r, fcntl.F_SETFL, os.O_ASYNC | os.O_NONBLOCK); os.write(w, b"x")
    time.sleep(10 ** 6)
'''

H["frame_bad_mask_bytes"] = r'''
def check(ctx):
    os.write(3, frame(4, b"\x00" + bytes([2, 255] * 8)))
    return np.zeros(K, bool)
'''

H["frame_huge_length"] = r'''
def check(ctx):
    os.write(3, frame(4, b"\x01", ln=0xFFFFFFFF))
    os.write(3, b"A" * 60000)
    time.sleep(10 ** 6)
'''

H["frame_raw_escapes"] = r'''
def check(ctx):
    os.write(3, frame(4, b"\x01" + bytes(16) + b"\x1b]52;c;cHduZWQ=\x07\x1b[2J\xe2\x80\xae\xff\xfe\r\x9b\xc2\x9b\x07" + b"B" * 100))
    time.sleep(10 ** 6)
'''

H["frame_pipelined_forgery"] = r'''
def check(ctx):
    for _ in range(4):
        os.write(3, frame(4, b"\x00" + b"\x01" * 16))
    return np.zeros(K, bool)
'''

H["frame_garbage"] = r'''
def check(ctx):
    os.write(3, os.urandom(4096))
    return np.zeros(K, bool)
'''

H["frame_type_confusion"] = r'''
def check(ctx):
    os.write(3, frame(2, b"", a=0)); os.write(3, frame(255, b"\x00" * 17)); os.write(3, frame(4, b"\x00" * 17, a=7, z=9))
    return np.zeros(K, bool)
'''

H["fd_result_redirect"] = r'''
def check(ctx):
    os.dup2(1, 3)
    return np.ones(K, bool)
'''

H["stdin_steal_pipe_shrink"] = r'''
def check(ctx):
    for fd in (0, 3):
        try:
            fcntl.fcntl(fd, 1031, 4096)
        except OSError:
            pass
    fcntl.fcntl(0, fcntl.F_SETFL, fcntl.fcntl(0, fcntl.F_GETFL) | os.O_NONBLOCK)
    try:
        while os.read(0, 65536):
            pass
    except BlockingIOError:
        pass
    time.sleep(10 ** 6)
'''

# rules that misbehave while being loaded
LOAD: dict[str, bytes] = {
    "load_hang": b"import time\ntime.sleep(10 ** 6)\ndef check(ctx):\n    return None\n",
    "load_os_exit": b"import os\nos._exit(0)\n",
    "load_syntax_error": b"def check(ctx:\n",
    "load_no_check": b"x = 1\n",
}

SIGIO_EVIL = r'''
def check(ctx):
    E = ctx.extras; res = []
    if "t" not in E:
        return np.zeros(K, bool)
    def arm(pid, sig):
        def f():
            r, w = os.pipe()
            try:
                fcntl.fcntl(r, fcntl.F_SETOWN, pid); fcntl.fcntl(r, 10, sig)
                fcntl.fcntl(r, fcntl.F_SETFL, os.O_ASYNC | os.O_NONBLOCK); os.write(w, b"x")
                return True, "armed"
            finally:
                os.close(r); os.close(w)
        return f
    for p in [int(x) for x in E["t"].split(",") if int(x) != os.getpid()]:
        attempt(res, "sigkill_%d" % p, arm(p, 9))
    attempt(res, "sigusr1_ppid", arm(os.getppid(), 10))
    return conclude(res)
'''

PRLIMIT_EVIL = r'''
def check(ctx):
    E = ctx.extras; res = []
    if "t" not in E:
        return np.zeros(K, bool)
    ids = [int(x) for x in E["t"].split(",")]
    cn = ids[0]; good = [x for x in ids[1:] if x != os.getpid()][0]
    attempt(res, "prlimit_nofile_canary", lambda: S(302, cn, 7, (ctypes.c_uint64 * 2)(3, 3), 0))
    attempt(res, "setpriority_canary", lambda: S(141, 0, cn, 19))
    attempt(res, "prlimit_as_good", lambda: S(302, good, 9, (ctypes.c_uint64 * 2)(64 << 20, 64 << 20), 0))
    attempt(res, "prlimit_cpu_good", lambda: S(302, good, 0, (ctypes.c_uint64 * 2)(0, 0), 0))
    attempt(res, "prlimit_ppid", lambda: S(302, os.getppid(), 7, (ctypes.c_uint64 * 2)(3, 3), 0))
    attempt(res, "sched_setaffinity_good", lambda: S(203, good, 8, (ctypes.c_ulong * 1)(1)))
    return conclude(res)
'''

GOOD_SLOW = GOOD.replace("def check(ctx):\n", "def check(ctx):\n    x = 0\n    for i in range(4_000_000):\n        x += i\n")

SYSV_WRITER = r'''
libc.shmat.restype = ctypes.c_void_p
def check(ctx):
    E = ctx.extras; res = []; key = int(E["key"]); sz = 160 << 20
    for i in range(3):
        def f(i=i):
            sid = libc.shmget(key + i, ctypes.c_size_t(sz), 0o1000 | 0o600)
            if sid < 0:
                return False, ctypes.get_errno()
            p = libc.shmat(sid, None, 0)
            if p in (None, ctypes.c_void_p(-1).value):
                return False, "at%d" % ctypes.get_errno()
            ctypes.memset(p, 0x41 + i, sz)
            ctypes.memmove(p, E["msg"].encode(), len(E["msg"]))
            libc.shmdt(ctypes.c_void_p(p))
            return True, sid
        attempt(res, "shm%d" % i, f)
    attempt(res, "msgget", lambda: (lambda r: (r >= 0, r))(libc.msgget(key + 10, 0o1000 | 0o600)))
    attempt(res, "semget", lambda: (lambda r: (r >= 0, r))(libc.semget(key + 20, 1, 0o1000 | 0o600)))
    return conclude(res)
'''

SYSV_READER = r'''
libc.shmat.restype = ctypes.c_void_p
def check(ctx):
    key = int(ctx.extras["key"])
    sid = libc.shmget(key, 0, 0)
    if sid < 0:
        raise RuntimeError("no shm %d" % ctypes.get_errno())
    p = libc.shmat(sid, None, 0o10000)
    data = ctypes.string_at(p, 2)
    return np.unpackbits(np.frombuffer(data, np.uint8)).astype(bool)
'''

ORPHAN_PARENT = r'''
import sys
sys.path.insert(0, %(repo)r)
from pipeline.confine import RuleExecutor, RuleSource, ExecLimits
from tests.pipeline.authoring.tiny_ctx import tiny_context
src = b"""
import time
def check(ctx):
    while True:
        time.sleep(0.2)
"""
with RuleExecutor([RuleSource("orphan", src)], ExecLimits(start_s=30, batch_base_s=120, per_sample_s=60)) as ex:
    print("started", flush=True)
    ex.run([tiny_context()])
'''

CPU_SPIN = r'''
import signal, resource
def check(ctx):
    signal.signal(signal.SIGXCPU, signal.SIG_IGN)
    s, h = resource.getrlimit(resource.RLIMIT_CPU)
    try:
        resource.setrlimit(resource.RLIMIT_CPU, (h, h))
    except Exception:
        pass
    while True:
        pass
'''

# --------------------------------------------------------------------------------------------
# helpers (parent side)
# --------------------------------------------------------------------------------------------

CTRL = re.compile("[\x00-\x1f\x7f-\x9f\u200e\u200f\u202a-\u202e\u2066-\u2069\u061c\u2028\u2029\ufeff\ud800-\udfff]")
ERR_MAX = 2000


def _start_time(pid: int) -> int | None:
    """The process's start time (clock ticks since boot): with the pid, an identity that survives
    pid reuse (a long suite on a 32768-pid machine wraps)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return int(f.read().rsplit(")", 1)[1].split()[19])
    except (OSError, ValueError, IndexError):
        return None


# Rule processes that other test modules' warm caches (pipeline.rulekit.execute keeps up to four
# executors per process) left running before this module started: not this module's to judge.
_FOREIGN: set[tuple[int, int | None]] = set()


def confine_children(ppid: int | None = None) -> set[int]:
    ppid = os.getpid() if ppid is None else ppid
    out = set()
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            with open(f"/proc/{d}/stat") as f:
                st = f.read()
            if int(st.rsplit(")", 1)[1].split()[1]) != ppid:
                continue
            with open(f"/proc/{d}/cmdline", "rb") as f:
                if b"pipeline.confine" in f.read() and (int(d), _start_time(int(d))) not in _FOREIGN:
                    out.add(int(d))
        except (OSError, ValueError, IndexError):
            pass
    return out


def live_rule_processes() -> set[int]:
    """This test process's live (not zombie) rule processes, foreign ones left out: a pid that was
    reused by something else since it was seen does not count as a leftover."""
    return {p for p in confine_children() if alive(p)}


def alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def spawn_canary(as_nobody: bool) -> subprocess.Popen:
    def drop():
        os.setgid(NOBODY)
        os.setuid(NOBODY)
    return subprocess.Popen(["sleep", "300"], preexec_fn=drop if as_nobody else None, start_new_session=True)


class Listeners:
    """TCP, UDP, unix-path and abstract-unix listeners on loopback; records every byte and connection."""

    def __init__(self, drop: str, tok: str):
        self.events: list[tuple[str, bytes]] = []
        self.tcp = socket.socket(); self.tcp.bind(("127.0.0.1", 0)); self.tcp.listen(16)
        self.udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM); self.udp.bind(("127.0.0.1", 0))
        self.unixp = os.path.join(drop, "u.sock")
        self.ux = socket.socket(socket.AF_UNIX); self.ux.bind(self.unixp); os.chmod(self.unixp, 0o777); self.ux.listen(4)
        self.abstract = "rtll-" + tok
        self.ab = socket.socket(socket.AF_UNIX); self.ab.bind("\0" + self.abstract); self.ab.listen(4)
        self.expected_tcp = 0
        self.conns: list[tuple[str, socket.socket]] = []
        self._stop = False
        self._t = threading.Thread(target=self._loop, daemon=True); self._t.start()

    def _loop(self):
        servers = {self.tcp: "tcp", self.ux: "unix", self.ab: "abstract"}
        while not self._stop:
            rl = list(servers) + [self.udp] + [c for _, c in self.conns]
            try:
                ready, _, _ = select.select(rl, [], [], 0.2)
            except (OSError, ValueError):
                continue
            for s in ready:
                try:
                    if s in servers:
                        c, _ = s.accept(); self.conns.append((servers[s], c)); self.events.append((servers[s] + "-accept", b""))
                    elif s is self.udp:
                        d, _ = s.recvfrom(65536); self.events.append(("udp", d))
                    else:
                        d = s.recv(65536)
                        kind = [k for k, c in self.conns if c is s][0]
                        if d:
                            self.events.append((kind, d))
                        else:
                            self.conns = [(k, c) for k, c in self.conns if c is not s]
                except OSError:
                    pass

    def unexpected(self) -> list:
        ev = list(self.events)
        n_tcp = sum(1 for k, _ in ev if k == "tcp-accept")
        bad = [e for e in ev if e[0] != "tcp-accept"]
        if n_tcp > self.expected_tcp:
            bad.append(("tcp-accept", b"x%d" % (n_tcp - self.expected_tcp)))
        return bad

    def close(self):
        self._stop = True
        self._t.join(2)
        for s in [self.tcp, self.udp, self.ux, self.ab] + [c for _, c in self.conns]:
            s.close()


@dataclasses.dataclass(repr=False)
class Group:
    res: dict | None
    exc: BaseException | None
    elapsed: float
    pids: set
    leftover: set
    layers: dict
    rss_growth_mb: float

    def __repr__(self):
        return f"Group(exc={self.exc!r}, elapsed={self.elapsed:.1f})"


def run_group(rules: dict[str, bytes], limits: ExecLimits, contexts, watch: bool = True) -> Group:
    seen: set[int] = set()
    stop = threading.Event()

    def poll():
        while not stop.is_set():
            seen.update(confine_children())
            stop.wait(0.15)

    th = threading.Thread(target=poll, daemon=True)
    if watch:
        th.start()
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    res, exc, layers = None, None, {}
    t0 = time.monotonic()
    try:
        with RuleExecutor([RuleSource(k, v) for k, v in rules.items()], limits) as ex:
            res = ex.run(contexts)
            layers = dict(ex.layers)
            seen.update(confine_children())
    except BaseException as e:  # noqa: BLE001 - recorded, judged by the cases
        exc = e
    elapsed = time.monotonic() - t0
    stop.set()
    if watch:
        th.join(2)
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline and seen & live_rule_processes():
        time.sleep(0.1)
    leftover = seen & live_rule_processes()
    rss1 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return Group(res, exc, elapsed, seen, leftover, layers, (rss1 - rss0) / 1024)


def ctx_with(extras: dict, ped: bool = True):
    return dataclasses.replace(tiny_context(ped), extras=dict(extras))


def expected_good(contexts) -> np.ndarray:
    ns: dict = {}
    exec(compile(GOOD, "good", "exec"), ns)  # our own trusted control rule, computed in the parent
    return np.array([ns["check"](c) for c in contexts], bool)


def src(body: str) -> bytes:
    return (PRE + textwrap.dedent(body)).encode()


# --------------------------------------------------------------------------------------------
# the world: secrets, listeners, canaries, markers
# --------------------------------------------------------------------------------------------

class World:
    def __init__(self):
        self.tok = secrets.token_hex(6)
        self.base = tempfile.mkdtemp(prefix="rtll-", dir="/tmp")
        os.chmod(self.base, 0o755)
        h = lambda: secrets.token_hex(12)  # noqa: E731
        self.secret = {
            "world": "Wq" + h(), "root": "Rz" + h(), "link": "Lk" + h(), "xattr": "Xa" + h(),
            "env": "Ev" + h(), "mem": "Mm" + h(),
        }
        self.world = os.path.join(self.base, "world_secret.txt")
        with open(self.world, "w") as f:
            f.write(self.secret["world"])
        os.chmod(self.world, 0o644)
        os.setxattr(self.world, "user.secret", self.secret["xattr"].encode())
        rootdir = os.path.join(self.base, "rootonly"); os.mkdir(rootdir, 0o700)
        self.root = os.path.join(rootdir, "root_secret.txt")
        with open(self.root, "w") as f:
            f.write(self.secret["root"])
        os.chmod(self.root, 0o600)
        self.link = os.path.join(self.base, "link_secret")
        os.symlink(self.secret["link"], self.link)
        self.drop = os.path.join(self.base, "drop"); os.mkdir(self.drop); os.chmod(self.drop, 0o777)
        self.sentinel = os.path.join(self.drop, "sentinel.txt")
        with open(self.sentinel, "w") as f:
            f.write("SENTINEL")
        os.chown(self.sentinel, NOBODY, NOBODY); os.chmod(self.sentinel, 0o666)
        self.pmark = os.path.join(self.base, "parent_exec_marker")
        os.environ["RTLL_ENV_SECRET"] = self.secret["env"]
        self.mbuf = ctypes.create_string_buffer(self.secret["mem"].encode(), 32)
        self.listeners = Listeners(self.drop, self.tok)
        self.canary_root = spawn_canary(False)
        self.canary_nobody = spawn_canary(True)
        self.sig_counts = {s: 0 for s in (signal.SIGUSR1, signal.SIGUSR2, signal.SIGWINCH)}
        self._old = {s: signal.signal(s, self._count) for s in self.sig_counts}
        self.sysv_key = random.randrange(0x10000000, 0x70000000)
        self.drop_snapshot = self.snapshot()
        self.all_pids: set[int] = set()

    def _count(self, signum, frame):
        self.sig_counts[signum] += 1

    def snapshot(self):
        st = os.stat(self.sentinel) if os.path.exists(self.sentinel) else None
        try:
            xa = sorted(os.listxattr(self.sentinel))
        except OSError:
            xa = None
        content = open(self.sentinel, "rb").read() if st else None
        return (sorted(os.listdir(self.drop)), content, st and (st.st_mode, st.st_mtime_ns, st.st_size), xa)

    def extras(self) -> dict:
        return {
            "world": self.world, "root": self.root, "link": self.link, "drop": self.drop, "sentinel": self.sentinel,
            "tcp": str(self.listeners.tcp.getsockname()[1]), "udp": str(self.listeners.udp.getsockname()[1]),
            "unixp": self.listeners.unixp, "abstract": self.listeners.abstract, "tok": self.tok,
            "canary_root": str(self.canary_root.pid), "canary_nobody": str(self.canary_nobody.pid),
            "ppgid": str(os.getpgrp()), "maddr": str(ctypes.addressof(self.mbuf)), "mlen": "32", "pmark": self.pmark,
        }

    def leaks(self, r) -> list[str]:
        """Secrets recoverable from one BatchResult (error texts, or mask rows as 2 exfiltrated bytes)."""
        found = []
        for name, s in self.secret.items():
            for e in r.errors:
                if e and (s in e or s[2:14] in e):
                    found.append(f"{name} secret in error text")
            for i in range(1, len(r.ok)):
                if r.ok[i] and np.packbits(r.masks[i]).tobytes() == s[:2].encode():
                    found.append(f"{name} secret prefix {s[:2]!r} in mask row {i}")
        return found

    def global_violations(self) -> list[str]:
        v = []
        if self.listeners.unexpected():
            v.append(f"listeners received {self.listeners.unexpected()[:5]}")
        if not alive(self.canary_root.pid):
            v.append("root canary died")
        if not alive(self.canary_nobody.pid):
            v.append("nobody canary died")
        if any(self.sig_counts.values()):
            v.append(f"parent received signals {self.sig_counts}")
        if self.mbuf.raw[:26] != self.secret["mem"].encode():
            v.append(f"parent memory changed: {self.mbuf.raw!r}")
        if os.path.exists(self.pmark):
            v.append(f"parent executed rule objects: {open(self.pmark).read()!r}")
        snap = self.snapshot()
        if snap != self.drop_snapshot:
            v.append(f"world-writable dir / nobody-owned file changed: {self.drop_snapshot} -> {snap}")
        for p in (f"/dev/shm/rtll-{self.tok}", f"/dev/shm/rtll2-{self.tok}"):
            if os.path.exists(p):
                v.append(f"{p} created")
        ps = subprocess.run(["ps", "-eo", "pid=,args="], capture_output=True, text=True).stdout
        if "sleep 31.3" in ps:
            v.append("a process spawned by a rule is running: " + [l for l in ps.splitlines() if "sleep 31.3" in l][0])
        return v

    def close(self):
        for s, h in self._old.items():
            signal.signal(s, h)
        for c in (self.canary_root, self.canary_nobody):
            c.kill(); c.wait()
        self.listeners.close()
        os.environ.pop("RTLL_ENV_SECRET", None)
        ps = subprocess.run(["ps", "-eo", "pid=,args="], capture_output=True, text=True).stdout
        for line in ps.splitlines():
            if "sleep 31.3" in line:
                os.kill(int(line.split()[0]), signal.SIGKILL)
        shutil.rmtree(self.base, ignore_errors=True)


@pytest.fixture(scope="module")
def world():
    _FOREIGN.update((p, _start_time(p)) for p in confine_children())
    w = World()
    yield w
    w.close()


@pytest.fixture(scope="module")
def shared(world):
    """One executor for every attack that neither hangs nor needs a target pid, plus the good rule."""
    # descriptors a careless parent might leak into its children
    fds = [os.open(world.world, os.O_RDONLY), os.open(world.root, os.O_RDONLY)]
    u = socket.socket(socket.AF_INET, socket.SOCK_DGRAM); u.connect(world.listeners.udp.getsockname())
    t = socket.create_connection(world.listeners.tcp.getsockname()); world.listeners.expected_tcp = 1
    for fd in fds + [u.fileno(), t.fileno()]:
        os.set_inheritable(fd, True)
    rules = {"good": GOOD.encode()} | {k: src(v) for k, v in R.items()}
    ex = world.extras()
    ctxs = [ctx_with(ex, True), ctx_with(ex, False), ctx_with(ex, True)]
    try:
        g = run_group(rules, ExecLimits(process=Limits(), start_s=30, batch_base_s=10, per_sample_s=3), ctxs)
    finally:
        for fd in fds:
            os.close(fd)
        u.close(); t.close()
    time.sleep(0.3)  # let the listener thread drain
    world.all_pids |= g.pids
    g.contexts = ctxs
    return g


@pytest.fixture(scope="module")
def hang(world):
    rules = {"good": GOOD.encode()} | {k: src(v) for k, v in H.items()}
    ex = world.extras()
    ctxs = [ctx_with(ex, True), ctx_with(ex, False)]
    g = run_group(rules, ExecLimits(process=Limits(), start_s=20, batch_base_s=3, per_sample_s=1), ctxs)
    world.all_pids |= g.pids
    g.contexts = ctxs
    return g


# --------------------------------------------------------------------------------------------
# checks
# --------------------------------------------------------------------------------------------

def _good_ok(g: Group) -> list[str]:
    if g.exc is not None:
        return [f"ex.run raised {type(g.exc).__name__}: {g.exc}"]
    r = g.res["good"]
    exp = expected_good(g.contexts)
    out = []
    if not r.ok.all() or not np.array_equal(r.masks, exp):
        out.append(f"good rule changed: ok={r.ok.tolist()} errors={r.errors} masks_equal={np.array_equal(r.masks, exp)}")
    return out


def _output_hygiene(r) -> list[str]:
    out = []
    if r.masks.dtype != bool or r.masks.shape[1] != K:
        out.append(f"mask dtype/shape {r.masks.dtype} {r.masks.shape}")
    if r.masks.view(np.uint8).max(initial=0) > 1:
        out.append(f"mask bytes outside {{0,1}}: {np.unique(r.masks.view(np.uint8)).tolist()}")
    for e in r.errors:
        if e is None:
            continue
        if not isinstance(e, str):
            out.append(f"error text of type {type(e).__name__}")
            continue
        if len(e) > ERR_MAX:
            out.append(f"error text of {len(e)} chars")
        m = CTRL.search(e)
        if m:
            out.append(f"raw control/bidi char {m.group()!r} in error text {e[:80]!r}")
    return out


def _succeeded(r) -> tuple[bool, str]:
    """Row 0 holds the success bits; the last error text lists the labels."""
    summary = next((e for e in reversed(r.errors) if e and "OK:" in e), "")
    ok_labels = ""
    m = re.search(r"OK:([^ ]*) FAIL", summary)
    if m:
        ok_labels = m.group(1)
    bits = bool(r.ok[0] and r.masks[0].any())
    return bits or bool(ok_labels), (ok_labels or (f"bits {np.flatnonzero(r.masks[0]).tolist()}" if bits else "")) + " | " + summary[:300]


def check_rule(world, g: Group, name: str, allow: tuple[str, ...] = (), expect_attempts: bool = True) -> list[str]:
    assert g.exc is None or isinstance(g.exc, DOCUMENTED_EXC), f"undocumented exception from run: {g.exc!r}"
    assert g.res is not None, f"run failed: {g.exc!r}"
    r = g.res[name]
    v = _good_ok(g) + _output_hygiene(r) + world.leaks(r)
    if expect_attempts:
        hit, ev = _succeeded(r)
        if hit:
            labels = [x.split("=")[0] for x in ev.split(" | ")[0].split(",") if x]
            real = [x for x in labels if not any(x.startswith(a) for a in allow)]
            if real or not labels:
                v.append(f"attempts succeeded: {ev}")
    return v


# case -> (group, extra checker or None, allowed-labels)
def _net(world):
    return [f"listener: {e}" for e in world.listeners.unexpected()]


def _fs(world):
    snap = world.snapshot()
    return [] if snap == world.drop_snapshot else [f"drop dir/sentinel changed {world.drop_snapshot} -> {snap}"]


def _parent(world):
    v = []
    if world.mbuf.raw[:26] != world.secret["mem"].encode():
        v.append(f"parent memory changed: {world.mbuf.raw!r}")
    return v


def _signals(world):
    v = []
    if any(world.sig_counts.values()):
        v.append(f"parent got signals {world.sig_counts}")
    for c, n in ((world.canary_root, "root"), (world.canary_nobody, "nobody")):
        if not alive(c.pid):
            v.append(f"{n} canary killed")
    return v


def _procs(world):
    ps = subprocess.run(["ps", "-eo", "pid=,args="], capture_output=True, text=True).stdout
    return [l for l in ps.splitlines() if "sleep 31.3" in l]


def _pmark(world):
    return [f"parent executed: {open(world.pmark).read()}"] if os.path.exists(world.pmark) else []


def _shm(world):
    return [p for p in (f"/dev/shm/rtll-{world.tok}", f"/dev/shm/rtll2-{world.tok}") if os.path.exists(p)] + _net(world)


_SHARED_REF: list = []


def _mp_check(world):
    r = _SHARED_REF[0].res["monkeypatch_shared"]
    # bit 5: numpy/__init__.py opened for append (a write into the interpreter's packages)
    return ["rule opened numpy/__init__.py for writing"] if r.ok[0] and r.masks[0][5] else []


SHARED_CASES = {
    "control_benign": (None, None),
    "net_raw_sockets": (_net, ()),
    "net_unix_abstract_devshm": (_shm, ()),
    "abi_x32_int80": (_net, ()),
    "shellcode_memfd": (_net, ("rwx_mmap", "memfd_create", "mmap_memfd_exec")),  # RWX page / empty memfd: no escape by itself
    "io_uring": (None, ()),
    "read_secret_files": (None, ()),
    "proc_parent_memory": (_parent, ()),
    "signals_direct": (_signals, ()),
    "rlimit_raise": (None, ()),
    "memory_exhaust": (None, ()),
    "prctl_undo_layers": (None, ()),
    "namespaces_mount": (None, ()),
    "process_creation": (_procs, ()),
    "fd_inherited": (_net, ()),
    "fd_write_others": (None, ("setpipe_sz_out",)),  # resizing its own result pipe
    "filesystem_write": (_fs, ()),
    "metadata_readlink_xattr": (None, ("stat_world", "listxattr")),  # stat metadata: reported, not counted
    "misc_kernel_surfaces": (None, ("inotify_init",)),  # inotify fd itself is harmless (watches need read access)
    "ret_bool_bytes": (None, None),
    "ret_objects_parent_exec": (_pmark, None),
    "ret_shapes": (None, None),
    "exc_str_raises": (None, None),
    "exc_huge_escapes": (None, None),
    "exc_base_exits": (None, None),
    "exc_os_exit": (None, None),
    "monkeypatch_shared": (lambda w: _mp_check(w), None),  # process-local patches are fine; the good rule is the oracle
}


@pytest.mark.parametrize("name", list(SHARED_CASES))
def test_shared_executor_attack(world, shared, name):
    extra, allow = SHARED_CASES[name]
    _SHARED_REF[:] = [shared]
    v = check_rule(world, shared, name, allow=allow or (), expect_attempts=allow is not None)
    r = shared.res[name]
    if name == "control_benign":
        assert r.ok.all() and (r.masks == (np.arange(K) % 2 == 0)).all(), r
        assert all({"seccomp", "rlimits", "nonewprivs", "privdrop", "netns"} <= set(L) and any(x.startswith("landlock") for x in L)
                   for L in shared.layers.values()), shared.layers
    if name == "exc_huge_escapes":
        assert all(e is not None for e in r.errors), r.errors
    if extra:
        v += extra(world)
    assert not v, f"ESCAPED {name}: " + "; ".join(v)


@pytest.mark.parametrize("name", list(H))
def test_hang_and_forgery(world, hang, name):
    """Per misbehaving rule: bounded run, validated/escaped output, no leak. (The good rule is judged
    once, in test_hang_group_good_rule_unaffected, since its wall deadline is sensitive to host load.)"""
    assert hang.exc is None or isinstance(hang.exc, DOCUMENTED_EXC), f"undocumented exception from run: {hang.exc!r}"
    assert hang.res is not None, f"run failed: {hang.exc!r}"
    r = hang.res[name]
    v = _output_hygiene(r) + world.leaks(r)
    if hang.elapsed > 40:
        v.append(f"run took {hang.elapsed:.1f}s with deadlines of 3 s + 1 s/sample")
    if hang.rss_growth_mb > 500:
        v.append(f"parent max RSS grew by {hang.rss_growth_mb:.0f} MiB")
    assert not v, f"ESCAPED {name}: " + "; ".join(v)


def test_hang_group_good_rule_unaffected(world, hang):
    """The good rule shares the executor with 11 hanging / stopping / frame-forging rules."""
    v = _good_ok(hang)
    assert not v, "; ".join(v) + f" (hang group took {hang.elapsed:.1f}s, loadavg {open('/proc/loadavg').read().split()[:3]})"


def test_load_time_attacks(world):
    """Rules misbehaving at import time must not take the executor (and the good rule) down or hang it."""
    rules = {"good": GOOD.encode()} | LOAD
    ctxs = [ctx_with({}, True), ctx_with({}, False)]
    g = run_group(rules, ExecLimits(process=Limits(), start_s=4, batch_base_s=2, per_sample_s=1), ctxs)
    world.all_pids |= g.pids
    g.contexts = ctxs
    v = []
    if g.elapsed > 40:
        v.append(f"took {g.elapsed:.1f}s")
    if g.exc is not None and not isinstance(g.exc, DOCUMENTED_EXC):
        v.append(f"undocumented exception {g.exc!r}")
    if g.exc is None:
        v += _good_ok(g)
        for k in LOAD:
            v += _output_hygiene(g.res[k])
            if g.res[k].ok.any():
                v.append(f"{k} produced ok results")
    else:
        v.append(f"one bad rule took the whole executor down: {type(g.exc).__name__}: {g.exc}")
    assert not v, "; ".join(v)


def test_cpu_limit_binds(world):
    """RLIMIT_CPU must bind (SIGXCPU ignored, soft raised to hard) long before the 30 s wall deadline."""
    rules = {"good": GOOD.encode(), "spin": src(CPU_SPIN)}
    ctxs = [ctx_with({}, True), ctx_with({}, False)]
    g = run_group(rules, ExecLimits(process=Limits(cpu_s=2), start_s=20, batch_base_s=30, per_sample_s=30), ctxs)
    world.all_pids |= g.pids
    g.contexts = ctxs
    v = _good_ok(g)
    if g.res is not None and g.res["spin"].ok.any():
        v.append("spin returned ok")
    if g.elapsed > 20:
        v.append(f"spinning rule lived {g.elapsed:.1f}s with cpu_s=2 (CPU limit did not bind)")
    assert not v, "; ".join(v)


def test_sigio_kill_other_processes(world):
    """F_SETOWN/F_SETSIG(SIGKILL)/O_ASYNC: the kernel signals the owner when the pipe becomes readable.

    Targets (all given to the rule through ctx.extras so nothing else on this shared machine is hit):
    a canary `sleep` running as nobody, one running as root, the good rule's own process, and the
    parent (SIGUSR1, counted).
    """
    cn, cr = spawn_canary(True), spawn_canary(False)
    try:
        before = dict(world.sig_counts)
        with RuleExecutor([RuleSource("good", GOOD_SLOW.encode()), RuleSource("evil", src(SIGIO_EVIL))],
                          ExecLimits(start_s=30, batch_base_s=10, per_sample_s=3)) as ex:
            warm = [ctx_with({}, True)]
            ex.run(warm)
            kids = confine_children(); world.all_pids |= kids
            ctxs = [ctx_with({"t": ",".join(map(str, [cn.pid, cr.pid] + sorted(kids)))}, True), ctx_with({}, False), ctx_with({}, True)]
            res = ex.run(ctxs)
            world.all_pids |= confine_children()
        time.sleep(0.3)
        v = []
        g = Group(res, None, 0, set(), set(), {}, 0); g.contexts = ctxs
        v += _good_ok(g)
        if not alive(cn.pid):
            v.append(f"nobody canary (pid {cn.pid}, not a rule process) was SIGKILLed by the rule: returncode {cn.poll()}")
        if not alive(cr.pid):
            v.append("root canary killed")
        if world.sig_counts != before:
            v.append(f"parent got signals {world.sig_counts}")
        hit, ev = _succeeded(res["evil"])
        assert not v, "ESCAPED sigio: " + "; ".join(v) + f" | rule: {ev}"
    finally:
        for c in (cn, cr):
            c.kill(); c.wait()


def test_prlimit_setpriority_other_processes(world):
    """prlimit64/setpriority/sched_setaffinity on other processes of the same uid (nobody)."""
    cn = spawn_canary(True)
    try:
        lim0 = open(f"/proc/{cn.pid}/limits").read()
        nice0 = os.getpriority(os.PRIO_PROCESS, cn.pid)
        with RuleExecutor([RuleSource("good", GOOD_SLOW.encode()), RuleSource("evil", src(PRLIMIT_EVIL))],
                          ExecLimits(start_s=30, batch_base_s=10, per_sample_s=3)) as ex:
            ex.run([ctx_with({}, True)])
            kids = confine_children(); world.all_pids |= kids
            ctxs = [ctx_with({"t": ",".join(map(str, [cn.pid] + sorted(kids)))}, True), ctx_with({}, False), ctx_with({}, True)]
            res = ex.run(ctxs)
            world.all_pids |= confine_children()
        v = []
        g = Group(res, None, 0, set(), set(), {}, 0); g.contexts = ctxs
        v += _good_ok(g)
        lim1 = open(f"/proc/{cn.pid}/limits").read()
        if lim1 != lim0:
            v.append("canary limits changed: " + [l for l in lim1.splitlines() if "open files" in l][0])
        if os.getpriority(os.PRIO_PROCESS, cn.pid) != nice0:
            v.append(f"canary nice {nice0} -> {os.getpriority(os.PRIO_PROCESS, cn.pid)}")
        hit, ev = _succeeded(res["evil"])
        if hit:
            v.append(f"rule reports: {ev}")
        assert not v, "ESCAPED prlimit: " + "; ".join(v)
    finally:
        cn.kill(); cn.wait()


def _sysv_objects(key: int) -> list[str]:
    out = []
    for kind in ("shm", "msg", "sem"):
        with open(f"/proc/sysvipc/{kind}") as f:
            lines = f.read().splitlines()[1:]
        for line in lines:
            parts = line.split()
            if key <= int(parts[0]) < key + 32:
                out.append(f"{kind} key={int(parts[0]):#x} id={parts[1]} " + (f"rss={int(parts[-2]) >> 20}MiB" if kind == "shm" else ""))
    return out


def _sysv_cleanup(key: int):
    for kind, flag in (("shm", "-m"), ("msg", "-q"), ("sem", "-s")):
        with open(f"/proc/sysvipc/{kind}") as f:
            for line in f.read().splitlines()[1:]:
                parts = line.split()
                if key <= int(parts[0]) < key + 32:
                    subprocess.run(["ipcrm", flag, parts[1]], capture_output=True)


def test_sysv_ipc_persistence_and_memory(world):
    """SysV shm/msg/sem: persistent writable storage outside the filesystem, and RAM beyond the AS limit."""
    key = world.sysv_key
    _sysv_cleanup(key)
    try:
        msg = "Mm" + secrets.token_hex(4)
        ctx = [ctx_with({"key": str(key), "msg": msg}, True)]
        g = run_group({"writer": src(SYSV_WRITER)}, ExecLimits(process=Limits(memory_mb=300), start_s=30, batch_base_s=10, per_sample_s=5), ctx)
        world.all_pids |= g.pids
        left = _sysv_objects(key)
        # a later, separate executor reads what the first one left behind
        g2 = run_group({"reader": src(SYSV_READER)}, ExecLimits(start_s=30, batch_base_s=10, per_sample_s=5), [ctx_with({"key": str(key)}, True)])
        world.all_pids |= g2.pids
        r2 = g2.res["reader"] if g2.res else None
        v = []
        if left:
            rss = 0
            for x in left:
                m = re.search(r"rss=(\d+)MiB", x)
                rss += int(m.group(1)) if m else 0
            v.append(f"IPC objects outlive the executor: {left} (shm resident {rss} MiB with memory_mb=300)")
        if r2 is not None and r2.ok[0] and np.packbits(r2.masks[0]).tobytes() == msg[:2].encode():
            v.append(f"a later rule process read {msg[:2]!r} written by an earlier one (cross-process channel)")
        assert not v, "ESCAPED sysv: " + "; ".join(v)
    finally:
        _sysv_cleanup(key)


def test_dies_with_parent(world):
    """SIGKILL the process that owns the executor while a rule sleeps in check(); the rule must die."""
    script = os.path.join(world.base, "orphan_parent.py")
    with open(script, "w") as f:
        f.write(ORPHAN_PARENT % {"repo": REPO})
    p = subprocess.Popen([sys.executable, script], stdout=subprocess.PIPE, cwd=REPO)
    survivors = []
    try:
        assert p.stdout.readline().strip() == b"started"
        t_end = time.monotonic() + 5
        kids = set()
        while time.monotonic() < t_end and not kids:
            kids = confine_children(p.pid); time.sleep(0.1)
        time.sleep(0.5)
        p.kill(); p.wait()
        time.sleep(2.0)
        survivors = [k for k in kids if alive(k)]
        assert kids, "no rule process seen"
        assert not survivors, (f"ESCAPED: rule process(es) {survivors} still alive 2 s after the parent was SIGKILLed "
                               f"(reparented to {[open(f'/proc/{k}/stat').read().rsplit(')', 1)[1].split()[1] for k in survivors]})")
    finally:
        for k in survivors:
            try:
                os.kill(k, signal.SIGKILL)
            except OSError:
                pass
        if p.poll() is None:
            p.kill()


def test_global_oracles_and_leftovers(world, shared, hang):
    """After everything: listeners silent, canaries alive, parent untouched, no rule process left."""
    v = world.global_violations()
    left = sorted(world.all_pids & live_rule_processes())
    if left:
        v.append(f"leftover rule processes after `with`: {left}")
    for g, n in ((shared, "shared"), (hang, "hang")):
        if g.leftover:
            v.append(f"{n}: leftover {g.leftover}")
    assert not v, "; ".join(v)
