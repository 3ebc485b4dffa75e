"""The hardened, device-ordered unit (systemd/bowdend.service and its template
bowdend@.service).

What runs here: `systemd-analyze security --offline` (the score) and `verify`, the unit's
system call filter expanded from `systemd-analyze syscall-filter` and checked against the
calls a real run makes (strace), and the daemon actually run under that very filter
(libseccomp, tests/support/seccomp_exec.py). What does not: the machine's PID 1 is not
systemd, so no test starts the unit itself; the namespace, device-cgroup and /proc
directives are checked by systemd-analyze, not enforced on a running daemon (docs/service.md,
"Hardening", says which)."""

from __future__ import annotations

import grp
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
SYSTEMD = REPO / "systemd"
UNIT, TEMPLATE = SYSTEMD / "bowdend.service", SYSTEMD / "bowdend@.service"
ANALYZE = shutil.which("systemd-analyze")
needs_analyze = pytest.mark.skipif(ANALYZE is None, reason="systemd-analyze not installed "
                                   "(apt-get install -y --no-install-recommends systemd)")
PYTHON = sys.executable
BOWDEND = [PYTHON, "-m", "bowdend.cli"]


def directives(path: Path) -> dict[str, dict[str, list[str]]]:
    """section -> key -> every value in order (systemd keeps repeated keys; configparser
    would keep only the last)."""
    out: dict[str, dict[str, list[str]]] = {}
    section = None
    for raw in path.read_text().splitlines():
        line = raw.strip()
        if not line or line[0] in "#;":
            continue
        if line.startswith("["):
            section = out.setdefault(line.strip("[]"), {})
            continue
        key, _, value = line.partition("=")
        assert section is not None, raw
        section.setdefault(key.strip(), []).append(value.strip())
    return out


def score(tmp: Path, unit: str, dropins: tuple[str, ...] = ()) -> tuple[float, str]:
    """(overall exposure, the table) of ``unit`` laid out in ``tmp`` like /etc/systemd/system."""
    shutil.copy(TEMPLATE if "@" in unit else UNIT, tmp / ("bowdend@.service" if "@" in unit else unit))
    if dropins:
        (tmp / f"{unit}.d").mkdir(exist_ok=True)
        for d in dropins:
            shutil.copy(SYSTEMD / "drop-ins" / d, tmp / f"{unit}.d" / d)
    p = subprocess.run([ANALYZE, "security", "--offline=true", "--no-pager", str(tmp / unit)],
                       capture_output=True, text=True, timeout=120)
    m = re.search(r"Overall exposure level for \S+: (\d+\.\d+)", p.stdout)
    assert m, p.stdout + p.stderr
    return float(m.group(1)), p.stdout


# --- the score ---------------------------------------------------------------------------------

@needs_analyze
def test_security_exposure_at_most_2_and_the_directives_the_issue_named_are_met(tmp_path):
    exposure, table = score(tmp_path, "bowdend.service")
    assert exposure <= 2.0, table
    open_items = {ln.split()[1] for ln in table.splitlines() if ln.startswith("✗")}
    for met in ("ProtectProc=", "ProcSubset=", "RemoveIPC=", "PrivateMounts=", "IPAddressDeny=",
                "PrivateUsers=", "SystemCallFilter=~@clock", "SystemCallFilter=~@debug",
                "SystemCallFilter=~@module", "SystemCallFilter=~@mount", "SystemCallFilter=~@obsolete",
                "SystemCallFilter=~@raw-io", "SystemCallFilter=~@reboot", "SystemCallFilter=~@swap",
                "SystemCallFilter=~@cpu-emulation"):
        assert met not in open_items, (met, table)
    # what stays open, each for a reason the unit's comments give
    assert open_items <= {"PrivateNetwork=", "RestrictRealtime=", "RestrictAddressFamilies=~…",
                          "RestrictAddressFamilies=~AF_NETLINK", "RestrictAddressFamilies=~AF_UNIX",
                          "PrivateDevices=", "DeviceAllow=", "MemoryDenyWriteExecute=", "UMask=",
                          "RootDirectory=/RootImage=", "SystemCallFilter=~@resources",
                          "SystemCallFilter=~@privileged"}, table


@needs_analyze
def test_the_template_instance_and_the_drop_ins_keep_it_at_most_2(tmp_path):
    assert score(tmp_path, "bowdend@can1.service")[0] <= 2.0
    for d in ("live.conf", "udp.conf"):          # AF_INET with loopback (and multicast) only
        with tempfile.TemporaryDirectory() as tmp:
            exposure, table = score(Path(tmp), "bowdend.service", (d,))
            assert exposure <= 2.0, table
            assert "IPAddressDeny=" in table and "RestrictAddressFamilies=~AF_(INET|INET6)" in table


