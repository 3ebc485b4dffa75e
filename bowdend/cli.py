"""The bowdend command line.

Exit codes: 0 clean stop; 1 fault, the drive confirmed safe; 2 config or usage error;
3 the drive's stop could not be confirmed; 4 (replay) the log is damaged.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import select
import sys
import threading

from bowdend import __version__, events
from bowdend.config import Config
from bowdend.runtime import build
from bowdend.commands import install_signals, live_sinks, load_config, print_summary, resolve_log_path
from bowdend.errors import EXIT_FAULT, EXIT_INTERRUPTED, EXIT_OK, EXIT_USAGE, BowdendError, ConfigError, UsageError

# Commands whose only effect is what they print: a reader that went away (`| head`) is a
# clean end for them, exit 0.
OUTPUT_ONLY = frozenset({"check-config", "replay", "status", "scan", "layout"})


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="bowdend", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--version", action="version", version=f"bowdend {__version__}")
    sub = p.add_subparsers(dest="command", required=True)

    run = sub.add_parser("run", help="run the control loop in the foreground")
    run.add_argument("-c", "--config", help="YAML config (default: the embedded simulated rig)")
    run.add_argument("--duration", type=float, help="seconds of tracking, then a safe stop")
    run.add_argument("--log", help="MCAP log path (overrides log.path; {time} is expanded)")
    run.add_argument("--no-log", action="store_true", help="do not write an MCAP log")
    run.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                     help="override a config key, e.g. controller.mode=none (repeatable)")
    run.add_argument("--json", action="store_true", help="print the summary as JSON")
    run.add_argument("--live", action="store_true",
                     help="serve the ticks to Foxglove over WebSocket (live.host:live.port, default "
                          "ws://127.0.0.1:8765; same as live.enabled: true)")

    sim = sub.add_parser("sim", help="run only the simulated rig on the configured bus")
    sim.add_argument("-c", "--config", help="YAML config (default: the embedded simulated rig)")
    sim.add_argument("--duration", type=float, help="seconds to serve, then exit")
    sim.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")

    chk = sub.add_parser("check-config", help="validate a config without touching the bus")
    chk.add_argument("config", nargs="?", help="YAML config (default: the embedded one)")
    chk.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    return p


def cmd_run(args: argparse.Namespace) -> int:
    from bowdend.runtime import runner
    cfg = load_config(args)
    from bowdend.runtime.result import retention_glob
    template = None if args.no_log else (args.log or cfg.log.path)
    log_path = resolve_log_path(cfg, args.log, args.no_log)
    if log_path is not None:    # exit 2 before any CAN traffic, creating nothing
        build.check_log_path(log_path, "" if args.log else "log.path", "--log" if args.log else cfg.source)
    sinks = live_sinks(cfg, args.live)
    try:
        result = runner.run(cfg, duration=args.duration, log_path=log_path,
                            attach=lambda d: install_signals(d.request_stop),
                            retention_glob=retention_glob(template) if template else None, sinks=sinks)
    finally:
        for sink in sinks:
            sink.close()
    try:
        if args.json:
            print(json.dumps(result.as_dict(), indent=2, default=str))
        else:
            print_summary(result, out=sys.stdout)
        if sys.stdout is not None:
            sys.stdout.flush()
    except BrokenPipeError:     # the drive is stopped and the log closed: the run's code stands
        _quiet_stdout()
    return result.exit_code


def cmd_sim(args: argparse.Namespace) -> int:
    cfg = load_config(args)
    from bowdend.runtime.runner import sim_rigs
    stop = threading.Event()
    install_signals(lambda reason: stop.set())
    log = events.get()
    opened: list = []
    try:
        rig = sim_rigs(cfg, opened)      # every axis's plant and nodes, on its buses
        for ax in cfg.axes:
            log.info("sim_start", can=ax.cfg.can, motor_node=ax.cfg.motor.node_id, joint_node=ax.cfg.joint.node_id,
                     **({"axis": ax.name} if cfg.multi else {}))
        if args.duration:
            timer = threading.Timer(args.duration, stop.set)
            timer.daemon = True             # a signal before --duration ends the process now
            timer.start()
        rig.serve(stop)
        motor = rig.motor if hasattr(rig, "motor") else rig.rigs[0].motor
        wd = getattr(motor, "watchdog", None)
        log.info("sim_stop", syncs=rig.syncs, commands=getattr(motor, "commands", None),
                 watchdog_trips=getattr(wd, "trips", None), watchdog_tripped_by=getattr(wd, "tripped_by", None),
                 malformed=rig.malformed, rejected=rig.rejected, receive_errors=rig.receive_errors,
                 send_errors=rig.send_errors, last_error=rig.last_error)
    finally:
        for bus in opened:
            bus.shutdown()
    return EXIT_OK


def cmd_check_config(args: argparse.Namespace) -> int:
    cfg = load_config(args)
    from bowdend.runtime import bustopo
    specs = bustopo.check(cfg)      # what `run` refuses before any CAN traffic, refused here too
    lines = [_axis_line(ax.cfg) for ax in cfg.axes]
    _shadowed_plugins()
    if not cfg.multi:
        print(f"{cfg.source}: ok ({lines[0]})")
        return EXIT_OK
    print(f"{cfg.source}: ok ({len(cfg.axes)} axes on {len(specs)} bus{'es' if len(specs) > 1 else ''}, "
          f"{cfg.loop.rate_hz:g} Hz, sim {'on' if cfg.sim.enabled else 'off'})")
    for ax, line in zip(cfg.axes, lines):
        print(f"  {ax.name}: {line}")
    return EXIT_OK


def _shadowed_plugins() -> None:
    """A plugin that took a built-in protocol's name is ignored (built-in names win); say so
    where the operator checks a config, not on every run (the scan reads every package's metadata)."""
    from bowdend.drivers import registry
    for table in registry.TABLES:
        for what in registry.shadowed(table):
            print(f"warning: {what} has the name of a built-in protocol and is ignored", file=sys.stderr)


def _axis_line(cfg: Config) -> str:
    ref = cfg.reference.kind
    if ref == "file":           # the file read and checked as `run` will (exit 2 naming the line)
        from bowdend.runtime import trajfile
        traj = trajfile.load(cfg)
        ref = f"file {cfg.reference.path}: {traj.duration:.3f} s, peak {traj.peak_velocity():.3g} rad/s"
    elif ref == "stream":
        ref = f"stream on {cfg.reference.host}:{cfg.reference.port}"
    return (f"motor {cfg.motor.protocol} node {cfg.motor.node_id}, joint {cfg.joint.protocol} "
            f"node {cfg.joint.node_id}, {cfg.loop.rate_hz:g} Hz, mode {cfg.controller.mode}, "
            f"sim {'on' if cfg.sim.enabled else 'off'}, reference {ref}")


COMMANDS = {"run": cmd_run, "sim": cmd_sim, "check-config": cmd_check_config}

# Modules that add their own sub-commands: each has register(subparsers), which adds
# parsers and sets `func` (args -> exit code) as their default. Imported lazily so a
# missing optional dependency of one command never breaks the others.
COMMAND_MODULES = ("bowdend.analysis.replay", "bowdend.analysis.identify", "bowdend.service.commands",
                   "bowdend.service.send", "bowdend.service.install", "bowdend.live.layout",
                   "bowdend.service.scan")


def _register_modules(parser: argparse.ArgumentParser) -> None:
    import importlib
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name == name:
                continue        # not written yet
            raise
        module.register(sub)


def _quiet_stdout() -> None:
    """After a BrokenPipeError on stdout: point it at /dev/null, so nothing (not even the
    interpreter's flush at exit) writes to the dead pipe again (the Python docs' recipe)."""
    try:
        fd = sys.stdout.fileno()
    except (AttributeError, OSError, ValueError):    # None, or not a real file (in-process tests)
        fd = None
    if fd is not None:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, fd)
        os.close(devnull)
    else:
        sys.stdout = open(os.devnull, "w")   # noqa: SIM115 - lives as long as the process


