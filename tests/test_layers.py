"""The layer contract (pyproject.toml [tool.importlinter], docs/index.md): the flight stack
never imports the simulator; the numerical cores know nothing of MAVLink or asyncio."""

from __future__ import annotations

import json

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LINT = Path(sys.executable).with_name("lint-imports")

pytestmark = pytest.mark.skipif(not LINT.exists(), reason="import-linter is not installed (pip install -e '.[dev]')")


def _lint(root: Path) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(root))
    return subprocess.run([str(LINT), "--config", str(root / "pyproject.toml"), "--no-cache"], cwd=root, env=env,
                          capture_output=True, text=True, timeout=120)


def _copy(tmp_path: Path) -> Path:
    for pkg in ("companion", "sim_bridge"):
        shutil.copytree(ROOT / pkg, tmp_path / pkg, ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(ROOT / "pyproject.toml", tmp_path / "pyproject.toml")
    return tmp_path


def test_the_shipped_tree_keeps_the_layer_contract():
    r = _lint(ROOT)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-2000:]
    assert "BROKEN" not in r.stdout


@pytest.mark.parametrize("module, bad_import, contract", [
    ("companion/control/gains.py", "import sim_bridge.dynamics", "does not import the simulator"),
    ("companion/app/fly.py", "from sim_bridge import scenario", "does not import the simulator"),
    ("companion/estimation/observer.py", "import companion.link", "numerical cores are pure"),
    ("companion/control/ndi_ftsmc.py", "import asyncio", "numerical cores are pure"),
])
def test_a_wrong_way_import_breaks_the_build(tmp_path, module, bad_import, contract):
    root = _copy(tmp_path)
    f = root / module
    f.write_text(f.read_text() + f"\n{bad_import}  # injected by the test\n")
    r = _lint(root)
    assert r.returncode != 0, r.stdout[-3000:]
    broken = [line for line in r.stdout.splitlines() if line.rstrip().endswith("BROKEN")]
    assert any(contract in line for line in broken), r.stdout[-3000:]


def _alone_env(**extra) -> dict:
    """The environment without anything that would put this checkout on the path."""
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    env.update(extra)
    return env


def _site_packages(python: Path) -> Path:
    out = subprocess.run([str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                         capture_output=True, text=True, check=True)
    return Path(out.stdout.strip())


@pytest.fixture(scope="module")
def flightstack_alone(tmp_path_factory):
    """A fresh venv holding the flight stack alone (FLIGHTSTACK_ONLY=1 pip install), its
    third-party dependencies borrowed from this environment (a plain path entry, so this
    environment's editable install of the project is not seen)."""
    tmp = tmp_path_factory.mktemp("alone")
    src = tmp / "src"
    src.mkdir()
    for pkg in ("companion", "sim_bridge"):
        shutil.copytree(ROOT / pkg, src / pkg, ignore=shutil.ignore_patterns("__pycache__"))
    for f in ("pyproject.toml", "setup.py"):
        shutil.copy(ROOT / f, src / f)
    venv = tmp / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=120)
    py = venv / "bin" / "python"
    (_site_packages(py) / "borrowed_dependencies.pth").write_text(str(_site_packages(Path(sys.executable))) + "\n")
    r = subprocess.run([str(py), "-m", "pip", "install", "-q", "--no-deps", str(src)],
                       env=_alone_env(FLIGHTSTACK_ONLY="1", PIP_DISABLE_PIP_VERSION_CHECK="1"),
                       cwd=tmp, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    return venv


def test_the_flight_stack_installs_and_runs_without_the_simulator(flightstack_alone, tmp_path):
    venv = flightstack_alone
    py = venv / "bin" / "python"
    assert (venv / "bin" / "companion").exists()
    assert not (venv / "bin" / "sim-bridge").exists()
    probe = subprocess.run([str(py), "-c", "import companion.app.fly, companion.analysis.plots\n"
                            "try:\n import sim_bridge\nexcept ImportError: print('no simulator')\n"
                            "else: print('simulator at', sim_bridge.__file__)"],
                           cwd=tmp_path, env=_alone_env(), capture_output=True, text=True, timeout=60)
    assert probe.returncode == 0 and probe.stdout.strip() == "no simulator", probe.stdout + probe.stderr
    r = subprocess.run([str(venv / "bin" / "companion"), "fly", "--help"], cwd=tmp_path, env=_alone_env(),
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and "--link" in r.stdout, r.stderr


def test_the_flight_stack_alone_flies_the_bridge_from_another_environment(flightstack_alone, tmp_path):
    from test_companion_support import Processes, bridge_summary, free_udp_port, start_bridge

    port = free_udp_port()
    log_dir = tmp_path / "companion"
    env = _alone_env(COMPANION_ROOT=str(ROOT))   # configs/ and models/ of this checkout
    comp = subprocess.Popen([str(flightstack_alone / "bin" / "companion"), "fly", "--link", f"udpin://127.0.0.1:{port}",
                             "--log", str(log_dir), "--no-plots", "--quiet", "--scenario", "hover",
                             "--duration", "2", "--output", "rates", "--input-max-age", "1.0"],
                            cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    bridge, _ = start_bridge([f"udpout://127.0.0.1:{port}"], tmp_path / "truth.npz", scenario="hover")
    with Processes(comp, bridge) as pr:
        out, err = comp.communicate(timeout=180)
    assert comp.returncode == 0, err[-3000:]
    summary = json.loads((log_dir / "summary.json").read_text())
    assert summary["final_phase"] == "DONE" and summary["end_reason"] == "landed and disarmed"
    assert bridge_summary(pr.bridge_out)["counters"]["setpoints_flown"] >= 2 * 250
