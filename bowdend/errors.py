"""bowdend's error tree (root and protocol/bus errors live in the driver layer).

Split by how a caller reacts:
- ConfigError: the operator fixes the file; exit 2 before any CAN traffic.
- UsageError: the operator fixes the command line; exit 2.
- DriveFault (and CommandRejected): the drive or the last guard stopped the rig; exit 1.
- DaemonError: start/stop/status could not be carried out (another one runs, none runs).
"""

from __future__ import annotations

from bowdend.drivers.errors import BowdendError, BusError, DriveFault, MalformedFrame, ProtocolError

__all__ = ["BowdendError", "BusError", "ConfigError", "DaemonError", "DriveFault",
           "MalformedFrame", "ProtocolError", "UsageError"]


# Exit codes of every command (README "Exit codes"): one table, named once.
EXIT_OK = 0            # clean stop, the drive confirmed it stopped
EXIT_FAULT = 1         # fault, the drive brought to a safe state and confirmed
EXIT_USAGE = 2         # config or usage error, before any CAN traffic
EXIT_UNCONFIRMED = 3   # the drive was commanded and its stop could not be confirmed
EXIT_DAMAGED = 4       # replay: the log is damaged (what could be read is reported)
EXIT_INTERRUPTED = 130 # an offline command (replay, identify, an export) stopped by Ctrl-C (128 + SIGINT)


class ConfigError(BowdendError):
    def __init__(self, file: str, key: str, problem: str) -> None:
        where = f"{file}: {key}" if key else file
        super().__init__(f"{where}: {problem}")
        self.file, self.key, self.problem = file, key, problem


class UsageError(BowdendError):
    pass


class DaemonError(BowdendError):
    pass
