"""The log writer one run gets (log.writer: a child process or a thread), started, with
its failures to open sorted by how the operator reacts (bowdend.errors)."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping, Sequence

from bowdend.config import Config
from bowdend.errors import BowdendError, UsageError
from bowdend.log.frames import FrameBus
from bowdend.log.proc import ProcessLogWriter, WriterError
from bowdend.log.schema import AxisChannels
from bowdend.log.writer import LogPathError, TickLogWriter


def open_writer(cfg: Config, path: Path, metadata: dict[str, str], retention_glob: str | None,
                tension: bool = False, setpoints: bool = False, preview: bool = False, *,
                axes: Sequence[AxisChannels] | None = None, multi: bool = False,
                axis_metadata: Mapping[str, Mapping[str, str]] | None = None,
                frames: Sequence[FrameBus] | None = None) -> Any:
    """A started ProcessLogWriter or TickLogWriter for ``path``: UsageError (exit 2) for a
    path the operator must fix (a symlink planted there), BowdendError for the rest.
    One axis: ``setpoints``: the run takes streamed setpoints (a /bowdend/setpoint_in channel);
    ``preview``: the run logs the controller's delay estimate (a /bowdend/preview channel).
    Several (issue #19): ``axes`` gives each axis's channels instead (``writer.axis(i)`` logs
    axis i's records), ``multi`` the per-axis topics, ``axis_metadata`` the ``bowdend/axis/<name>``
    records (result.log_metadata_axes). ``frames`` (log.frames): the buses whose raw CAN frames
    the log records."""
    lc = cfg.log
    cls: Any = ProcessLogWriter if lc.writer == "process" else TickLogWriter
    extra = {"sched": lc.writer_sched} if lc.writer == "process" else {}
    writer = cls(str(path), metadata=metadata, **extra,
                 chunk_size=lc.chunk_kib * 1024, compression=lc.compression,
                 max_chunk_age_s=lc.max_loss_s / 2, rotate_bytes=int(lc.rotate_mb * 2**20),
                 rotate_s=lc.rotate_s, keep_bytes=int(lc.keep_mb * 2**20),
                 retention_glob=retention_glob, tension=tension, setpoints=setpoints, preview=preview,
                 axes=axes, multi=multi, axis_metadata=axis_metadata, frames=frames)
    try:
        writer.start()
    except LogPathError as exc:
        raise UsageError(str(exc)) from exc
    except OSError as exc:
        msg = str(exc) if isinstance(exc, WriterError) else f"cannot write the log {path}: {exc}"
        raise BowdendError(msg) from exc
    return writer
