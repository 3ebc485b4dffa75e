"""`bowdend install-service`: put the units, network file, drop-ins, Foxglove layouts and
example configs that ship in the wheel where systemd and the operator look for them.

Why a command: ``pip install bowdend`` on a rig PC leaves no checkout to copy
``systemd/bowdend.service`` from, and a bowdend in a venv is not on systemd's PATH (the unit
runs ``/usr/bin/env bowdend``): this writes the ExecStart= drop-in that points at it.

It never runs systemctl and never replaces a file that differs from the shipped one without
``--force``; ``/etc/bowdend/rig.yaml`` (``--config``) is never replaced. Conflicts are found
before anything is written (exit 2, nothing changed). ``--prefix DIR`` stages the tree
under DIR (a package root); ``--dry-run`` prints what it would do.
"""

from __future__ import annotations

import argparse
import os
import pwd
import re
import shutil
import sys
import tempfile
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import yaml

from bowdend.errors import EXIT_OK, UsageError

UNITS = ("bowdend.service", "bowdend@.service", "bowdend-can0.service")   # bowdend@IFACE: another interface
NETWORK = "80-can0.network"
SYSTEM_PATH = ("/usr/local/sbin", "/usr/local/bin", "/usr/sbin", "/usr/bin", "/sbin", "/bin")
EXEC_DROP_IN = "10-exec.conf"
_ENV_EXEC = re.compile(r"^ExecStart=/usr/bin/env bowdend (?P<args>.+)$", re.M)


@dataclass
class Item:
    """One file to write: where, what, and whether an existing different file may be replaced."""
    target: Path
    data: bytes
    replaceable: bool = True


def _shipped(package: str) -> Any:
    try:
        return resources.files(package)
    except ModuleNotFoundError:     # an editable install made before bowdend.systemd existed
        raise UsageError(f"the shipped files ({package}) are not installed: reinstall bowdend "
                         "(pip install bowdend, or pip install -e . in a checkout)") from None


def drop_in_names() -> list[str]:
    """The shipped optional drop-ins (systemd/drop-ins/NAME.conf), by NAME."""
    folder = _shipped("bowdend.systemd") / "drop-ins"
    return sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".conf"))


def example_names() -> list[str]:
    return sorted(p.name[:-5] for p in _shipped("bowdend.configs").iterdir() if p.name.endswith(".yaml"))


def bowdend_executable() -> str:
    """The command that runs this very bowdend: the script beside the interpreter (a venv's
    bin/), else ``python -m bowdend`` of this interpreter."""
    script = Path(sys.executable).parent / "bowdend"
    if script.is_file() and os.access(script, os.X_OK):
        return str(script.absolute())
    return f"{Path(sys.executable).absolute()} -m bowdend"


def on_system_path(command: str) -> bool:
    """Whether the unit's ``/usr/bin/env bowdend`` finds this bowdend on systemd's PATH."""
    found = shutil.which("bowdend", path=os.pathsep.join(SYSTEM_PATH))
    exe = command.split()[0]
    return found is not None and " -m " not in command and os.path.exists(exe) and os.path.samefile(found, exe)


def exec_drop_in(unit_text: str, command: str) -> bytes | None:
    """The ExecStart= override pointing at ``command``, with the unit's own arguments (None if
    the unit does not start bowdend through /usr/bin/env)."""
    m = _ENV_EXEC.search(unit_text)
    if m is None:
        return None
    return (f"# Written by bowdend install-service: bowdend is not on systemd's PATH ({':'.join(SYSTEM_PATH[:4])})\n"
            f"# but at {command.split()[0]}; re-run it after moving the install.\n"
            f"[Service]\nExecStart=\nExecStart={command} {m['args']}\n").encode()


def _referenced_files(doc: Any, folder: Any) -> set[str]:
    """Names of the files beside an example config that it refers to (a DBC, an EDS, a CSV)."""
    found: set[str] = set()
    if isinstance(doc, dict):
        for v in doc.values():
            found |= _referenced_files(v, folder)
    elif isinstance(doc, list):
        for v in doc:
            found |= _referenced_files(v, folder)
    elif isinstance(doc, str) and doc and "/" not in doc and not doc.endswith(".yaml") and (folder / doc).is_file():
        found.add(doc)
    return found


def plan(prefix: Path, drop_ins: list[str], networkd: bool, config: str | None,
         command: str | None = None) -> tuple[list[Item], list[str]]:
    """The files to write under ``prefix`` and the notes to print."""
    units = _shipped("bowdend.systemd")
    configs = _shipped("bowdend.configs")
    etc_units = prefix / "etc/systemd/system"
    share = prefix / "usr/local/share/bowdend"
    items = [Item(etc_units / u, (units / u).read_bytes()) for u in UNITS]
    notes: list[str] = []
    if networkd:
        items.append(Item(prefix / "etc/systemd/network" / NETWORK, (units / NETWORK).read_bytes()))
    for name in drop_ins:
        items.append(Item(etc_units / "bowdend.service.d" / f"{name}.conf",
                          (units / "drop-ins" / f"{name}.conf").read_bytes()))
    command = command or bowdend_executable()
    if not on_system_path(command):
        body = exec_drop_in((units / "bowdend.service").read_text(), command)
        if body is None:
            notes.append("warning: bowdend.service does not run /usr/bin/env bowdend: no ExecStart= drop-in written")
        else:       # the template runs the same ExecStart= (its [Service] is the unit's)
            items += [Item(etc_units / f"{u}.d" / EXEC_DROP_IN, body) for u in ("bowdend.service", "bowdend@.service")]
            if command.startswith(("/home/", "/root/")):
                notes.append(f"warning: {command.split()[0]} is under /home or /root, which the unit hides "
                             "(ProtectHome=yes): install bowdend under /opt or /usr/local")
    for p in sorted(configs.iterdir(), key=lambda p: p.name):
        if p.name.endswith((".json", ".yaml", ".dbc")):
            items.append(Item(share / ("" if p.name.endswith(".json") else "examples") / p.name, p.read_bytes()))
    if config is not None:
        example = configs / f"{config}.yaml"
        items.append(Item(prefix / "etc/bowdend/rig.yaml", example.read_bytes(), replaceable=False))
        for name in sorted(_referenced_files(yaml.safe_load(example.read_text()), configs)):
            items.append(Item(prefix / "etc/bowdend" / name, (configs / name).read_bytes(), replaceable=False))
    return sorted(items, key=lambda i: str(i.target)), notes


