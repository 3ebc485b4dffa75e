"""The lean core and its extras (#20): a command whose extra is not installed says which to
install, in one line, exit 2, no traceback; the core's commands run without any extra.

A missing package is simulated in the test, never by a switch in the product: in-process by
``sys.modules[name] = None`` (what Python itself does for a module it must not import), and for
whole commands by a ``sitecustomize`` on PYTHONPATH that does the same in every process the
command starts (the log writer's too)."""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

from bowdend import cli, extras
from bowdend.errors import UsageError

REPO = Path(__file__).resolve().parents[2]
DATA = REPO / "tests" / "data"
LOG = DATA / "replay-adaptive-1khz.mcap"
EXTRAS = ("scipy", "matplotlib", "foxglove", "rich", "pyarrow")


def block(monkeypatch: pytest.MonkeyPatch, top: str) -> None:
    """``top`` and every submodule already imported are gone for this test."""
    for name in [n for n in sys.modules if n == top or n.startswith(top + ".")]:
        monkeypatch.setitem(sys.modules, name, None)
    monkeypatch.setitem(sys.modules, top, None)


def line_of(capsys: pytest.CaptureFixture) -> str:
    err = capsys.readouterr().err
    assert "Traceback" not in err
    lines = [ln for ln in err.splitlines() if ln.startswith("bowdend:")]
    assert len(lines) == 1, err
    return lines[0]


# --- bowdend.extras -----------------------------------------------------------------------

def test_message_names_the_distribution_and_the_extra():
    assert extras.message("scipy.optimize", "analysis", "identify") == \
        "identify needs scipy: pip install 'bowdend[analysis]'"
    assert extras.message("foxglove", "live", "run --live") == "run --live needs foxglove-sdk: pip install 'bowdend[live]'"


def test_require_imports_or_raises_the_one_line(monkeypatch):
    assert extras.require("json", "x", "y") is sys.modules["json"]
    block(monkeypatch, "json")
    with pytest.raises(UsageError) as e:
        extras.require("json.decoder", "analysis", "a thing")
    assert str(e.value) == "a thing needs json: pip install 'bowdend[analysis]'"
    assert not extras.available("json") and not extras.available("json.decoder")
    with pytest.raises(UsageError, match="needs json"):
        extras.check("json", "analysis", "a thing")


def test_a_package_whose_own_dependency_is_missing_says_so(monkeypatch, tmp_path):
    (tmp_path / "fakepkg_k20").mkdir()
    (tmp_path / "fakepkg_k20" / "__init__.py").write_text("import missing_dep_k20\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    assert extras.available("fakepkg_k20")      # it is there: find_spec does not run it
    with pytest.raises(UsageError) as e:
        extras.require("fakepkg_k20", "analysis", "x")
    assert str(e.value) == ("x needs fakepkg_k20: pip install 'bowdend[analysis]' "
                            "(fakepkg_k20 is installed but its dependency missing_dep_k20 is missing)")


# --- each command that needs an extra, without it --------------------------------------------

def test_identify_without_scipy_before_any_sweep(monkeypatch, capsys, tmp_path):
    block(monkeypatch, "scipy")
    # --live would drive the rig: the missing scipy is said before, no log is made
    assert cli.main(["identify", "--live", "--duration", "1", "--log", str(tmp_path / "s.mcap")]) == 2
    assert line_of(capsys) == "bowdend: identify needs scipy: pip install 'bowdend[analysis]'"
    assert not list(tmp_path.iterdir())
    assert cli.main(["identify", str(LOG)]) == 2
    assert line_of(capsys) == "bowdend: identify needs scipy: pip install 'bowdend[analysis]'"


def test_hysteresis_fit_without_scipy(monkeypatch):
    import numpy as np

    from bowdend.control.hysteresis import identify_hysteresis
    block(monkeypatch, "scipy")
    x = np.sin(np.linspace(0, 20, 2000))
    with pytest.raises(UsageError, match=r"^the hysteresis fit \(identify --model hysteresis\) needs scipy: "
                                         r"pip install 'bowdend\[analysis\]'$"):
        identify_hysteresis(x, x, 1e-3)


def test_replay_plot_without_matplotlib(monkeypatch, capsys, tmp_path):
    block(monkeypatch, "matplotlib")
    out = tmp_path / "f.png"
    assert cli.main(["replay", str(LOG), "--plot", str(out)]) == 2
    assert line_of(capsys) == "bowdend: replay --plot needs matplotlib: pip install 'bowdend[analysis]'"
    assert not out.exists()
    from bowdend.analysis import plots
    with pytest.raises(UsageError, match="replay --plot needs matplotlib"):
        plots.check()


def test_replay_whatif_fit_without_scipy(monkeypatch, capsys):
    block(monkeypatch, "scipy")
    assert cli.main(["replay", str(LOG), "--set", "controller.gamma=0.2"]) == 2
    assert line_of(capsys) == ("bowdend: fitting the plant (identify, replay --set/--plant fit) needs scipy: "
                               "pip install 'bowdend[analysis]'")


def test_live_view_without_the_foxglove_sdk_before_any_can_traffic(monkeypatch, capsys, tmp_path):
    block(monkeypatch, "foxglove")
    log = tmp_path / "run.mcap"
    assert cli.main(["run", "--live", "--duration", "0.5", "--log", str(log)]) == 2
    assert line_of(capsys) == ("bowdend: the live view (run --live, live.enabled, live.accept_setpoints) needs "
                               "foxglove-sdk: pip install 'bowdend[live]'")
    assert not log.exists()


def test_live_server_process_without_the_sdk_says_so_on_its_first_line(monkeypatch):
    import io

    from bowdend.live import server
    block(monkeypatch, "foxglove")
    out = io.StringIO()
    assert server.serve("127.0.0.1", 0, "b", 8, io.BytesIO(), out) == 2
    assert out.getvalue() == "error its server process needs foxglove-sdk: pip install 'bowdend[live]'\n"


def test_status_watch_without_rich(monkeypatch, capsys, tmp_path):
    block(monkeypatch, "rich")
    assert cli.main(["status", "--watch", "--socket", str(tmp_path / "none.sock")]) == 2
    assert line_of(capsys) == "bowdend: status --watch needs rich: pip install 'bowdend[watch]'"


# --- the core, with no extra at all, in processes of its own -----------------------------------

SITE = f"import sys\nfor _m in {EXTRAS!r}:\n    sys.modules[_m] = None\n"
RT = ("--set", "loop.priority=null", "--set", "safety.feedback_timeout=0.5", "--set", "safety.max_missed=1.0")


@pytest.fixture(scope="module")
def core():
    """Run ``python -m bowdend ARGS`` with every extra missing (in it and its children)."""
    d = Path(tempfile.mkdtemp(prefix="bd-core-", dir="/tmp"))     # short: a unix socket lives here
    (d / "site").mkdir()
    (d / "site" / "sitecustomize.py").write_text(SITE)
    env = {**os.environ, "PYTHONPATH": str(d / "site")}

    def run(*args: str, timeout: float = 90) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-m", "bowdend", *args], capture_output=True, text=True,
                              timeout=timeout, env=env, cwd=d, stdin=subprocess.DEVNULL)
    run.dir = d
    yield run
    subprocess.run([sys.executable, "-m", "bowdend", "stop", "--socket", str(d / "b.sock")], capture_output=True,
                   env=env, timeout=30)
    import shutil
    shutil.rmtree(d, ignore_errors=True)


