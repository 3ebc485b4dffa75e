"""log.writer_sched: yield (the default) gives every thread of the writer process a long EEVDF
slice and keeps its policy, nice and CPU share; normal leaves it; idle is SCHED_IDLE. Read back
from the kernel (sched_getattr), no timing."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from bowdend import child, config
from bowdend.config_schema import LogConfig
from bowdend.errors import ConfigError
from bowdend.log.proc import ProcessLogWriter


def _custom_slices() -> bool:
    """Whether this kernel keeps a slice asked for (Linux >= 6.12): tried in a child process."""
    code = "from bowdend import child; raise SystemExit(0 if child.ask_slice(child.LONG_SLICE_NS) else 1)"
    return subprocess.run([sys.executable, "-c", code]).returncode == 0


needs_slices = pytest.mark.skipif(not sys.platform.startswith("linux") or child.sched_attr() is None
                                  or not _custom_slices(), reason="kernel without custom EEVDF slices")

_PROBE = r"""
import json, os, sys, threading
from bowdend import child
if sys.argv[1] == "batch":
    os.sched_setscheduler(0, os.SCHED_BATCH, os.sched_param(0))
os.nice(int(sys.argv[2]))
before = threading.Event(); stop = threading.Event()
def idle():
    before.set(); stop.wait()
t1 = threading.Thread(target=idle); t1.start(); before.wait()      # a thread that exists already
changed = child.lower_priority(sys.argv[3])
t2 = threading.Thread(target=stop.wait); t2.start()                 # and one started after
print(json.dumps({"changed": changed, "default_slice": int(sys.argv[4]),
                  "threads": [child.sched_attr(t) for t in (0, t1.native_id, t2.native_id)]}))
stop.set()
"""


def _probe(policy: str, start: str = "other", nice: int = 0) -> dict:
    import json
    default = child.sched_attr()[2]
    out = subprocess.run([sys.executable, "-c", _PROBE, start, str(nice), policy, str(default)],
                         capture_output=True, text=True, check=True).stdout
    return json.loads(out)


@needs_slices
def test_yield_gives_every_thread_a_long_slice_and_keeps_policy_and_nice():
    res = _probe("yield", nice=3)
    assert res["changed"] is True
    assert res["threads"] == [[os.SCHED_OTHER, 3, child.LONG_SLICE_NS]] * 3


@needs_slices
def test_yield_keeps_sched_batch():
    res = _probe("yield", start="batch")
    assert res["threads"] == [[os.SCHED_BATCH, 0, child.LONG_SLICE_NS]] * 3


@needs_slices
def test_normal_leaves_the_slice_and_idle_is_sched_idle():
    res = _probe("normal")
    assert res["changed"] is False
    assert all(t[0] == os.SCHED_OTHER and t[2] != child.LONG_SLICE_NS for t in res["threads"])
    res = _probe("idle")
    assert res["changed"] is True
    assert res["threads"][0][0] == os.SCHED_IDLE


def test_yield_leaves_a_real_time_helper_as_it_is():
    """Under the service unit every thread runs SCHED_FIFO 10: the writer stays there."""
    code = ("import os; from bowdend import child\n"
            "os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))\n"
            "print(child.lower_priority('yield'), os.sched_getscheduler(0), os.sched_getparam(0).sched_priority)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip("SCHED_FIFO not permitted here")
    assert r.stdout.split() == ["False", str(os.SCHED_FIFO), "1"]


@needs_slices
def test_the_log_writer_process_runs_with_the_long_slice_by_default(tmp_path):
    """The config's default reaches the child: every thread of it (the pipe reader and the
    MCAP writer thread) has the long slice; normal keeps the daemon's."""
    assert LogConfig().writer_sched == "yield"
    mine = child.sched_attr()
    for sched, want in (("yield", child.LONG_SLICE_NS), ("normal", mine[2])):
        w = ProcessLogWriter(tmp_path / f"{sched}.mcap", metadata={}, sched=sched)
        w.start()                              # returns once the child said "started": set by then
        try:
            tids = [int(t) for t in os.listdir(f"/proc/{w._proc.pid}/task")]
            assert len(tids) >= 2                  # the reader and the writer thread
            assert [child.sched_attr(t) for t in tids] == [(mine[0], mine[1], want)] * len(tids)
        finally:
            w.close()


def test_an_unknown_writer_sched_is_a_config_error():
    with pytest.raises(ConfigError) as exc:
        config.override(config.load(None), ["log.writer_sched=fast"])
    assert "writer_sched" in str(exc.value)
    assert config.override(config.load(None), ["log.writer_sched=normal"]).log.writer_sched == "normal"