def _state(item: Item) -> str:
    try:
        old = item.target.read_bytes()
    except FileNotFoundError:
        return "new"
    except OSError as exc:
        raise UsageError(f"cannot read {item.target}: {exc.strerror}") from None
    return "same" if old == item.data else "differs"


def _write(path: Path, data: bytes) -> None:
    """Atomically: a temporary file in the same folder, renamed over the target (0644)."""
    path.parent.mkdir(parents=True, exist_ok=True, mode=0o755)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def install(items: list[Item], *, force: bool, dry_run: bool, out: Any = None) -> list[str]:
    """Write ``items`` (conflicts checked first: a UsageError, nothing written); one line each."""
    out = out or sys.stdout
    states = [(item, _state(item)) for item in items]
    blocked = [i for i, s in states if s == "differs" and i.replaceable and not force]
    if blocked:
        many = len(blocked) > 1
        raise UsageError(f"{len(blocked)} installed file{'s differ' if many else ' differs'} from the shipped "
                         f"one{'s' if many else ''}: {', '.join(str(i.target) for i in blocked)} "
                         "(--force replaces them; edits belong in drop-ins: systemctl edit bowdend)")
    lines = []
    for item, state in states:
        if state == "same":
            line = f"unchanged {item.target}"
        elif state == "differs" and not item.replaceable:
            line = f"kept {item.target} (exists; not replaced)"
        else:
            verb = "replaced" if state == "differs" else "installed"
            line = f"{'would be ' if dry_run else ''}{verb} {item.target}"
            if not dry_run:
                try:
                    _write(item.target, item.data)
                except OSError as exc:
                    hint = " (run as root, or --prefix DIR)" if isinstance(exc, PermissionError) else ""
                    raise UsageError(f"cannot write {item.target}: {exc.strerror}{hint}") from None
        print(line, file=out)
        lines.append(line)
    return lines


def _has_user(name: str) -> bool:
    try:
        pwd.getpwnam(name)
    except KeyError:
        return False
    return True


def cmd_install_service(args: argparse.Namespace) -> int:
    prefix = Path(args.prefix).absolute() if args.prefix else Path("/")
    available = drop_in_names()
    for name in args.drop_in:
        if name not in available:
            raise UsageError(f"--drop-in {name}: not a shipped drop-in (there are: {', '.join(available)})")
    if args.config is not None and args.config not in example_names():
        raise UsageError(f"--config {args.config}: not a shipped example (there are: {', '.join(example_names())})")
    items, notes = plan(prefix, list(dict.fromkeys(args.drop_in)), args.networkd, args.config)
    install(items, force=args.force, dry_run=args.dry_run)
    for note in notes:
        print(note)
    if prefix == Path("/") and not args.dry_run:
        steps = [] if _has_user("bowdend") else \
            ["useradd --system --home-dir /var/lib/bowdend --shell /usr/sbin/nologin bowdend"]
        steps += ["bowdend check-config /etc/bowdend/rig.yaml" if args.config else
                  "install -m 0644 -D /usr/local/share/bowdend/examples/rig-odrive.yaml /etc/bowdend/rig.yaml  "
                  "# then edit it (or --config rig-odrive)",
                  "systemctl daemon-reload && systemctl enable --now bowdend-can0 bowdend"]
        print("next:\n" + "\n".join(f"  {s}" for s in steps))
    return EXIT_OK


def register(sub: Any) -> None:
    p = sub.add_parser("install-service", help="install the shipped systemd units, drop-ins, Foxglove layouts and "
                       "example configs", description=__doc__.split("\n\n")[0],
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--prefix", metavar="DIR", help="install under DIR instead of / (a staging or package root)")
    p.add_argument("--dry-run", action="store_true", help="print what would be written, write nothing")
    p.add_argument("--force", action="store_true", help="replace installed units that differ from the shipped ones")
    p.add_argument("--drop-in", action="append", default=[], metavar="NAME",
                   help="also install systemd/drop-ins/NAME.conf (live: the Foxglove view's AF_INET; udp: a "
                        "udp_multicast bus), repeatable")
    p.add_argument("--networkd", action="store_true",
                   help="also install 80-can0.network (systemd-networkd brings can0 up instead of bowdend-can0)")
    p.add_argument("--config", metavar="EXAMPLE", help="write /etc/bowdend/rig.yaml from a shipped example (e.g. "
                   "rig-odrive), with the files it refers to; never replaces an existing one")
    p.set_defaults(func=cmd_install_service)
