"""The wheel holds every package: pyproject's explicit list against the tree (a subpackage
left out of the list is left out of `pip install .`, and the installed bowdend cannot run)."""

from __future__ import annotations

from pathlib import Path

import pytest

tomllib = pytest.importorskip("tomllib")       # Python 3.11+
REPO = Path(__file__).resolve().parents[2]


def test_every_package_of_the_tree_is_in_pyproject():
    tool = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]
    dirs = tool["package-dir"]
    listed = set(tool["packages"])
    found = set()
    for name, folder in dirs.items():
        root = REPO / folder
        for init in root.rglob("__init__.py"):
            rel = init.parent.relative_to(root)
            found.add(".".join([name, *rel.parts]) if rel.parts else name)
    assert found - listed == set(), f"packages missing from pyproject.toml: {sorted(found - listed)}"
    assert listed - found == set(), f"pyproject.toml lists packages that do not exist: {sorted(listed - found)}"


# --- the wheel: package data, and the shipped examples valid from an installed copy (#20) -------

import os  # noqa: E402
import shutil  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import zipfile  # noqa: E402

SHIPPED = {"config": "bowdend/configs", "systemd": "bowdend/systemd"}    # folder -> where it lands in the wheel


@pytest.fixture(scope="module")
def wheel(tmp_path_factory):
    """The wheel pip builds from a copy of the sources (so no build/ is left in the checkout)."""
    root = tmp_path_factory.mktemp("wheel")
    src = root / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(REPO / name, src / name)
    for folder in ("bowdend", "drivers", "config", "systemd"):
        shutil.copytree(REPO / folder, src / folder, ignore=shutil.ignore_patterns("__pycache__"))
    p = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
                        "-w", str(root / "dist"), str(src)], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stdout + p.stderr
    (whl,) = (root / "dist").glob("bowdend-*.whl")
    return whl


@pytest.fixture(scope="module")
def installed(wheel, tmp_path_factory):
    """The wheel unpacked as pip installs a pure-Python wheel, and a runner for `python -m
    bowdend` that imports that copy (not the checkout, not the editable install)."""
    target = tmp_path_factory.mktemp("site")
    with zipfile.ZipFile(wheel) as z:
        z.extractall(target)
    work = tmp_path_factory.mktemp("cwd")
    env = {**os.environ, "PYTHONPATH": str(target)}

    def run(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-m", "bowdend", *args], capture_output=True, text=True, env=env,
                              cwd=work, timeout=120, stdin=subprocess.DEVNULL)
    p = subprocess.run([sys.executable, "-c", "import bowdend; print(bowdend.__file__)"], capture_output=True,
                       text=True, env=env, cwd=work)
    assert p.stdout.strip() == str(target / "bowdend" / "__init__.py"), p.stdout + p.stderr
    run.target = target
    return run


