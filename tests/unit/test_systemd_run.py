"""The daemon run by systemd under the shipped unit: a systemd of its own (PID 1 of new PID and
mount namespaces, `container=` set, so it touches no host device or service) loads
systemd/bowdend.service, starts it (Type=notify: READY=1 once tracking), and the running
process is inspected: its seccomp filter, capabilities, user namespace, /proc view, read-only
root, real-time policy; an ExecStartPost probe in the same sandbox tries what the unit forbids.
journald runs too, so `journalctl -p err` is asked for real.

Changed for this machine, in a drop-in (never in the unit's [Service] lines, which are the
shipped ones byte for byte): ExecStart runs this checkout's interpreter (bind-mounted at
/opt/py: it lives under /root, which ProtectHome= hides) on the embedded default config (the
simulated rig on a virtual bus), and DefaultDependencies=no (nothing of the host's boot). The
BindsTo=/After= of can0's device unit are left out of the copy: no udev, no can0 here
(test_systemd_unit.py checks those lines and their names). Skipped unless root on a machine
whose PID 1 is not systemd (a nested manager must not share a cgroup tree with the host's)."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import sysconfig
import textwrap
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
UNIT = REPO / "systemd" / "bowdend.service"
SYSTEMD = Path("/lib/systemd/systemd")


def _can_run() -> str | None:
    if os.geteuid() != 0:
        return "needs root"
    if not SYSTEMD.exists() or shutil.which("unshare") is None or shutil.which("nsenter") is None:
        return "needs systemd, unshare and nsenter"
    if Path("/run/systemd/system").exists():
        return "the host runs systemd: a nested manager would share its cgroup tree"
    if "cgroup2" not in Path("/proc/filesystems").read_text():
        return "no cgroup2"
    probe = subprocess.run(["unshare", "--pid", "--mount", "--fork", "sh", "-c",
                            "mount -t tmpfs tmpfs /mnt && mount -t cgroup2 cgroup2 /mnt"],
                           capture_output=True, timeout=30)
    if probe.returncode != 0:          # a container without CAP_SYS_ADMIN, a seccomp'd runner
        return f"cannot make PID/mount namespaces with cgroup2 here: {probe.stderr.decode().strip()}"
    return None


_WHY_NOT = _can_run()
pytestmark = pytest.mark.skipif(_WHY_NOT is not None, reason=str(_WHY_NOT))

PROBE = r'''
import errno, json, os, socket, sys
out = {}
def attempt(name, fn):
    try:
        fn()
        out[name] = "ok"
    except OSError as exc:
        out[name] = errno.errorcode.get(exc.errno, str(exc.errno))
attempt("af_inet", lambda: socket.socket(socket.AF_INET, socket.SOCK_DGRAM).close())
attempt("af_can", lambda: socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close())
attempt("af_packet", lambda: socket.socket(socket.AF_PACKET, socket.SOCK_RAW).close())
attempt("dev_null", lambda: open("/dev/null", "rb").close())
attempt("dev_fuse_node", lambda: open("/run/o-dev/fuse", "rb").close())
attempt("write_usr", lambda: open("/usr/bowdend-probe", "w").close())
attempt("write_state", lambda: open("/var/lib/bowdend/probe-w", "w").close())
attempt("setuid", lambda: os.setuid(os.getuid()))
attempt("fifo", lambda: os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(20)))
attempt("mlockall", lambda: None)
out["proc_pids"] = sorted(int(p) for p in os.listdir("/proc") if p.isdigit())
out["proc_sys"] = os.path.exists("/proc/sys/kernel")
out["uid"], out["gid"] = os.getuid(), os.getgid()
out["uid_map"] = open("/proc/self/uid_map").read().split()
json.dump(out, open("/var/lib/bowdend/probe.json", "w"))
'''


class Machine:
    """A systemd in namespaces of its own; ``run`` executes a command inside them."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self.proc: subprocess.Popen | None = None
        self.pid = 0

    def boot(self) -> None:
        r = self.root
        units = r / "units"
        (units / "bowdend.service.d").mkdir(parents=True)
        (units / "bowdend-fault.service.d").mkdir(parents=True)
        (units / "o-test.target").write_text("[Unit]\nDescription=bowdend test\nDefaultDependencies=no\n"
                                             "Wants=systemd-journald.socket\n")
        unit = "\n".join(ln for ln in UNIT.read_text().splitlines() if "sys-subsystem-net-devices" not in ln)
        (units / "bowdend.service").write_text(unit + "\n")
        (units / "bowdend-fault.service").write_text(unit + "\n")
        # the shipped unit whole, device lines included: can0 never appears here (no udev)
        (units / "bowdend-nodev.service").write_text(UNIT.read_text())
        (units / "bowdend-nodev.service.d").mkdir()
        (units / "sys-subsystem-net-devices-can0.device.d").mkdir()
        (units / "sys-subsystem-net-devices-can0.device.d" / "timeout.conf").write_text("[Unit]\nJobTimeoutSec=3s\n")
        py = "/opt/venv/bin/python"
        site = sysconfig.get_paths()["purelib"]
        # The checkout and its venv, seen by the service at their own paths: a checkout under /tmp
        # (CI's clean clone) is hidden by the unit's PrivateTmp=yes otherwise. Read-only, as the
        # unit's ProtectSystem=strict leaves any installed bowdend.
        common = ("[Unit]\nDefaultDependencies=no\n[Service]\nEnvironment=LD_LIBRARY_PATH=/opt/py/lib\n"
                  f"BindReadOnlyPaths=-{REPO} -{site}\nExecStart=\n")
        (units / "bowdend.service.d" / "test.conf").write_text(
            common + f"ExecStart={py} -m bowdend.cli start --foreground --socket-group bowdend "
            "--set loop.priority=50 --set loop.lock_memory=true --set safety.max_missed=1.0\n"
            f"ExecStartPost={py} /opt/probe.py\n")
        (units / "bowdend-fault.service.d" / "test.conf").write_text(
            common + f"ExecStart={py} -m bowdend.cli start --foreground --socket-group bowdend "
            "--set sim.enabled=false --set safety.startup_timeout=0.5\n")
        shutil.copy(units / "bowdend.service.d" / "test.conf", units / "bowdend-nodev.service.d" / "test.conf")
        (r / "probe.py").write_text(PROBE)
        control = ("import os, socket; open('/run/o-dev/fuse', 'rb').close(); "
                   "socket.socket(socket.AF_INET, socket.SOCK_DGRAM).close(); os.setuid(os.getuid()); "
                   "open('/var/lib/o-control/result', 'w').write('ok')")
        (units / "o-control.service").write_text(
            "[Unit]\nDefaultDependencies=no\n[Service]\nType=oneshot\nUser=bowdend\nStateDirectory=o-control\n"
            f"Environment=LD_LIBRARY_PATH=/opt/py/lib\nExecStart={py} -c \"{control}\"\n")
        passwd = Path("/etc/passwd").read_text() + "bowdend:x:64990:64990::/var/lib/bowdend:/usr/sbin/nologin\n"
        group = Path("/etc/group").read_text() + "bowdend:x:64990:\n"
        (r / "passwd").write_text(passwd)
        (r / "group").write_text(group)
        ver = f"python{sys.version_info.major}.{sys.version_info.minor}"
        script = textwrap.dedent(f"""\
            set -e
            mount -t proc proc /proc
            mount -t tmpfs tmpfs /run
            mount -t tmpfs tmpfs /sys/fs/cgroup
            mount -t cgroup2 cgroup2 /sys/fs/cgroup
            mount -t tmpfs tmpfs /var/log
            mount -t tmpfs tmpfs /var/lib
            mount -t tmpfs tmpfs /opt
            mount --bind {r}/passwd /etc/passwd
            mount --bind {r}/group /etc/group
            mkdir -p /opt/py /run/systemd/system /var/lib/systemd /run/o-dev
            mknod -m 0666 /run/o-dev/fuse c 10 229
            mount --bind {sys.base_prefix} /opt/py
            cp {r}/probe.py /opt/probe.py
            LD_LIBRARY_PATH=/opt/py/lib /opt/py/bin/{ver} -m venv --without-pip /opt/venv
            echo "import site; site.addsitedir('{site}')" > /opt/venv/lib/{ver}/site-packages/zz_checkout.pth
            cp -r {units}/. /run/systemd/system/
            export container=bowdend-test
            exec {SYSTEMD} --system --unit=o-test.target --log-target=console
            """)
        (r / "boot.sh").write_text(script)
        self.proc = subprocess.Popen(["unshare", "--pid", "--mount", "--fork", "--kill-child", "bash", str(r / "boot.sh")],
                                     stdout=open(r / "boot.log", "w"), stderr=subprocess.STDOUT,
                                     stdin=subprocess.DEVNULL)
        deadline = time.monotonic() + 60
        while True:
            kids = Path(f"/proc/{self.proc.pid}/task/{self.proc.pid}/children")
            pids = kids.read_text().split() if kids.exists() else []
            if pids and Path(f"/proc/{pids[0]}/exe").resolve().name == "systemd":
                self.pid = int(pids[0])
                state = self.run("systemctl", "is-system-running", check=False).stdout.strip()
                if state in ("running", "degraded"):
                    return
            assert self.proc.poll() is None and time.monotonic() < deadline, (r / "boot.log").read_text()
            time.sleep(0.2)

    def run(self, *cmd: str, check: bool = True, timeout: float = 120) -> subprocess.CompletedProcess:
        p = subprocess.run(["nsenter", "-t", str(self.pid), "-m", "-p", *cmd], capture_output=True, text=True,
                           timeout=timeout)
        assert not check or p.returncode == 0, (cmd, p.stdout, p.stderr)
        return p

    def shutdown(self) -> None:
        if self.proc is None:
            return
        if self.pid:
            self.run("systemctl", "poweroff", check=False, timeout=30)
        try:
            self.proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            if self.pid:
                os.kill(self.pid, signal.SIGKILL)
            self.proc.kill()
            self.proc.wait(timeout=10)
        # the cgroup directories the manager leaves in the (host-wide) cgroup2 tree once it is
        # gone, init.scope at least; a directory still in use is not removed (rmdir refuses)
        subprocess.run(["unshare", "--mount", "sh", "-c", "mount -t cgroup2 none /mnt && find /mnt -mindepth 1 "
                        "-depth -type d -exec rmdir {} + 2>/dev/null; umount /mnt"], timeout=30, check=False)


