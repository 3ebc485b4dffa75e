"""Syslog priority prefixes when stderr is the journal (JOURNAL_STREAM, sd-daemon(3)).

The reader side is written out here from journald's stream parser (journald-stream.c with
SyslogLevelPrefix=yes, the default; syslog_parse_priority without facility): a line that
starts with ``<`` 1-3 decimal digits ``>`` whose value is 0-7 is filed under that priority
and the prefix is stripped; any other line gets the stream's default, info (6).
``journalctl -p err`` shows priorities 0..3."""

from __future__ import annotations

import io
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import structlog

from bowdend import events

REPO = Path(__file__).resolve().parents[2]
ERR, WARNING, INFO, DEBUG = 3, 4, 6, 7


def journald_parse(line: str, default: int = INFO) -> tuple[int, str]:
    """(priority, message) of one stream line, as journald files it."""
    if line.startswith("<"):
        end = line.find(">")
        digits = line[1:end]
        if 2 <= end <= 4 and digits.isdigit() and int(digits) <= 7:
            return int(digits), line[end + 1:]
    return default, line


def journalctl_p(lines: list[str], level: int) -> list[str]:
    """The messages `journalctl -p <level>` shows."""
    return [msg for prio, msg in map(journald_parse, lines) if prio <= level]


def test_the_reader_model_itself():
    assert journald_parse("<3>boom") == (ERR, "boom")
    assert journald_parse("<13>user.notice") == (INFO, "<13>user.notice")     # a facility: not a level prefix
    assert journald_parse("no prefix") == (INFO, "no prefix")
    assert journald_parse("<x>y") == (INFO, "<x>y")


@pytest.fixture
def journal_file(tmp_path, monkeypatch):
    """A file JOURNAL_STREAM names, as systemd names the stream socket. Tests make it stderr
    themselves (pytest puts its own capture back between a fixture's setup and the test)."""
    f = open(tmp_path / "stderr", "w+", buffering=1)
    st = os.fstat(f.fileno())
    monkeypatch.setenv("JOURNAL_STREAM", f"{st.st_dev}:{st.st_ino}")
    yield f
    structlog.reset_defaults()
    f.close()


def test_journal_stream_needs_both_numbers_of_this_very_stream(journal_file, tmp_path):
    assert events.journal_stream(journal_file)
    st = os.fstat(journal_file.fileno())
    other = open(tmp_path / "other", "w")
    try:
        assert not events.journal_stream(other)                 # inherited variable, stderr redirected
    finally:
        other.close()
    for value in (f"{st.st_dev}:{st.st_ino + 1}", f"{st.st_dev + 1}:{st.st_ino}", f"{st.st_dev}",
                  f"{st.st_dev}:", f":{st.st_ino}", "a:b", ""):
        assert not events.journal_stream(journal_file, env={"JOURNAL_STREAM": value}), value
    assert not events.journal_stream(journal_file, env={})
    assert not events.journal_stream(io.StringIO(), env={"JOURNAL_STREAM": f"{st.st_dev}:{st.st_ino}"})


def _lines(f) -> list[str]:
    f.flush()
    f.seek(0)
    return f.read().splitlines()


def test_events_carry_their_level_as_priority_and_journalctl_p_err_finds_the_fault(journal_file, monkeypatch):
    monkeypatch.setattr(sys, "stderr", journal_file)
    events.configure()                                    # detected: no argument says "journal"
    log = events.get()
    log.info("loop_start", rate_hz=1000)
    log.warning("sd_notify_failed", error="x")
    log.error("fault", reason="joint feedback stale")
    log.critical("drive_stop_unconfirmed", node="motor")
    log.debug("not shown at info")
    print("bowdend: config error: rig.yaml: loop.rate_hz: must be > 0", file=sys.stderr)
    print("bowdend: warning: ", end="", file=sys.stderr)          # one line in two writes
    print("sweep shorter than asked", file=sys.stderr)
    lines = _lines(journal_file)
    assert [journald_parse(ln)[0] for ln in lines] == [INFO, WARNING, ERR, 2, ERR, WARNING]
    parsed = [json.loads(journald_parse(ln)[1]) for ln in lines[:4]]
    assert [p["event"] for p in parsed] == ["loop_start", "sd_notify_failed", "fault", "drive_stop_unconfirmed"]
    assert parsed[2]["level"] == "error" and parsed[2]["reason"] == "joint feedback stale"
    shown = journalctl_p(lines, ERR)
    assert [json.loads(m)["event"] for m in shown[:2]] == ["fault", "drive_stop_unconfirmed"]
    assert shown[2] == "bowdend: config error: rig.yaml: loop.rate_hz: must be > 0" and len(shown) == 3
    assert journalctl_p(lines, WARNING)[-1] == "bowdend: warning: sweep shorter than asked"