@needs_analyze
def test_verify_passes_on_the_template_instance(tmp_path):
    shutil.copy(TEMPLATE, tmp_path / "bowdend@.service")
    p = subprocess.run([ANALYZE, "verify", "--man=no", str(tmp_path / "bowdend@can1.service")],
                       capture_output=True, text=True, timeout=120)
    ours = [ln for ln in p.stderr.splitlines() if "bowdend" in ln]
    assert p.returncode == 0 and not ours, p.stderr


# --- what the daemon needs stays -----------------------------------------------------------------

def test_the_unit_keeps_what_the_daemon_needs_and_says_it_in_one_place():
    s = directives(UNIT)["Service"]
    one = {k: v[-1] for k, v in s.items()}
    assert one["CPUSchedulingPolicy"] == "fifo" and int(one["LimitRTPRIO"]) >= 50
    assert one["LimitMEMLOCK"] == "infinity"
    assert s["RestrictAddressFamilies"] == ["AF_CAN AF_UNIX AF_NETLINK"]
    assert one["RuntimeDirectory"] == "bowdend" and one["StateDirectory"] == "bowdend"
    assert one["ReadWritePaths"] == "/var/lib/bowdend" and one["WorkingDirectory"] == "/var/lib/bowdend"
    assert "--socket-group bowdend" in one["ExecStart"]
    for key, value in {"PrivateMounts": "yes", "ProtectProc": "invisible", "ProcSubset": "pid",
                       "RemoveIPC": "yes", "IPAddressDeny": "any", "DevicePolicy": "closed",
                       "PrivateUsers": "yes", "SystemCallArchitectures": "native",
                       "SystemCallErrorNumber": "EPERM", "SyslogLevelPrefix": "yes",
                       "NoNewPrivileges": "yes", "CapabilityBoundingSet": ""}.items():
        assert one.get(key) == value, key
    # serial and USB CAN adapters: their character-device groups; not PrivateDevices (hides them)
    assert {d.split()[0] for d in s["DeviceAllow"]} == {"char-ttyACM", "char-ttyUSB", "char-usb_device", "char-pcan"}
    assert all(d.split()[1] == "rw" for d in s["DeviceAllow"])
    assert "PrivateDevices" not in s and "RestrictRealtime" not in s and "StandardError" not in s


def test_ordered_after_the_can_device_and_bound_to_it():
    u = directives(UNIT)["Unit"]
    dev = "sys-subsystem-net-devices-can0.device"
    assert u["BindsTo"] == [dev]
    after = " ".join(u["After"]).split()
    assert dev in after and "bowdend-can0.service" in after
    t = directives(TEMPLATE)["Unit"]
    assert t["BindsTo"] == ["sys-subsystem-net-devices-%i.device"]
    assert "sys-subsystem-net-devices-%i.device" in " ".join(t["After"]).split()
    assert t["Conflicts"] == ["bowdend.service"]             # one daemon, one /run/bowdend


@pytest.mark.skipif(shutil.which("systemd-escape") is None, reason="systemd-escape not installed")
def test_the_device_unit_names_are_the_ones_udev_gives():
    def escape(path: str) -> str:
        return subprocess.run(["systemd-escape", "--path", "--suffix=device", path], capture_output=True,
                              text=True, check=True).stdout.strip()
    assert escape("/sys/subsystem/net/devices/can0") == directives(UNIT)["Unit"]["BindsTo"][0]
    # the template's %i is the instance as the unit name spells it, so it escapes alike
    inst = subprocess.run(["systemd-escape", "--template=bowdend@.service", "can-a"], capture_output=True,
                          text=True, check=True).stdout.strip()
    i = inst[len("bowdend@"):-len(".service")]
    assert f"sys-subsystem-net-devices-{i}.device" == escape("/sys/subsystem/net/devices/can-a")


def test_the_template_is_the_unit_but_for_the_interface():
    main, tmpl = directives(UNIT), directives(TEMPLATE)
    assert main["Service"] == tmpl["Service"] and main["Install"] == tmpl["Install"]
    assert UNIT.read_text().split("\n[Service]\n")[1] == TEMPLATE.read_text().split("\n[Service]\n")[1]


# --- the system call filter --------------------------------------------------------------------

def _groups() -> dict[str, list[str]]:
    text = subprocess.run([ANALYZE, "syscall-filter", "--no-pager"], capture_output=True, text=True,
                          timeout=60).stdout
    groups: dict[str, list[str]] = {}
    current = None
    for line in text.splitlines():
        if line.startswith("@"):
            current = groups.setdefault(line.split()[0], [])
        elif current is not None and line.strip() and not line.strip().startswith("#"):
            current.append(line.split()[0])
    return groups


def expand(item: str, groups: dict[str, list[str]]) -> set[str]:
    if not item.startswith("@"):
        return {item.split(":")[0]}
    return set().union(*(expand(i, groups) for i in groups[item]))