@pytest.fixture(scope="module")
def machine(tmp_path_factory):
    m = Machine(tmp_path_factory.mktemp("sd"))
    try:
        m.boot()
        yield m
    finally:
        m.shutdown()


def _status(m: Machine) -> dict:
    p = m.run(sys.executable, "-m", "bowdend.cli", "status", "--json", "--socket", "/run/bowdend/bowdend.sock",
              check=False)
    return json.loads(p.stdout)["status"] if p.returncode == 0 else {}


def _limits(m: Machine, pid: int) -> dict[str, str]:
    """soft limit by name ("Max realtime priority": "90")."""
    lines = m.run("cat", f"/proc/{pid}/limits").stdout.splitlines()[1:]
    return {ln[:26].strip(): ln[26:].split()[0] for ln in lines}


def _raisable() -> bool:
    """Whether the manager can raise LimitRTPRIO=/LimitMEMLOCK= beyond its own hard limits:
    root with CAP_SYS_RESOURCE (a rig's systemd). Some sandboxes take it away even from root."""
    caps = dict(ln.split(":", 1) for ln in Path("/proc/self/status").read_text().splitlines())
    return bool(int(caps["CapEff"], 16) >> 24 & 1)


def test_the_unit_starts_the_daemon_tracking_with_its_real_time_settings(machine):
    machine.run("systemctl", "start", "bowdend.service", timeout=90)      # returns at READY=1
    assert machine.run("systemctl", "is-active", "bowdend.service").stdout.strip() == "active"
    st = _status(machine)
    assert st.get("state") == "running", st
    limits = _limits(machine, _main_pid(machine))
    if _raisable():
        assert limits["Max realtime priority"] == "90" and limits["Max locked memory"] == "unlimited", limits
        assert st["realtime_refused"] == [], st
    else:       # the limits stay at the manager's: SCHED_FIFO 50 and mlockall refused, reported, loop runs
        assert {r.split(":")[0].split()[0] for r in st["realtime_refused"]} == {"SCHED_FIFO", "mlockall"}, st
    sock = machine.run("stat", "-c", "%G %a", "/run/bowdend/bowdend.sock").stdout.split()
    assert sock == ["bowdend", "660"]


