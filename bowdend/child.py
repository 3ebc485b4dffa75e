"""The daemon's helper processes (the MCAP writer, the Foxglove live server): started
with pipes before the loop runs, their first stdout line read with a deadline, and
reaped by closing their stdin (they end at EOF), killed only if they do not.

One place for this, because both must never leave the loop waiting on them and
never outlive the daemon with a half-open pipe.
"""

from __future__ import annotations

import ctypes
import os
import platform
import select
import struct
import subprocess
import sys


# ``python -m`` would put the working directory first on the child's sys.path: run from a
# source checkout (the README's `bowdend run` in the clone), the child then imported the
# checkout's bowdend/ (which has no bowdend.drivers: that is drivers/, mapped at install)
# instead of the installed package the daemon runs. The child drops that entry and imports
# what its parent imports. Under journald its stderr (the daemon's) gets the priority prefixes
# the daemon's has, so a helper's traceback is filed as an error (bowdend.events).
_RUN = ("import os, runpy, sys; del sys.path[0]\n"
        "if os.environ.get('JOURNAL_STREAM'):\n"
        "    from bowdend.events import journal_stderr; journal_stderr()\n"
        "runpy.run_module(sys.argv.pop(1), run_name='__main__', alter_sys=True)")


def spawn(module: str, *args: str) -> subprocess.Popen:
    """``module`` run as a script (``python -c`` + runpy, as ``-m`` but without the working
    directory on sys.path) with ``args``, stdin and stdout piped (bytes)."""
    return subprocess.Popen([sys.executable, "-c", _RUN, module, *args], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE)


def lower_priority(policy: str = "idle") -> bool:
    """Called by a helper process first thing (its threads inherit it). Why: the kernel tends
    to wake a pipe's reader on the writer's CPU, so the log writer's few-ms chunk flush sat on
    the loop thread's CPU when the loop's sleep ended, and the kernel let a plain (normal)
    helper finish its turn before it ran the loop: the ticks a flush touched were ~0.5-4 ms
    late (bench_logging --sched-ab; results/2026-12-17-s7-flush.md).

    ``yield`` (the log writer's default): the helper keeps its scheduling class, nice and CPU
    share, and asks the kernel (EEVDF, Linux >= 6.12) for long turns (LONG_SLICE_NS): a
    waking task with the default, shorter slice, the loop among them, then preempts it at
    once. Unprivileged and undoable, so it never falls behind on a saturated machine (a
    SIGKILL of the daemon loses no more than with ``normal``). Only a helper at SCHED_OTHER or
    SCHED_BATCH is changed: at SCHED_FIFO (the service unit's) the loop above preempts it.
    ``idle``: SCHED_IDLE, so the helper only ever runs on CPU time nobody else wants; it falls
    behind on a saturated machine, and an unprivileged process cannot leave SCHED_IDLE again
    (RLIMIT_NICE): for the live server, whose frames may be dropped. ``normal``: leave it as
    started. Returns whether the scheduling was changed."""
    if policy == "yield":
        return ask_slice(LONG_SLICE_NS)
    if policy != "idle":
        return False
    try:
        os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
        return True
    except (AttributeError, OSError):      # not Linux
        return False


# A helper's slice under "yield": long enough that the loop's default slice (0.7 ms x
# (1 + log2 CPUs)) is nearly always shorter, so its wake-up preempts; below EEVDF's 100 ms cap.
LONG_SLICE_NS = 20_000_000
# sched_setattr(2) / sched_getattr(2), not in Python's os module: their numbers on the ABIs bowdend runs on.
_SCHED_ATTR_NR = {"x86_64": (314, 315), "aarch64": (274, 275), "riscv64": (274, 275),
                  "armv7l": (380, 381), "armv6l": (380, 381), "i686": (351, 352)}
_ATTR = struct.Struct("=IIQiIQQQ")      # size, policy, flags, nice, priority, runtime (the slice), deadline, period
_FAIR = (getattr(os, "SCHED_OTHER", 0), getattr(os, "SCHED_BATCH", 3))


def _libc() -> tuple[ctypes.CDLL, tuple[int, int]] | None:
    nrs = _SCHED_ATTR_NR.get(platform.machine())
    if nrs is None or not sys.platform.startswith("linux"):
        return None
    try:
        return ctypes.CDLL(None, use_errno=True), nrs
    except OSError:
        return None


def sched_attr(tid: int = 0) -> tuple[int, int, int] | None:
    """(policy, nice, slice ns) of thread ``tid`` (0: this one) by sched_getattr; slice 0 on a
    kernel without custom slices. None where the call is unavailable."""
    lib = _libc()
    if lib is None:
        return None
    libc, (_, get_nr) = lib
    buf = ctypes.create_string_buffer(_ATTR.size)
    if libc.syscall(get_nr, tid, buf, _ATTR.size, 0) != 0:
        return None
    _, policy, _, nice, _, runtime, _, _ = _ATTR.unpack(buf.raw)
    return policy, nice, runtime


def ask_slice(slice_ns: int, this_thread: bool = False) -> bool:
    """Every thread of this process (``this_thread``: the calling one only) at a fair policy:
    the same policy and nice, asking for ``slice_ns`` per turn (EEVDF clamps it to 0.1-100 ms).
    True if every such thread has it now (read back: a kernel without custom slices accepts
    the call and ignores it)."""
    lib = _libc()
    if lib is None:
        return False
    libc, (set_nr, _) = lib
    try:
        tids = [0] if this_thread else [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        tids = [0]
    ok = False
    for tid in tids:
        now = sched_attr(tid)
        if now is None or now[0] not in _FAIR:
            continue                        # real-time (the service's helpers): left as they are
        buf = ctypes.create_string_buffer(_ATTR.pack(_ATTR.size, now[0], 0, now[1], 0, slice_ns, 0, 0), _ATTR.size)
        if libc.syscall(set_nr, tid, buf, 0) != 0:
            return False
        got = sched_attr(tid)
        if got is None or got[2] != slice_ns:
            return False
        ok = True
    return ok


def first_line(proc: subprocess.Popen, timeout: float) -> str | None:
    """The child's first stdout line (stripped), or None if it said nothing within
    ``timeout`` s or exited first."""
    out = proc.stdout
    assert out is not None, "spawn() pipes stdout"
    if not select.select([out], [], [], timeout)[0]:
        return None
    line = out.readline()
    return line.decode(errors="replace").strip() if line else None


def reap(proc: subprocess.Popen, timeout: float | None) -> bool:
    """Close the child's stdin (EOF ends it) and wait; past ``timeout`` kill it.
    True if it ended by itself."""
    try:
        if proc.stdin is not None:
            proc.stdin.close()
    except OSError:
        pass
    try:
        proc.wait(timeout)
        return True
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
        return False
