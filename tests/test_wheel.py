"""The built wheel, installed into a fresh venv outside the source tree: every command must find its data there.

``python -m build`` (sdist, then the wheel from the sdist, as a release does); the wheel goes into a fresh venv with
its declared dependencies, the lock's versions (requirements.lock) as constraints, so they are the tested ones.
Then, from a directory outside the tree: ``plant-emulator serve --lockstep``, ``phplc run --config <the installed
example> --clock lockstep --duration 60`` against it, and ``phplc experiment step --short``.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from phplc.log.reader import iter_messages

from .conftest import ROOT

pytestmark = pytest.mark.wheel


@pytest.fixture(scope="module")
def venv(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    work = tmp_path_factory.mktemp("wheel")
    dist = work / "dist"
    build = subprocess.run(
        [sys.executable, "-m", "build", "--outdir", str(dist), str(ROOT)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert build.returncode == 0, build.stdout[-3000:] + build.stderr[-3000:]
    (wheel,) = dist.glob("phplc-*.whl")
    env_dir = work / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(env_dir)], check=True, timeout=120)
    py = env_dir / "bin" / "python"
    # The wheel with its dependencies, resolved by pip against the lock as constraints (the tested versions): that
    # checks the wheel's own metadata too (a dependency it forgot to declare would be missing here).
    pip = [str(py), "-m", "pip", "install", "--quiet", "--disable-pip-version-check"]
    # The lock's versions as constraints (pip applies the hashes of a constraints file unevenly: the hash-checked
    # installs are make setup's and deploy/install.sh's).
    pins = re.findall(r"^[A-Za-z0-9_.-]+==\S+", (ROOT / "requirements.lock").read_text(), re.M)
    constraints = work / "constraints.txt"
    constraints.write_text("\n".join(pins) + "\n")
    wanted = f"phplc[plot] @ {wheel.as_uri()}"  # plot: `phplc experiment` draws its report
    subprocess.run([*pip, "-c", str(constraints), wanted], check=True, timeout=600)
    yield env_dir


def run(venv: Path, cwd: Path, *argv: str, timeout_s: float = 300.0) -> subprocess.CompletedProcess[str]:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    cmd = [str(venv / "bin" / argv[0]), *argv[1:]]
    return subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout_s)


def test_the_installed_package_is_the_wheel_with_its_data(venv: Path, tmp_path: Path) -> None:
    code = (
        "import phplc, plant_emulator; from plant_emulator.resources import config_path; "
        "print(phplc.__file__); print(plant_emulator.__file__); print(config_path('plants/pilot.toml'))"
    )
    where = run(venv, tmp_path, "python", "-c", code)
    assert where.returncode == 0, where.stderr
    paths = [Path(p) for p in where.stdout.split()]
    assert all(p.is_relative_to(venv) for p in paths), paths  # the installed copy, not this tree
    assert paths[2].read_text() == (ROOT / "config" / "plants" / "pilot.toml").read_text()
    for rel in (p.relative_to(ROOT / "config") for p in (ROOT / "config").rglob("*") if p.is_file()):
        assert (paths[2].parent.parent / rel).is_file(), rel  # every file under config/, however deep
    layout = paths[0].parent / "foxglove" / "layout.json"  # the Foxglove layout travels with the package
    assert layout.read_text() == (ROOT / "phplc" / "foxglove" / "layout.json").read_text()
    regs = run(venv, tmp_path, "plant-emulator", "registers")  # the default config, from the package data
    assert regs.returncode == 0 and "acid_valve_cmd" in regs.stdout, regs.stderr
    for prog in ("phplc", "plant-emulator"):
        version = run(venv, tmp_path, prog, "--version")
        assert version.returncode == 0 and version.stdout.startswith(f"{prog} 0."), version


def test_serve_and_run_from_the_wheel(venv: Path, tmp_path: Path) -> None:
    port_file = tmp_path / "port"
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    serve = [str(venv / "bin" / "plant-emulator"), "serve", "--plant", "pilot", "--lockstep", "--port", "0"]
    emulator = subprocess.Popen(
        [*serve, "--port-file", str(port_file)],
        cwd=tmp_path,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.monotonic() + 30
        while not (port_file.exists() and port_file.read_text().strip()):
            assert emulator.poll() is None and time.monotonic() < deadline, "plant-emulator did not listen"
            time.sleep(0.05)
        port = int(port_file.read_text())
        where = run(venv, tmp_path, "python", "-c", "from plant_emulator.resources import *; print(config_path(''))")
        example = Path(where.stdout.strip()) / "emulator.toml"
        assert example.is_relative_to(venv), example
        config = tmp_path / "emulator.toml"  # the installed example, pointed at the OS-chosen port
        config.write_text(example.read_text().replace("port = 5020", f"port = {port}"))
        logs = tmp_path / "logs"
        out = run(
            venv,
            tmp_path,
            *("phplc", "run", "--config", str(config), "--clock", "lockstep", "--duration", "60"),
            *("--log-dir", str(logs)),
        )
        assert out.returncode == 0, out.stderr[-3000:]
        (log,) = logs.glob("*.mcap")
        scans = [m.data for m in iter_messages(log, topics=["/scan"])]
        assert len(scans) == 600 and all(s["x"]["comm_ok"] for s in scans)
    finally:
        emulator.send_signal(signal.SIGTERM)
        status = emulator.wait(timeout=30)
    assert status == 0


def test_experiment_step_short_from_the_wheel(venv: Path, tmp_path: Path) -> None:
    out = run(venv, tmp_path, "phplc", "experiment", "step", "--short", "--out", str(tmp_path / "step"))
    assert out.returncode == 0, out.stderr[-3000:]
    report = (tmp_path / "step" / "report.md").read_text()
    assert report.startswith("# Experiment `step`") and "Shortened run" in report
    assert "\r" not in out.stderr  # no progress bar when stderr is not a terminal