def _main_pid(m: Machine) -> int:
    return int(m.run("systemctl", "show", "-p", "MainPID", "--value", "bowdend.service").stdout)


def test_the_running_daemon_is_confined_as_the_unit_says(machine):
    pid = _main_pid(machine)
    assert pid > 0
    status = dict(ln.split(":", 1) for ln in machine.run("cat", f"/proc/{pid}/status").stdout.splitlines())
    assert status["Seccomp"].strip() == "2" and status["NoNewPrivs"].strip() == "1"   # SystemCallFilter, NoNewPrivileges
    assert int(status["CapEff"], 16) == 0 and int(status["CapBnd"], 16) == 0          # CapabilityBoundingSet=
    assert status["Uid"].split()[0] == "64990" and status["Gid"].split()[0] == "64990"  # User=, Group=
    uid_map = machine.run("cat", f"/proc/{pid}/uid_map").stdout.split()
    assert uid_map and uid_map != ["0", "0", "4294967295"], uid_map                     # PrivateUsers=
    mounts = machine.run("cat", f"/proc/{pid}/mountinfo").stdout.splitlines()
    proc = [ln for ln in mounts if " /proc " in ln and "proc" in ln.split(" - ")[1]]
    assert proc and "hidepid=invisible" in proc[-1] and "subset=pid" in proc[-1], proc   # ProtectProc, ProcSubset
    root = [ln for ln in mounts if ln.split()[4] == "/"]
    assert root and " ro" in " " + root[-1].split()[5].replace(",", " "), root           # ProtectSystem=strict
    state = [ln for ln in mounts if ln.split()[4] == "/var/lib/bowdend"]
    assert state and "rw" in state[-1].split()[5].split(","), state                     # StateDirectory/ReadWritePaths
    sched = machine.run(sys.executable, "-c", f"import os; print(os.sched_getscheduler({pid}))").stdout.strip()
    assert int(sched) == os.SCHED_FIFO                                                 # CPUSchedulingPolicy=fifo


