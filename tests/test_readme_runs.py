"""The README's commands run as written (`make test-slow`): in an empty directory, with the recordings its
"Your own arm" section names (`free.bag`, `run.bag`) simulated first and the real recordings of "On a real
Baxter" beside it (as beside the project), every `torquewatch` line of the README that needs no live ROS is run
as the README shows it and must exit 0. The live ROS lines are run by
tests/test_ros.py and tests/test_ros2.py against the simulated arms."""

import os
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from test_readme import ROOT, _commands, _shell_lines

# in README order, one worker: `calibrate` writes the arm.json that `replay` and `payload` read
pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("readme_runs")]

LIVE = {"ros", "ros-sim", "ros2", "ros2-sim"}


def _runnable_lines() -> list[tuple[int, str]]:
    lines = []
    for number, text in _shell_lines(ROOT / "README.md"):
        commands = list(_commands(text))
        if commands and all(w[:1] == ["torquewatch"] and w[1] not in LIVE for w in commands):
            lines.append((number, text))
    return lines


def test_the_readme_has_runnable_lines():
    """The filter above leaves the README's own commands (not an empty list that passes trivially)."""
    shown = {shlex.split(text)[1] for _, text in _runnable_lines()}
    assert {"demo", "simulate", "replay", "evaluate", "sensitivity", "info", "calibrate", "payload"} <= shown


#: the real recordings the README's "On a real Baxter" section reads, beside the project as the README has them
REAL = ROOT.parent / "shared" / "real" / "baxter_pnp"


@pytest.fixture(scope="module")
def workdir(tmp_path_factory) -> Path:
    """An empty directory with the two recordings the README's "Your own arm" section names, and beside it
    ``shared`` (the real recordings, where they are) as beside the project."""
    base = tmp_path_factory.mktemp("readme")
    path = base / "work"
    path.mkdir()
    if REAL.is_dir():
        (base / "shared").symlink_to(REAL.parents[1], target_is_directory=True)
    cli = [sys.executable, "-m", "torquewatch"]
    subprocess.run([*cli, "simulate", "--scenario", "free", "--duration", "60", "--bag", "free.bag"], cwd=path,
                   check=True, capture_output=True)
    subprocess.run([*cli, "simulate", "--scenario", "push", "--duration", "30", "--bag", "run.bag"], cwd=path,
                   check=True, capture_output=True)
    return path


@pytest.mark.parametrize("number, line", _runnable_lines(), ids=lambda v: str(v) if isinstance(v, int) else None)
def test_each_readme_line_runs_as_written(workdir, number, line):
    """Run in README order (pytest keeps the parametrization's order): `calibrate` writes the `arm.json` that
    `replay` and `payload` read."""
    if "../shared/real/" in line and not REAL.is_dir():
        pytest.skip(f"real Baxter recordings not found at {REAL}")
    bindir = str(Path(sys.executable).parent)
    env = {**os.environ, "PATH": bindir + os.pathsep + os.environ.get("PATH", ""), "COLUMNS": "80"}
    done = subprocess.run(["bash", "-c", line], cwd=workdir, env=env, capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, f"README.md:{number}: {line}\n{done.stdout[-2000:]}\n{done.stderr[-2000:]}"
