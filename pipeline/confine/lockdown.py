"""Kernel confinement that a rule process applies to itself before any rule code runs.

Called once by :mod:`pipeline.confine.child` after it has imported the trusted modules (numpy,
shapely, the rule kit). The rule's source has already arrived (as bytes, in the INIT frame) but
is compiled only after the parent has checked the applied layers and sent GO. Every layer is a
kernel mechanism, so it binds code that is fully malicious (it does not rely on anything the
rule can reach in Python):

``pdeathsig``  the child is SIGKILLed when its parent dies (no orphans).
``netns``      new, empty network and IPC namespaces (``unshare(CLONE_NEWNET | CLONE_NEWIPC)``;
               as non-root inside a new user namespace): no interface but a down loopback, no
               SysV object of anyone else. Best effort, not in :data:`REQUIRED_LAYERS`: where
               ``unshare`` is refused the process goes on without it (seccomp denies sockets).
``privdrop``   started as root: supplementary groups cleared, real/effective/saved uid and gid set
               to a private uid (``UID_BASE + pid``: no other process shares it); all
               capabilities go with uid 0, so the limits below bind; the parent-death signal is
               set again (a credential change clears it).
``rlimits``    soft = hard, set after the privilege drop so they cannot be raised again: CPU
               seconds, address space, file size 0, no new processes/threads (``RLIMIT_NPROC``
               = 0 binds for a non-root uid), no core dumps, no locked memory, few descriptors.
``nonewprivs`` ``PR_SET_NO_NEW_PRIVS`` and not dumpable (no ptrace attach from the same uid).
``landlock``   filesystem: read-only access to the interpreter's and the packages' directories
               (lazy imports), nothing else readable, nothing anywhere writable (the ``landlock``
               package, Linux >= 5.13).
``seccomp``    syscall filter (``pyseccomp`` over libseccomp, default allow, these denied with
               EPERM): sockets of any family, process creation (fork/vfork/clone without
               CLONE_THREAD, clone3 -> ENOSYS, execve), signals to any process (kill, tkill,
               tgkill, rt_sigqueueinfo, pidfd_*), ptrace and process_vm_*, namespace and mount
               calls, io_uring (which would bypass the filter), bpf, perf, userfaultfd, keyring,
               module and reboot calls, TIOCSTI/TIOCLINUX terminal injection, SysV/POSIX IPC,
               signal-by-proxy (fcntl F_SETOWN/F_SETSIG/leases/dnotify, FIOSETOWN), prctl
               options that undo a layer, scheduling/limit/priority calls on another pid,
               readlink, xattrs, and every metadata or directory-entry change (chmod, utime,
               rename, unlink, ...). Syscalls of a foreign architecture (x32, int 0x80) kill
               the process (libseccomp's default).

The parent (:mod:`pipeline.confine.executor`) checks the list of applied layers the child reports
before the rule's code is loaded, and refuses to run rule code when a required layer is missing.
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import os
import resource
import signal
import sys
from dataclasses import dataclass

_CLONE_NEWUSER = 0x10000000
_CLONE_NEWNET = 0x40000000
_CLONE_NEWIPC = 0x08000000
_CLONE_THREAD = 0x00010000
_PR_SET_PDEATHSIG = 1
_PR_SET_DUMPABLE = 4
_PR_SET_NO_NEW_PRIVS = 38
_TIOCSTI = 0x5412
_TIOCLINUX = 0x541C

#: Layers without which no rule code runs (``privdrop`` only when started as root).
REQUIRED_LAYERS: tuple[str, ...] = ("pdeathsig", "rlimits", "nonewprivs", "landlock", "seccomp")

_DENY_EPERM: tuple[str, ...] = (
    # network and local IPC endpoints
    "socket", "socketpair", "connect", "bind", "listen", "accept", "accept4",
    "sendto", "sendmsg", "sendmmsg",
    # processes
    "fork", "vfork", "execve", "execveat",
    # signals and other processes' memory
    "kill", "tkill", "tgkill", "rt_sigqueueinfo", "rt_tgsigqueueinfo",
    "pidfd_open", "pidfd_send_signal", "pidfd_getfd", "ptrace", "process_vm_readv",
    "process_vm_writev", "process_madvise", "kcmp", "migrate_pages", "move_pages",
    # namespaces, mounts, root
    "unshare", "setns", "mount", "umount2", "pivot_root", "chroot", "mount_setattr",
    "move_mount", "open_tree", "fsopen", "fsmount", "fspick",
    # kernel attack surface that a rule never needs
    "io_uring_setup", "io_uring_enter", "io_uring_register", "bpf", "perf_event_open",
    "userfaultfd", "keyctl", "add_key", "request_key", "open_by_handle_at", "name_to_handle_at",
    "init_module", "finit_module", "delete_module", "kexec_load", "kexec_file_load", "reboot",
    "swapon", "swapoff", "acct", "quotactl", "syslog", "personality", "mknod", "mknodat",
    "iopl", "ioperm", "modify_ldt", "vhangup", "settimeofday", "clock_settime", "adjtimex",
    "clock_adjtime", "sethostname", "setdomainname", "memfd_secret", "lookup_dcookie",
    # SysV and POSIX IPC: memory outside RLIMIT_AS, storage that outlives the process, and a
    # channel between rule processes (found by the project's low-level red team)
    "shmget", "shmat", "shmdt", "shmctl", "msgget", "msgsnd", "msgrcv", "msgctl", "semget",
    "semop", "semtimedop", "semctl", "mq_open", "mq_unlink", "mq_timedsend", "mq_timedreceive",
    "mq_notify", "mq_getsetattr",
    # metadata and links outside Landlock's reach: readlink targets, xattrs, modes, times
    "readlink", "readlinkat", "getxattr", "lgetxattr", "listxattr", "llistxattr", "setxattr",
    "lsetxattr", "fsetxattr", "removexattr", "lremovexattr", "fremovexattr", "chmod", "fchmod",
    "fchmodat", "fchmodat2", "chown", "fchown", "lchown", "fchownat", "utime", "utimes",
    "utimensat", "futimesat", "link", "linkat", "symlink", "symlinkat", "rename", "renameat",
    "renameat2", "unlink", "unlinkat", "mkdir", "mkdirat", "rmdir", "truncate", "ftruncate",
    "fallocate", "creat", "fanotify_init", "inotify_init", "inotify_init1",
)

# fcntl commands that make the kernel send signals to a chosen pid (SIGIO / lease / dnotify)
_F_SETOWN, _F_SETSIG, _F_SETOWN_EX, _F_SETLEASE, _F_NOTIFY = 8, 10, 15, 1024, 1026
_FIOSETOWN, _SIOCSPGRP = 0x8901, 0x8902
# prctl options that would undo a layer or invite a tracer
_PR_SET_PTRACER, _PR_SET_MM, _PR_SET_CHILD_SUBREAPER = 0x59616D61, 35, 36
#: Syscalls that act on another process when their first argument (a pid / "who") is not 0.
_SELF_ONLY = ("prlimit64", "sched_setaffinity", "sched_setscheduler", "sched_setparam",
              "sched_setattr", "sched_getattr", "sched_getparam", "sched_getscheduler",
              "sched_getaffinity", "getpriority", "setpriority", "ioprio_set", "ioprio_get",
              "getpgid", "getsid", "capget", "capset")


class LockdownError(RuntimeError):
    """A required confinement layer could not be applied."""


@dataclass(frozen=True)
class Limits:
    """Resource limits of one rule process (bind for root too: set after the privilege drop)."""

    cpu_s: int = 600  # CPU seconds over the process's whole life (a warm labelling process)
    memory_mb: int = 3072  # address space
    max_fds: int = 32


def _libc() -> ctypes.CDLL:
    return ctypes.CDLL(None, use_errno=True)


def _prctl(option: int, arg: int) -> None:
    if _libc().prctl(option, arg, 0, 0, 0) != 0:
        err = ctypes.get_errno()
        raise OSError(err, os.strerror(err))


def set_pdeathsig() -> None:
    _prctl(_PR_SET_PDEATHSIG, signal.SIGKILL)
    if os.getppid() == 1:  # the parent died before the setting took effect
        os._exit(1)


def _unshare(flags: int) -> None:
    if _libc().unshare(flags) != 0:
        err = ctypes.get_errno()
        raise OSError(err, os.strerror(err))


def _new_netns() -> None:
    try:
        _unshare(_CLONE_NEWNET | _CLONE_NEWIPC if os.geteuid() == 0
                 else _CLONE_NEWUSER | _CLONE_NEWNET | _CLONE_NEWIPC)
    except OSError as exc:
        raise LockdownError(f"netns: unshare failed ({exc.strerror})") from exc


#: Rule processes started by root run as uid/gid ``UID_BASE + their pid``: a uid of their own
#: that no other process on the host has (not ``nobody``, which other services and the other
#: rule processes share), so the kernel's permission checks keep every signal, prlimit,
#: ptrace or /proc access away from every other process.
UID_BASE = 1_000_000


def private_uid() -> int:
    return UID_BASE + os.getpid()


def _drop_privileges() -> None:
    uid = private_uid()
    os.setgroups([])
    os.setresgid(uid, uid, uid)
    os.setresuid(uid, uid, uid)
    if os.geteuid() == 0 or os.getuid() == 0 or os.getegid() == 0:
        raise LockdownError("privdrop: still root after setresuid")


def _set_rlimits(limits: Limits) -> None:
    mem = limits.memory_mb * 1024 * 1024
    # CPU: SIGXCPU at the soft limit (reported as such), SIGKILL one second later.
    resource.setrlimit(resource.RLIMIT_CPU, (limits.cpu_s, limits.cpu_s + 1))
    for res, val in (
        (resource.RLIMIT_AS, mem),
        (resource.RLIMIT_FSIZE, 0),
        (resource.RLIMIT_NPROC, 0),
        (resource.RLIMIT_CORE, 0),
        (resource.RLIMIT_MEMLOCK, 0),
        (resource.RLIMIT_MSGQUEUE, 0),
        (resource.RLIMIT_NOFILE, limits.max_fds),
    ):
        resource.setrlimit(res, (val, val))


def read_roots() -> list[str]:
    """Directories the rule process may read: the interpreter, the stdlib, site-packages and
    this package (for lazy imports). Nothing else: no workspace, no dataset, no home."""
    import site

    import pipeline

    roots = {sys.prefix, sys.base_prefix, sys.exec_prefix, os.path.dirname(os.path.realpath(sys.executable)),
             os.path.dirname(os.path.dirname(os.path.realpath(pipeline.__file__))) + "/pipeline"}
    roots.update(site.getsitepackages())
    return sorted({os.path.realpath(r) for r in roots if os.path.isdir(r)})


def _landlock_ruleset():
    """The ruleset, built while the paths can still be opened (before the uid drop: as root the
    interpreter may live under a directory that the private uid cannot traverse)."""
    import landlock
    from landlock.plumbing import FSAccess

    try:
        abi = landlock.landlock_abi_version()
    except Exception as exc:  # ENOSYS / EOPNOTSUPP: kernel without Landlock
        raise LockdownError(f"landlock: not available on this kernel ({exc})") from exc
    ruleset = landlock.Ruleset()  # handles every filesystem right this ABI knows
    read = FSAccess.READ_FILE | FSAccess.READ_DIR
    for root in read_roots():
        ruleset.allow(root, rules=read)
    return ruleset, int(abi)


def _seccomp() -> None:
    import pyseccomp as sc

    f = sc.SyscallFilter(sc.ALLOW)
    f.set_attr(sc.Attr.CTL_TSYNC, 1)  # every thread, should a library have started one
    eperm = sc.ERRNO(errno.EPERM)
    for name in _DENY_EPERM:
        try:
            f.add_rule(eperm, name)
        except (OSError, RuntimeError, ValueError):  # a syscall this architecture lacks
            continue
    f.add_rule(sc.ERRNO(errno.ENOSYS), "clone3")  # glibc falls back to clone(), filtered below
    f.add_rule(eperm, "clone", sc.Arg(0, sc.MASKED_EQ, _CLONE_THREAD, 0))
    for cmd in (_TIOCSTI, _TIOCLINUX, _FIOSETOWN, _SIOCSPGRP):
        f.add_rule(eperm, "ioctl", sc.Arg(1, sc.EQ, cmd))
    for cmd in (_F_SETOWN, _F_SETSIG, _F_SETOWN_EX, _F_SETLEASE, _F_NOTIFY):
        f.add_rule(eperm, "fcntl", sc.Arg(1, sc.EQ, cmd))
    for opt in (_PR_SET_PDEATHSIG, _PR_SET_DUMPABLE, _PR_SET_PTRACER, _PR_SET_MM, _PR_SET_CHILD_SUBREAPER):
        f.add_rule(eperm, "prctl", sc.Arg(0, sc.EQ, opt))
    for name in _SELF_ONLY:  # on itself (pid 0) only; another pid is refused
        with contextlib.suppress(OSError, RuntimeError, ValueError):
            f.add_rule(eperm, name, sc.Arg(0, sc.NE, 0))
    f.load()


def thread_count() -> int:
    return len(os.listdir("/proc/self/task"))


def lock_down(limits: Limits) -> list[str]:
    """Apply every layer (order matters: namespaces and the uid drop need root, the limits
    must come after the drop, the filters last). Returns the names of the applied layers;
    raises LockdownError when a required layer fails."""
    import landlock  # noqa: F401 - both imported while their files can still be read
    import pyseccomp  # noqa: F401

    applied = ["pdeathsig"]  # set by the child's first statement
    if thread_count() != 1:
        raise LockdownError(f"threads: {thread_count()} threads before lockdown (expected 1)")
    try:
        ruleset, abi = _landlock_ruleset()
    except LockdownError:
        raise
    except Exception as exc:
        raise LockdownError(f"landlock: {type(exc).__name__}: {exc}") from exc
    try:
        _new_netns()
        applied.append("netns")
    except LockdownError:
        pass  # optional: seccomp denies every socket anyway
    if os.geteuid() == 0:
        try:
            _drop_privileges()
        except (OSError, LockdownError) as exc:
            raise LockdownError(f"privdrop: {exc}") from exc
        applied.append("privdrop")
        set_pdeathsig()  # the kernel clears the parent-death signal on a credential change
    try:
        _set_rlimits(limits)
    except (OSError, ValueError) as exc:
        raise LockdownError(f"rlimits: {exc}") from exc
    applied.append("rlimits")
    try:
        _prctl(_PR_SET_NO_NEW_PRIVS, 1)
        _prctl(_PR_SET_DUMPABLE, 0)
    except OSError as exc:
        raise LockdownError(f"nonewprivs: {exc}") from exc
    applied.append("nonewprivs")
    try:
        ruleset.apply()
    except Exception as exc:
        raise LockdownError(f"landlock: {type(exc).__name__}: {exc}") from exc
    applied.append(f"landlock:abi{abi}")
    try:
        _seccomp()
    except Exception as exc:
        raise LockdownError(f"seccomp: {type(exc).__name__}: {exc}") from exc
    applied.append("seccomp")
    return applied


def missing_layers(applied: list[str], started_as_root: bool) -> list[str]:
    """Required layers absent from a child's report (``landlock:abiN`` counts as landlock)."""
    have = {a.split(":", 1)[0] for a in applied}
    need = list(REQUIRED_LAYERS) + (["privdrop"] if started_as_root else [])
    return [n for n in need if n not in have]