def _af_can_here() -> str:
    import socket
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
        return "ok"
    except OSError as exc:             # a kernel without SocketCAN (this CI's)
        import errno
        return errno.errorcode[exc.errno]


def test_a_process_in_the_units_sandbox_is_refused_what_the_unit_forbids(machine):
    probe = json.loads(machine.run("cat", "/var/lib/bowdend/probe.json").stdout)
    assert probe["af_inet"] == "EAFNOSUPPORT" and probe["af_packet"] == "EAFNOSUPPORT"   # RestrictAddressFamilies
    assert probe["af_can"] == _af_can_here()                  # allowed: what the kernel gives outside
    # DevicePolicy=closed: /dev/null yes; a node of a device outside the list (FUSE, 10:229,
    # whose open needs no privilege, made 0666 at a path no other directive covers) is refused
    # by the device cgroup
    assert probe["dev_null"] == "ok" and probe["dev_fuse_node"] == "EPERM"
    assert probe["write_usr"] == "EROFS" and probe["write_state"] == "ok"
    assert probe["setuid"] == "EPERM"                                                    # ~@privileged, EPERM
    # LimitRTPRIO + @resources: sched_setscheduler passes the filter; without raisable limits
    # the kernel's rlimit check refuses it (EPERM) - not the filter, which the negative
    # control in test_systemd_unit.py tells apart
    assert probe["fifo"] == ("ok" if _raisable() else "EPERM")
    assert probe["proc_sys"] is False                                                    # ProcSubset=pid
    assert len(probe["proc_pids"]) <= 3, probe["proc_pids"]    # ProtectProc=invisible: its own (and the daemon's)
    assert probe["uid"] == 64990


