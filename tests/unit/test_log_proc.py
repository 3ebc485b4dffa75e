"""The MCAP writer in a child process (bowdend.log.proc): what goes in comes out, a
killed parent still leaves a finished file, errors and drops are reported."""

from __future__ import annotations

import os
import resource
import signal
import subprocess
import sys
import time
import warnings

import pytest

from bowdend.log import schema
from bowdend.log.channels import read_tension
from bowdend.log.proc import BATCH, ProcessLogWriter, WriterError
from bowdend.log.reader import read_ticks


def rec(i: int) -> schema.TickRecord:
    return schema.TickRecord(i, 1_000_000 * i, 0.1 * i, 0.0, 0.0, 0.0, -0.5 * i, 0.0, 0.0, 0.0,
                             1.0, 0.05, -0.05, 3, 40_000 + i, 0, 2)


def test_every_record_reaches_the_file_in_order(tmp_path):
    path = tmp_path / "p.mcap"
    w = ProcessLogWriter(path, metadata={"config": "x"}, tension=True)
    w.start()
    n = 10 * BATCH + 7                        # a partial batch at the end too
    for i in range(n):
        w.write(rec(i))
        w.write(schema.TensionRecord(i, 1_000_000 * i, 2.5 * i))
    st = w.close()
    assert st.error is None and st.written == n and st.dropped == 0
    t = read_ticks(path)
    assert not t.truncated and len(t) == n
    assert list(t["tick"]) == list(range(n)) and t["command"][-1] == -0.5 * (n - 1)
    ten = read_tension(path)
    assert list(ten["tick"]) == list(range(n)) and ten["tension"][-1] == 2.5 * (n - 1)
    assert w.close() is st                    # idempotent


def test_a_path_that_cannot_be_written_fails_at_start(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("")
    w = ProcessLogWriter(blocker / "sub" / "x.mcap", metadata={})
    with pytest.raises(WriterError, match="cannot write the log"):
        w.start()


def test_rotation_is_reported_to_the_parent(tmp_path):
    path = tmp_path / "r.mcap"
    w = ProcessLogWriter(path, metadata={}, rotate_s=0.5)
    w.start()
    for i in range(1600):                     # 1.6 s of 1 kHz ticks: parts at 0.5 s
        w.write(rec(i))
        if i % 100 == 99:
            time.sleep(0.05)                  # the writer rotates between the batches it drains
    w.close()
    assert len(w.paths) >= 3 and all(os.path.exists(p) for p in w.paths)
    assert sum(len(read_ticks(p)) for p in w.paths) == 1600


def test_disk_full_in_the_child_is_an_error_here_never_a_block(tmp_path):
    path = tmp_path / "full.mcap"

    old = resource.getrlimit(resource.RLIMIT_FSIZE)
    # the child inherits the limit: set it around start() only
    w = ProcessLogWriter(path, metadata={})
    prev = signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (64 * 1024, old[1]))
    try:
        w.start()
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, old)
        signal.signal(signal.SIGXFSZ, prev)
    t0 = time.monotonic()
    i = 0
    while w.error is None and time.monotonic() - t0 < 30:
        for _ in range(BATCH):
            w.write(rec(i))
            i += 1
        time.sleep(0.001)
    assert w.error is not None and "File too large" in str(w.error)
    st = w.close()
    assert st.error is not None


def test_a_killed_parent_leaves_a_finished_file(tmp_path):
    path = tmp_path / "k.mcap"
    code = (
        "import sys, time\n"
        "from bowdend.log.proc import ProcessLogWriter\n"
        "from tests.unit.test_log_proc import rec\n"
        f"w = ProcessLogWriter({str(path)!r}, metadata={{}})\n"
        "w.start()\n"
        "for i in range(5000):\n"
        "    w.write(rec(i))\n"
        "print('WROTE', flush=True)\n"
        "time.sleep(60)\n")
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, cwd=root,
                         env={**os.environ, "PYTHONPATH": root})
    try:
        assert p.stdout.readline().strip() == "WROTE"
        p.send_signal(signal.SIGKILL)
        p.wait(10)
        deadline = time.monotonic() + 30
        t = None
        while time.monotonic() < deadline:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")       # truncated until the child finishes
                t = read_ticks(path)
            if not t.truncated:
                break
            time.sleep(0.1)
        assert t is not None and not t.truncated, "the writer child did not finish the file"
        # everything handed to the pipe (whole batches) is in it
        assert len(t) == 5000 // BATCH * BATCH
    finally:
        if p.poll() is None:
            p.kill()


def test_the_benches_span_hook_records_the_childs_batches_and_chunk_flushes(tmp_path, monkeypatch):
    from tests.support.spans import SPANS_ENV, set_child_env
    spans_file = tmp_path / "spans.json"
    monkeypatch.setenv("PYTHONPATH", os.environ.get("PYTHONPATH", ""))
    set_child_env(str(spans_file))
    w = ProcessLogWriter(tmp_path / "s.mcap", metadata={}, chunk_size=4096)   # small chunks: several flushes
    t0 = time.monotonic_ns()
    w.start()
    for i in range(40 * BATCH):
        w.write(rec(i))
    assert w.close().error is None
    import json
    spans = json.loads(spans_file.read_text())
    assert spans and all(t0 <= s <= e <= time.monotonic_ns() for s, e, _ in spans)   # this clock, in order
    assert any(c for _, _, c in spans)                                         # chunk flushes flagged
    monkeypatch.delenv(SPANS_ENV)
    w2 = ProcessLogWriter(tmp_path / "t.mcap", metadata={})
    spans_file.unlink()
    w2.start()
    w2.write(rec(0))
    w2.close()
    assert not spans_file.exists()                                           # off unless asked for


def test_the_writer_process_runs_sched_idle_only_when_asked(tmp_path):
    """log.writer_sched: normal keeps the daemon's scheduling; idle: SCHED_IDLE (yield, the default: test_writer_sched.py)."""
    for sched, policy in (("idle", os.SCHED_IDLE), ("normal", os.sched_getscheduler(0)),
                          (None, os.sched_getscheduler(0))):
        kw = {} if sched is None else {"sched": sched}
        w = ProcessLogWriter(tmp_path / f"{sched}.mcap", metadata={}, **kw)
        w.start()                               # returns once the child said "started": policy set
        try:
            assert os.sched_getscheduler(w._proc.pid) == policy
        finally:
            w.close()


def test_a_symlink_at_the_log_path_is_refused_by_the_child(tmp_path):
    victim = tmp_path / "victim.txt"
    victim.write_text("precious")
    (tmp_path / "run.mcap").symlink_to(victim)
    w = ProcessLogWriter(tmp_path / "run.mcap", metadata={})
    with pytest.raises(WriterError, match="symbolic link"):
        w.start()
    assert victim.read_text() == "precious"


def test_the_writer_process_imports_what_its_parent_imports_not_the_working_directory(tmp_path, monkeypatch):
    """Run from a source checkout (the README's `bowdend run` in the clone), `python -m` had the
    child import the checkout's bowdend/ instead of the installed package: it failed to start."""
    shadow = tmp_path / "bowdend"
    shadow.mkdir()
    (shadow / "__init__.py").write_text("raise ImportError('the working directory shadowed bowdend')\n")
    monkeypatch.chdir(tmp_path)
    w = ProcessLogWriter(tmp_path / "w.mcap", metadata={})
    w.start()
    w.write(rec(0))
    assert w.close().error is None
    assert len(read_ticks(tmp_path / "w.mcap")) == 1
