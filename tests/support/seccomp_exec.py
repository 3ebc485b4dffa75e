"""Run a command under a seccomp allow list, as systemd's SystemCallFilter= does, where no
service manager is there to do it (the test machine's PID 1 is not systemd).

    python -m tests.support.seccomp_exec ALLOWED_FILE COMMAND [ARGS...]

ALLOWED_FILE: one system call name a line (the unit's filter, expanded by the test from
`systemd-analyze syscall-filter`). Every other call fails with EPERM
(SystemCallErrorNumber=EPERM); only the native ABI is allowed (SystemCallArchitectures=
native). The filter goes through libseccomp, the library systemd itself uses, and stays on
across exec and fork, so COMMAND and all its children run under it. Exit 125 if the filter
cannot be loaded."""

from __future__ import annotations

import ctypes
import ctypes.util
import errno
import os
import sys

SCMP_ACT_ALLOW = 0x7FFF0000


def scmp_act_errno(code: int) -> int:
    return 0x00050000 | (code & 0xFFFF)


def load(names: list[str]) -> list[str]:
    """Install the filter in this process; returns the names libseccomp does not know
    (systemd lists calls newer than the library or absent on this ABI: skipped, as systemd
    skips them)."""
    lib = ctypes.CDLL(ctypes.util.find_library("seccomp") or "libseccomp.so.2", use_errno=True)
    lib.seccomp_init.restype = ctypes.c_void_p
    lib.seccomp_init.argtypes = [ctypes.c_uint32]
    lib.seccomp_syscall_resolve_name.argtypes = [ctypes.c_char_p]
    lib.seccomp_rule_add.argtypes = [ctypes.c_void_p, ctypes.c_uint32, ctypes.c_int, ctypes.c_uint]
    lib.seccomp_load.argtypes = [ctypes.c_void_p]
    ctx = lib.seccomp_init(scmp_act_errno(errno.EPERM))
    if not ctx:
        raise OSError("seccomp_init failed")
    unknown = []
    for name in names:
        nr = lib.seccomp_syscall_resolve_name(name.encode())
        if nr < 0:
            unknown.append(name)
            continue
        rc = lib.seccomp_rule_add(ctx, SCMP_ACT_ALLOW, nr, 0)
        if rc < 0 and rc != -errno.EEXIST:
            raise OSError(-rc, f"seccomp_rule_add {name}")
    rc = lib.seccomp_load(ctx)
    if rc < 0:
        raise OSError(-rc, "seccomp_load")
    return unknown


def main(argv: list[str]) -> int:
    if len(argv) < 2:
        print("usage: seccomp_exec ALLOWED_FILE COMMAND [ARGS...]", file=sys.stderr)
        return 2
    with open(argv[0]) as f:
        names = [ln.strip() for ln in f if ln.strip()]
    try:
        load(names)
    except OSError as exc:
        print(f"seccomp_exec: {exc}", file=sys.stderr)
        return 125
    os.execvp(argv[1], argv[1:])
    return 127


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