def test_the_same_calls_without_the_unit_succeed(machine):
    """Control: the probe's refusals come from the unit. A service as the same user with none
    of the directives opens the node, makes an AF_INET socket and calls setuid."""
    machine.run("systemctl", "start", "o-control.service", timeout=60)
    assert machine.run("cat", "/var/lib/o-control/result").stdout.strip() == "ok"


def test_stop_is_the_safe_stop_and_its_events_are_in_the_journal_at_their_priority(machine):
    machine.run("systemctl", "stop", "bowdend.service", timeout=60)
    assert machine.run("systemctl", "is-active", "bowdend.service", check=False).stdout.strip() == "inactive"
    j = machine.run("journalctl", "-u", "bowdend.service", "-o", "json", "--no-pager").stdout.splitlines()
    entries = [json.loads(e) for e in j]
    ours = [(int(e["PRIORITY"]), json.loads(e["MESSAGE"])) for e in entries
            if e.get("SYSLOG_IDENTIFIER") == "bowdend" and str(e.get("MESSAGE", "")).startswith("{")]
    assert ours, j[-20:]
    prio = {"info": 6, "warning": 4, "error": 3, "critical": 2}
    assert all(p == prio[m["level"]] for p, m in ours), ours            # the <N> prefix read, and stripped
    end = [m for _, m in ours if m["event"] == "loop_end"]
    assert end and end[-1]["drive_idle"] is True
    logs = machine.run("sh", "-c", "ls /var/lib/bowdend/logs/*.mcap").stdout.split()
    assert logs


def test_without_the_can_device_the_service_is_not_started(machine):
    """BindsTo=/After= can0's device unit: while can0 does not exist the start waits for it
    and fails as a dependency (here after the device job's 3 s timeout); bowdend never ran."""
    p = machine.run("systemctl", "start", "bowdend-nodev.service", check=False, timeout=60)
    assert p.returncode != 0
    result = machine.run("systemctl", "show", "-p", "Result,ExecMainPID", "bowdend-nodev.service").stdout.split()
    assert "ExecMainPID=0" in result, result
    dev = machine.run("systemctl", "show", "-p", "ActiveState", "sys-subsystem-net-devices-can0.device").stdout
    assert dev.strip() == "ActiveState=inactive"
    j = machine.run("journalctl", "-u", "bowdend-nodev.service", "-o", "json", "--no-pager").stdout.splitlines()
    assert not [e for e in j if json.loads(e).get("SYSLOG_IDENTIFIER") == "bowdend"]


def test_journalctl_p_err_lists_the_fault_of_a_failing_service(machine):
    machine.run("systemctl", "start", "bowdend-fault.service", check=False, timeout=90)
    err = machine.run("journalctl", "-u", "bowdend-fault.service", "-p", "err", "-o", "json", "--no-pager")
    found = [json.loads(json.loads(e)["MESSAGE"]) for e in err.stdout.splitlines()
             if json.loads(e).get("SYSLOG_IDENTIFIER") == "bowdend"]
    assert any(m.get("event") == "fault" and "no feedback" in m.get("reason", "") for m in found), err.stdout[-3000:]
    assert all(m["level"] in ("error", "critical") for m in found)
    everything = machine.run("journalctl", "-u", "bowdend-fault.service", "-o", "json", "--no-pager").stdout
    assert len(everything.splitlines()) > len(err.stdout.splitlines())    # info events stay out of -p err
