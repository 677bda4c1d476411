import json
import subprocess
import sys


def run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "torquewatch", *args], capture_output=True, text=True,
                          timeout=600)


def test_info_table():
    result = run("info", "baxter_left")
    assert result.returncode == 0, result.stderr
    assert "left_s1" in result.stdout and "19.71082" in result.stdout and "neutral" in result.stdout


def test_info_json():
    result = run("info", "ur5", "--json")
    assert result.returncode == 0, result.stderr
    payload = json.loads(result.stdout)
    assert payload["nq"] == 6 and len(payload["gravity"]["zero"]) == 6


def test_errors_are_one_line_and_exit_1():
    result = run("info", "no_such_robot")
    assert result.returncode == 1
    assert "unknown robot name" in result.stderr and "Traceback" not in result.stderr


def test_bench_quick_json_schema():
    result = run("bench", "--quick", "--json", "--kernel", "gravity", "--kernel", "inverse_dynamics")
    assert result.returncode == 0, result.stderr
    payload = json.loads(result.stdout)
    assert isinstance(payload["cpu"], str) and payload["cpu"]
    assert 0 < payload["first_call_s"] < 60
    rows = {(r["kernel"], r["n"]): r for r in payload["results"]}
    assert set(rows) == {(k, n) for k in ("gravity", "inverse_dynamics") for n in (100, 1000, 10000)}
    for row in rows.values():
        assert set(row) == {"kernel", "n", "us", "pinocchio_loop_us", "speedup_vs_pinocchio_loop"}
        assert row["us"] > 0 and row["pinocchio_loop_us"] > 0
        assert abs(row["speedup_vs_pinocchio_loop"] - row["pinocchio_loop_us"] / row["us"]) < 1e-6 * row["speedup_vs_pinocchio_loop"]


import pytest


@pytest.mark.parametrize("args,message", [
    (("demo", "--no-such-option"), "No such option: --no-such-option"),
    (("replay",), "Missing argument"),
    (("calibrate", "--out", "x.json"), "Missing argument"),
    (("simulate", "--seed", "abc"), "Invalid value for '--seed'"),
    (("no-such-command",), "No such command"),
])
def test_usage_errors_print_usage_and_exit_2(args, message):
    result = run(*args)
    assert result.returncode == 2, result.stderr
    assert "Usage: torquewatch" in result.stderr and message in result.stderr
    assert "Traceback" not in result.stderr


def test_missing_file_is_one_line_and_exit_1(tmp_path):
    result = run("replay", str(tmp_path / "missing.bag"))
    assert result.returncode == 1 and "bag: no such file" in result.stderr and "Traceback" not in result.stderr
    result = run("calibrate", str(tmp_path / "missing.npz"), "--out", str(tmp_path / "x.json"))
    assert result.returncode == 1 and "log: no such file" in result.stderr and "Traceback" not in result.stderr