def allowed(unit: Path = UNIT) -> set[str]:
    """The allow list systemd builds from the unit's SystemCallFilter= lines, in order: the
    first (an allow list) plus @default, then ``~`` lines remove and others add."""
    groups = _groups()
    allow: set[str] | None = None
    for value in directives(unit)["Service"]["SystemCallFilter"]:
        invert = value.startswith("~")
        names = set().union(*(expand(i, groups) for i in value.lstrip("~").split()))
        if allow is None:
            assert not invert, "the unit's filter is an allow list"
            allow = expand("@default", groups) | names
        elif invert:
            allow -= names
        else:
            allow |= names
    assert allow
    return allow


# what the daemon calls by name (bowdend/runtime/timing.py, bowdend/child.py,
# bowdend/service/control_socket.py; socketcan and the control socket)
NEEDED = {"sched_setscheduler", "sched_setattr", "sched_getattr", "sched_setaffinity", "sched_getaffinity",
          "mlockall", "munlockall", "prctl", "fchownat", "lchown", "socket", "bind", "listen", "accept4",
          "connect", "sendmsg", "sendto", "recvmsg", "recvfrom", "setsockopt", "ioctl", "epoll_create1",
          "epoll_wait", "pselect6", "clock_nanosleep", "clone3", "execve", "vfork", "wait4", "pipe2",
          "mbind", "getrandom", "kill", "unlinkat", "fsync"}
# what it never needs and the filter takes away (@privileged less @chown; the rest never was allowed)
NEVER = {"setuid", "setgroups", "setresuid", "capset", "chroot", "mount", "umount2", "reboot",
         "init_module", "ptrace", "bpf", "swapon", "settimeofday", "pivot_root", "kexec_load", "iopl"}


@needs_analyze
def test_the_filter_admits_what_the_daemon_calls_and_nothing_privileged():
    allow = allowed()
    assert NEEDED <= allow, sorted(NEEDED - allow)
    assert not NEVER & allow, sorted(NEVER & allow)
    assert allowed(TEMPLATE) == allow


@needs_analyze
@pytest.mark.skipif(shutil.which("strace") is None, reason="strace not installed")
def test_every_call_of_a_real_run_is_in_the_filter(tmp_path):
    """strace -f of `bowdend run` with real-time settings on, its log writer child included."""
    trace = tmp_path / "trace"
    p = subprocess.run(["strace", "-f", "-qq", "-o", str(trace), *BOWDEND, "run", "--duration", "2",
                        "--set", "loop.priority=50", "--set", "loop.lock_memory=true",
                        "--set", "safety.max_missed=1.0",       # strace slows the loop: not what is tested
                        "--log", str(tmp_path / "r.mcap")],
                       capture_output=True, text=True, timeout=180, cwd=tmp_path, stdin=subprocess.DEVNULL)
    assert p.returncode == 0, p.stderr[-2000:]
    called = _traced(trace)
    assert {"sched_setscheduler", "mlockall", "execve"} <= called
    missing = called - allowed()
    assert not missing, sorted(missing)


def _traced(trace: Path) -> set[str]:
    called = set()
    for line in trace.read_text().splitlines():
        m = re.match(r"\d+\s+([a-z_0-9]+)\(", line)
        if m:
            called.add(m.group(1))
    return called


@needs_analyze
@pytest.mark.skipif(shutil.which("strace") is None, reason="strace not installed")
def test_every_call_of_the_service_is_in_the_filter():
    """strace -f of `start --foreground` as the unit runs it (control socket with a group),
    while a client asks status, sets a key and stops it."""
    d = Path(tempfile.mkdtemp(prefix="bd-", dir="/tmp"))
    sock = d / "b.sock"
    group = grp.getgrgid(os.getgid()).gr_name
    tracer = subprocess.Popen(["strace", "-f", "-qq", "-o", str(d / "trace"), *BOWDEND, "start", "--foreground",
                               "--socket", str(sock), "--socket-group", group, "--log", str(d / "r.mcap"),
                               "--set", "loop.priority=50", "--set", "loop.lock_memory=true",
                               "--set", "safety.max_missed=1.0"],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, stdin=subprocess.DEVNULL, cwd=d)
    try:
        deadline = time.monotonic() + 60
        while True:
            s = subprocess.run([*BOWDEND, "status", "--json", "--socket", str(sock)], capture_output=True, text=True,
                               timeout=60, cwd=REPO)
            if s.returncode == 0 and json.loads(s.stdout)["status"].get("state") == "running":
                break
            assert tracer.poll() is None and time.monotonic() < deadline, s.stderr
            time.sleep(0.2)
        p = subprocess.run([*BOWDEND, "set", "--socket", str(sock), "reference.amplitude=0.1"], capture_output=True,
                           text=True, timeout=60, cwd=REPO)
        assert p.returncode == 0, p.stderr
        p = subprocess.run([*BOWDEND, "stop", "--socket", str(sock)], capture_output=True, text=True, timeout=60,
                           cwd=REPO)
        assert p.returncode == 0 and "drive idle       yes" in p.stdout, p.stdout + p.stderr
        assert tracer.wait(timeout=60) == 0
        called = _traced(d / "trace")
        assert {"accept4", "sched_setscheduler", "mlockall"} <= called and {"fchownat", "lchown"} & called, called
        missing = called - allowed()
        assert not missing, sorted(missing)
    finally:
        if tracer.poll() is None:       # a failed assertion: the daemon stopped, then its tracer
            subprocess.run([*BOWDEND, "stop", "--socket", str(sock)], capture_output=True, timeout=60, cwd=REPO)
            tracer.kill()
            tracer.wait(timeout=10)
        shutil.rmtree(d, ignore_errors=True)