def test_debug_level_is_priority_7(journal_file, monkeypatch):
    monkeypatch.setattr(sys, "stderr", journal_file)
    events.configure(level=10)
    events.get().debug("tick_detail", n=1)
    assert [journald_parse(ln)[0] for ln in _lines(journal_file)] == [DEBUG]


def test_no_prefix_without_the_journal(tmp_path, monkeypatch):
    f = open(tmp_path / "stderr", "w+", buffering=1)
    monkeypatch.setattr(sys, "stderr", f)
    monkeypatch.setenv("JOURNAL_STREAM", "1:2")                   # someone else's stream
    try:
        events.configure()
        events.get().error("fault", reason="r")
        print("bowdend: error", file=sys.stderr)
        lines = _lines(f)
        assert json.loads(lines[0])["event"] == "fault" and lines[1] == "bowdend: error"
        assert sys.stderr is f
    finally:
        structlog.reset_defaults()
        f.close()


def test_priority_stream_prefixes_each_line_once_and_keeps_given_prefixes():
    out = io.StringIO()
    s = events.PriorityStream(out)
    s.write("<6>{\"a\": 1}")
    s.write("\n")
    s.write("Traceback (most recent call last):\n  File \"x\"\nValueError: y\n")
    s.write("<4>partial ")
    s.write("<not a prefix>\n")
    assert out.getvalue().splitlines() == ['<6>{"a": 1}', "<3>Traceback (most recent call last):",
                                           '<3>  File "x"', "<3>ValueError: y", "<4>partial <not a prefix>"]
    assert not s.isatty()


def test_the_daemon_fault_goes_to_priority_err_end_to_end(tmp_path):
    """A real `bowdend run` whose joint never answers (no simulated rig): the fault event is
    <3>, the run's info events <6>; journalctl -p err shows the fault and nothing routine."""
    err = tmp_path / "stderr"
    with open(err, "w") as f:
        st = os.fstat(f.fileno())
        env = {**os.environ, "JOURNAL_STREAM": f"{st.st_dev}:{st.st_ino}"}
        p = subprocess.run([sys.executable, "-m", "bowdend.cli", "run", "--no-log", "--duration", "3",
                            "--set", "sim.enabled=false", "--set", "safety.startup_timeout=0.5",
                            "--set", "loop.priority=null"],
                           stdout=subprocess.PIPE, stderr=f, stdin=subprocess.DEVNULL, env=env, cwd=tmp_path,
                           timeout=120, text=True)
    lines = err.read_text().splitlines()
    assert p.returncode == 1, lines
    assert lines and all(ln.startswith("<") for ln in lines), lines
    msgs = [(prio, json.loads(msg)) for prio, msg in map(journald_parse, lines)]
    faults = [m for prio, m in msgs if m["event"] == "fault"]
    assert faults and "no feedback" in faults[0]["reason"]
    for prio, m in msgs:
        assert prio == events.PRIORITY[m["level"]], m
    shown = [json.loads(m)["event"] for m in journalctl_p(lines, ERR)]
    assert "fault" in shown and all(json.loads(msg)["level"] in ("error", "critical")
                                    for msg in journalctl_p(lines, ERR))
    assert any(prio == INFO for prio, _ in msgs)          # routine events stay out of -p err


def test_a_helper_process_shares_the_priorities(tmp_path):
    """The daemon's helpers (log writer, live server) start through bowdend.child and write to the
    daemon's stderr: under journald their warnings and tracebacks carry priorities too, and
    with stderr elsewhere (JOURNAL_STREAM inherited, not matching) nothing is prefixed."""
    from bowdend import child
    (tmp_path / "noisy_helper.py").write_text(
        "import sys\nprint('warning: pipe slow', file=sys.stderr)\nraise RuntimeError('boom')\n")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path), str(REPO)])}
    for journal in (True, False):
        err = tmp_path / f"stderr-{journal}"
        with open(err, "w") as f:
            st = os.fstat(f.fileno())
            env["JOURNAL_STREAM"] = f"{st.st_dev}:{st.st_ino + (0 if journal else 1)}"
            p = subprocess.run([sys.executable, "-c", child._RUN, "noisy_helper"], stderr=f, env=env,
                               stdin=subprocess.DEVNULL, timeout=60)
        lines = err.read_text().splitlines()
        assert p.returncode == 1 and lines[0].endswith("warning: pipe slow") and "RuntimeError: boom" in lines[-1]
        if journal:
            assert journald_parse(lines[0])[0] == WARNING
            assert all(journald_parse(ln)[0] == ERR for ln in lines[1:]), lines     # the traceback: -p err
        else:
            assert not any(ln.startswith("<") for ln in lines), lines