def _stdout_broken() -> bool:
    """Whether stdout is the pipe that broke (a BrokenPipeError may also come from a socket)."""
    try:
        sys.stdout.flush()
    except (OSError, ValueError):
        return True
    except AttributeError:
        return False
    try:
        poller = select.poll()
        poller.register(sys.stdout.fileno(), select.POLLOUT)
        return any(ev & (select.POLLERR | select.POLLHUP) for _fd, ev in poller.poll(0))
    except (AttributeError, OSError, ValueError):
        return False


def _check_duration(args: argparse.Namespace) -> str | None:
    d = getattr(args, "duration", None)
    if isinstance(d, float) and not (math.isfinite(d) and d > 0):
        return f"--duration must be a positive number of seconds, got {d}"
    return None


def main(argv: list[str] | None = None) -> int:
    events.configure()          # first: under the journal, even a usage error gets its priority
    parser = _parser()
    _register_modules(parser)
    args = parser.parse_args(argv)
    problem = _check_duration(args)
    if problem:
        print(f"bowdend: {problem}", file=sys.stderr)
        return EXIT_USAGE
    try:
        func = getattr(args, "func", None) or COMMANDS[args.command]
        code = func(args)
    except BrokenPipeError as exc:
        if _stdout_broken():
            _quiet_stdout()
            return EXIT_OK if args.command in OUTPUT_ONLY else EXIT_FAULT
        print(f"bowdend: connection closed: {exc}", file=sys.stderr)
        return EXIT_FAULT
    except BowdendError as exc:    # config and usage errors: exit 2; everything else (bus, drive): 1
        what = "config error: " if isinstance(exc, ConfigError) else ""
        print(f"bowdend: {what}{exc}", file=sys.stderr)
        return EXIT_USAGE if isinstance(exc, (ConfigError, UsageError)) else EXIT_FAULT
    except KeyboardInterrupt:      # Ctrl-C in a command without a drive (the loop turns SIGINT into a safe stop)
        print("bowdend: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    try:
        if sys.stdout is not None:
            sys.stdout.flush()      # what is still buffered, so a closed pipe shows here, not at exit
    except BrokenPipeError:
        _quiet_stdout()
    return code


if __name__ == "__main__":
    sys.exit(main())