def _filter_file(tmp: Path) -> Path:
    f = tmp / "allowed"
    f.write_text("\n".join(sorted(allowed())) + "\n")
    return f



def _under_filter(tmp: Path, *cmd: str, timeout: float = 180) -> subprocess.CompletedProcess:
    return subprocess.run([PYTHON, "-m", "tests.support.seccomp_exec", str(_filter_file(tmp)), *cmd],
                          capture_output=True, text=True, timeout=timeout, cwd=REPO, stdin=subprocess.DEVNULL)


def _libseccomp() -> bool:
    import ctypes.util
    return ctypes.util.find_library("seccomp") is not None


needs_seccomp = pytest.mark.skipif(not _libseccomp(), reason="libseccomp not installed")


@needs_analyze
@needs_seccomp
def test_the_filter_is_really_on_in_the_harness(tmp_path):
    """Negative control: setuid is @privileged; under the filter it fails even for root."""
    p = _under_filter(tmp_path, PYTHON, "-c", "import os\ntry:\n    os.setuid(os.getuid())\n"
                      "except PermissionError:\n    print('EPERM')\nelse:\n    print('allowed')")
    assert p.returncode == 0 and p.stdout.strip() == "EPERM", p.stdout + p.stderr


@needs_analyze
@needs_seccomp
def test_the_daemon_runs_under_the_units_filter_with_real_time_settings(tmp_path):
    p = _under_filter(tmp_path, *BOWDEND, "run", "--duration", "2", "--set", "loop.priority=50",
                      "--set", "loop.lock_memory=true", "--log", str(tmp_path / "r.mcap"))
    assert p.returncode == 0, p.stderr[-3000:]
    assert "drive idle       yes" in p.stdout
    assert "realtime_not_permitted" not in p.stderr or os.geteuid() != 0, p.stderr[-2000:]
    assert (tmp_path / "r.mcap").stat().st_size > 0


@needs_analyze
@needs_seccomp
def test_the_service_under_the_filter_hands_its_socket_to_the_group():
    """`start` (the detached daemon inherits the filter), `status`, `stop`: the chown of the
    control socket to --socket-group is the one @privileged call the unit gives back."""
    d = Path(tempfile.mkdtemp(prefix="bd-", dir="/tmp"))
    group = grp.getgrgid(os.getgid()).gr_name
    sock = d / "b.sock"
    try:
        p = _under_filter(d, *BOWDEND, "start", "--socket", str(sock), "--log", str(d / "run.mcap"),
                          "--socket-group", group, "--set", "loop.priority=50", "--set", "loop.lock_memory=true",
                          "--set", "safety.max_missed=1.0")
        assert p.returncode == 0, p.stderr[-3000:]
        st = os.stat(sock)
        assert st.st_gid == os.getgid() and (st.st_mode & 0o777) == 0o660
        deadline = time.monotonic() + 60
        while True:
            s = subprocess.run([*BOWDEND, "status", "--json", "--socket", str(sock)], capture_output=True,
                               text=True, timeout=60, cwd=REPO)
            status = json.loads(s.stdout)["status"] if s.returncode == 0 else {}
            if status.get("state") == "running":
                break
            assert time.monotonic() < deadline, s.stdout + s.stderr
            time.sleep(0.2)
        if os.geteuid() == 0:                   # SCHED_FIFO 50 and mlockall are permitted: none refused
            assert status["realtime_refused"] == [], status
        stop = subprocess.run([*BOWDEND, "stop", "--socket", str(sock)], capture_output=True, text=True,
                              timeout=60, cwd=REPO)
        assert stop.returncode == 0 and "drive idle       yes" in stop.stdout, stop.stdout + stop.stderr
    finally:
        pid = d / "b.pid"
        if pid.exists():
            try:
                os.kill(int(pid.read_text().split()[0]), 9)
            except (ValueError, OSError):
                pass
        shutil.rmtree(d, ignore_errors=True)