def test_the_wheel_ships_every_config_layout_unit_and_drop_in(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    assert "bowdend/__main__.py" in names and "bowdend/service/install.py" in names
    for folder, dest in SHIPPED.items():
        files = [p for p in (REPO / folder).rglob("*") if p.is_file() and "__pycache__" not in p.parts]
        assert files
        missing = [str(p.relative_to(REPO)) for p in files if f"{dest}/{p.relative_to(REPO / folder).as_posix()}"
                   not in names]
        assert not missing, f"not in the wheel (add a package-data pattern in pyproject.toml): {missing}"


def test_rig_dbc_ships_the_very_dbc_the_tests_use():
    assert (REPO / "config" / "bowden_rig.dbc").read_bytes() == (REPO / "tests" / "data" / "bowden_rig.dbc").read_bytes()


def test_every_shipped_example_checks_from_an_installed_copy(installed):
    configs = sorted((installed.target / "bowdend" / "configs").glob("*.yaml"))
    assert {p.name for p in configs} == {p.name for p in (REPO / "config").glob("*.yaml")}
    for cfg in configs:
        p = installed("check-config", str(cfg))
        assert p.returncode == 0 and ": ok (" in p.stdout, f"{cfg.name}: {p.stdout}{p.stderr}"


def test_install_service_from_an_installed_copy(installed, tmp_path):
    p = installed("install-service", "--prefix", str(tmp_path), "--drop-in", "live", "--networkd",
                  "--config", "rig-dbc")
    assert p.returncode == 0, p.stderr
    units = tmp_path / "etc" / "systemd"
    for rel in ("bowdend.service", "bowdend-can0.service"):
        assert (units / "system" / rel).read_bytes() == (REPO / "systemd" / rel).read_bytes()
    assert (units / "network" / "80-can0.network").read_bytes() == (REPO / "systemd" / "80-can0.network").read_bytes()
    assert (units / "system" / "bowdend.service.d" / "live.conf").read_bytes() == \
        (REPO / "systemd" / "drop-ins" / "live.conf").read_bytes()
    # bowdend here is not on systemd's PATH: the unit's ExecStart is pointed at this environment's
    script = Path(sys.executable).parent / "bowdend"
    command = str(script) if script.is_file() else f"{sys.executable} -m bowdend"
    exec_conf = (units / "system" / "bowdend.service.d" / "10-exec.conf").read_text()
    assert f"\nExecStart=\nExecStart={command} start" in exec_conf
    assert exec_conf.rstrip().endswith("start --foreground -c /etc/bowdend/rig.yaml --socket-group bowdend")
    share = tmp_path / "usr" / "local" / "share" / "bowdend"
    assert (share / "foxglove-layout.json").read_bytes() == (REPO / "config" / "foxglove-layout.json").read_bytes()
    # the config written from the example, with the DBC it refers to beside it: valid as it is
    p = installed("check-config", str(tmp_path / "etc" / "bowdend" / "rig.yaml"))
    assert p.returncode == 0 and "motor dbc" in p.stdout, p.stderr
    for example in sorted((share / "examples").glob("*.yaml")):
        assert installed("check-config", str(example)).returncode == 0, example.name
    # again: every file is unchanged; an edited unit is refused (nothing written) unless --force
    p = installed("install-service", "--prefix", str(tmp_path))
    assert p.returncode == 0 and "installed" not in p.stdout and "unchanged" in p.stdout
    unit = units / "system" / "bowdend.service"
    unit.write_text(unit.read_text() + "# edited\n")
    (tmp_path / "etc" / "bowdend" / "rig.yaml").write_text("loop: {rate_hz: 500}\n")
    p = installed("install-service", "--prefix", str(tmp_path), "--config", "rig-odrive")
    assert p.returncode == 2 and p.stderr.startswith("bowdend: 1 installed file differs") and "Traceback" not in p.stderr
    p = installed("install-service", "--prefix", str(tmp_path), "--config", "rig-odrive", "--force")
    assert p.returncode == 0 and f"replaced {unit}" in p.stdout
    assert unit.read_bytes() == (REPO / "systemd" / "bowdend.service").read_bytes()
    assert (tmp_path / "etc" / "bowdend" / "rig.yaml").read_text() == "loop: {rate_hz: 500}\n"    # never replaced


def test_install_service_dry_run_and_bad_names(installed, tmp_path):
    p = installed("install-service", "--prefix", str(tmp_path), "--dry-run")
    assert p.returncode == 0 and "would be installed" in p.stdout and not list(tmp_path.iterdir())
    p = installed("install-service", "--prefix", str(tmp_path), "--drop-in", "nope")
    assert p.returncode == 2 and p.stderr == "bowdend: --drop-in nope: not a shipped drop-in (there are: live, udp)\n"
    p = installed("install-service", "--prefix", str(tmp_path), "--config", "nope")
    assert p.returncode == 2 and "not a shipped example" in p.stderr and not list(tmp_path.iterdir())