def test_the_block_holds(core):
    p = subprocess.run([sys.executable, "-c", "import scipy"], capture_output=True, text=True,
                       env={**os.environ, "PYTHONPATH": str(core.dir / "site")})
    assert p.returncode == 1 and "ModuleNotFoundError" in p.stderr


def test_core_check_config_run_replay_with_a_trajectory_file(core):
    d = core.dir
    (d / "gait.csv").write_text((DATA / "gait.csv").read_text())
    (d / "rig.yaml").write_text((REPO / "config" / "default.yaml").read_text())     # the simulated rig
    ref = ("--set", "reference={kind: file, path: gait.csv, repeat: true}")
    p = core("check-config", "rig.yaml", *ref)
    assert p.returncode == 0 and "reference file gait.csv" in p.stdout, p.stderr
    p = core("run", "-c", "rig.yaml", *ref, "--duration", "1.5", "--log", "run.mcap", *RT)
    assert p.returncode == 0, p.stderr[-3000:]
    p = core("replay", "run.mcap", "--verify", "--csv", "run.csv")
    assert p.returncode == 0 and "Traceback" not in p.stderr, p.stdout + p.stderr[-3000:]
    assert (d / "run.csv").stat().st_size > 1000
    p = core("replay", "run.mcap", "--json")
    assert p.returncode == 0, p.stderr[-2000:]
    p = core("identify", "run.mcap")        # the one thing here that needs an extra
    assert p.returncode == 2 and p.stderr == "bowdend: identify needs scipy: pip install 'bowdend[analysis]'\n"


def test_core_sim_and_the_service(core):
    p = core("sim", "--duration", "0.3")
    assert p.returncode == 0, p.stderr[-2000:]
    sock = str(core.dir / "b.sock")
    p = core("start", "--socket", sock, "--no-log", "--duration", "30", *RT)
    assert p.returncode == 0, p.stderr[-3000:]
    p = core("status", "--socket", sock)
    assert p.returncode == 0 and "running" in p.stdout, p.stdout + p.stderr
    p = core("status", "--watch", "--socket", sock, "--count", "1")
    assert p.returncode == 2 and "status --watch needs rich: pip install 'bowdend[watch]'" in p.stderr
    p = core("stop", "--socket", sock)
    assert p.returncode == 0, p.stdout + p.stderr
