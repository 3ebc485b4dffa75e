"""Operator-facing events with structlog: one line per event, JSON when stderr is
not a terminal (journald, CI), human-readable when it is.

When stderr is the journal (systemd sets ``JOURNAL_STREAM`` to the stream's
``device:inode``), every line starts with its syslog priority ``<N>`` (sd-daemon(3)),
so ``journalctl -p err`` finds faults: journald strips the prefix and files the line
under that priority instead of the stream's default (info)."""

from __future__ import annotations

import logging
import os
import re
import sys

import structlog

# syslog(3) priorities of structlog's level names (journald reads them from the prefix).
PRIORITY = {"critical": 2, "exception": 3, "error": 3, "warning": 4, "warn": 4, "notice": 5,
            "info": 6, "debug": 7}
# A line bowdend writes outside the event stream (the one-line `bowdend: ...` error of the
# CLI, a warning printed by a command, a traceback): an error unless it says it is a warning.
PLAIN_PRIORITY, WARNING_PRIORITY = 3, 4
_HAS_PREFIX = re.compile(r"<[0-7]>")


def journal_stream(stream=None, env: dict | None = None) -> bool:
    """True if ``stream`` (stderr) is the journal stream systemd connected: ``JOURNAL_STREAM``
    names its (st_dev, st_ino). Only a match counts: the variable is inherited by children
    whose stderr was redirected elsewhere (a pipe, a file), and those get no prefixes."""
    value = (os.environ if env is None else env).get("JOURNAL_STREAM", "")
    dev, sep, ino = value.partition(":")
    if not sep or not dev.isdigit() or not ino.isdigit():
        return False
    stream = sys.stderr if stream is None else stream
    try:
        st = os.fstat(stream.fileno())
    except (AttributeError, OSError, ValueError):      # no fd (captured, closed)
        return False
    return (st.st_dev, st.st_ino) == (int(dev), int(ino))


def plain_priority(line: str) -> int:
    """The priority of a line written without a prefix (print to stderr, a traceback)."""
    return WARNING_PRIORITY if "warning:" in line[:40] else PLAIN_PRIORITY


class _QuietStream:
    """stderr that never raises: a closed terminal (EIO), a reader gone (EPIPE) or a full
    pipe must not turn an event into a traceback mid safe stop. What cannot be written is
    lost; the MCAP log and the exit code still say what happened."""

    def __init__(self, stream) -> None:
        self.stream = stream

    def write(self, text: str) -> int:
        try:
            return self.stream.write(text)
        except (OSError, ValueError):
            return 0

    def flush(self) -> None:
        try:
            self.stream.flush()
        except (OSError, ValueError):
            pass


class PriorityStream:
    """stderr under journald: each line that does not carry ``<N>`` yet gets one
    (plain_priority), so a config error or a traceback is not filed as info. Lines may
    arrive in pieces (print writes the text, then the newline): the prefix goes at the
    start of each line, once."""

    def __init__(self, stream) -> None:
        self.stream = stream
        self._at_start = True

    def write(self, text: str) -> int:
        out = []
        for piece in text.splitlines(keepends=True):
            if self._at_start and not _HAS_PREFIX.match(piece):
                out.append(f"<{plain_priority(piece)}>")
            out.append(piece)
            self._at_start = piece.endswith(("\n", "\r"))
        self.stream.write("".join(out))
        return len(text)

    def flush(self) -> None:
        self.stream.flush()

    def fileno(self) -> int:
        return self.stream.fileno()

    def isatty(self) -> bool:
        return False

    def __getattr__(self, name: str):     # encoding, errors, buffer...: the real stream's
        return getattr(self.stream, name)


def _prefixer(renderer):
    """The renderer, then ``<N>`` of the event's level before the line (outside the JSON)."""
    def render(logger, method: str, event_dict: dict) -> str:
        level = str(event_dict.get("level", method))
        return f"<{PRIORITY.get(level, 6)}>{renderer(logger, method, event_dict)}"
    return render


def journal_stderr(journal: bool | None = None) -> bool:
    """Under journald (``journal`` None: detected), stderr becomes a PriorityStream, so what is
    printed outside the events (a warning, a traceback) carries a priority. The daemon's helper
    processes call it first thing: they share its stderr. Returns whether it is the journal."""
    if journal is None:
        journal = journal_stream()
    if journal and not isinstance(sys.stderr, PriorityStream):
        sys.stderr = PriorityStream(sys.stderr)
    return journal


def configure(json: bool | None = None, level: int = logging.INFO, journal: bool | None = None) -> None:
    """``journal`` None: detected (journal_stream); under journald stderr becomes a
    PriorityStream too (journal_stderr)."""
    journal = journal_stderr(journal)
    if json is None:
        json = journal or not sys.stderr.isatty()
    renderer = structlog.processors.JSONRenderer() if json else structlog.dev.ConsoleRenderer(colors=False)
    if journal:
        renderer = _prefixer(renderer)
    structlog.configure(
        processors=[structlog.processors.add_log_level,
                    structlog.processors.TimeStamper(fmt="iso", utc=True),
                    renderer],
        wrapper_class=structlog.make_filtering_bound_logger(level),
        logger_factory=structlog.PrintLoggerFactory(file=_QuietStream(sys.stderr)),
        cache_logger_on_first_use=False,
    )


def get(name: str = "bowdend") -> structlog.typing.FilteringBoundLogger:
    return structlog.get_logger(name)
