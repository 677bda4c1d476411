import json
import re
import os
import subprocess
import sys


def run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "torquewatch", *args], capture_output=True, text=True,
                          timeout=600)


def test_info_table():
    result = run("info", "baxter_left")
    assert result.returncode == 0, result.stderr
    assert "without 'left_'" in result.stdout and "│ s1 " in result.stdout and "19.711" in result.stdout
    assert "neutral" in result.stdout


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


def test_bench_table_gives_the_simulators_real_time_factor():
    """The table (not only the JSON) says how many times real time the simulator ran: n steps of 1 ms."""
    result = subprocess.run([sys.executable, "-m", "torquewatch", "bench", "--quick", "--kernel", "simulate",
                             "--kernel", "residual_update"], capture_output=True, text=True, timeout=600,
                            env={**os.environ, "COLUMNS": "200"})
    assert result.returncode == 0, result.stderr
    assert "real time" in result.stdout
    rows = [[cell.strip() for cell in line.split("│")[1:-1]] for line in result.stdout.splitlines()
            if line.startswith("│")]
    simulate = {int(row[1]): row for row in rows if row[0] == "simulate"}
    assert set(simulate) == {100, 1000, 10000}
    for n, row in simulate.items():
        assert row[5].endswith("×") and abs(float(row[5][:-1]) - n * 1e3 / float(row[2])) <= 0.6  # both rounded
    assert [row[1] for row in rows if row[0] == "residual_update"] == ["1"]  # a per-sample update: no factor
    assert [row[5] for row in rows if row[0] == "residual_update"] == [""]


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


def _interrupt_after(args, seconds, sig, *, after_line=None):
    """Run the CLI, send ``sig`` ``seconds`` after it started (or after it printed ``after_line`` on stderr)."""
    import signal
    import threading
    import time

    process = subprocess.Popen([sys.executable, "-m", "torquewatch", *args], stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True, env={**os.environ, "COLUMNS": "200"},
                               preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    lines = []
    seen = threading.Event()

    def read():
        for line in process.stderr:
            lines.append(line)
            if after_line and after_line in line:
                seen.set()

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    if after_line:
        assert seen.wait(timeout=300), "".join(lines)
    time.sleep(seconds)
    process.send_signal(getattr(signal, sig))
    signalled = time.monotonic()
    out = process.stdout.read()
    process.wait(timeout=120)
    _interrupt_after.exit_s = time.monotonic() - signalled  # from the signal to the end of the process
    reader.join(timeout=10)
    return process.returncode, out, "".join(lines)


@pytest.mark.parametrize("sig", ["SIGINT", "SIGTERM"])
def test_an_interrupted_simulation_keeps_its_samples(tmp_path, sig):
    from torquewatch.io import read_bag, read_log

    import torquewatch as tw

    code, _, err = _interrupt_after(["simulate", "--duration", "600", "--out", str(tmp_path / "run.npz")], 1.0, sig,
                                    after_line="simulating free")
    assert code == 130 and "interrupted at t =" in err and "Traceback" not in err
    log, meta = read_log(tmp_path / "run.npz")
    assert 10.0 < log.duration < 600.0 and meta["scenario"] == "free"
    code, _, err = _interrupt_after(["simulate", "--duration", "600", "--bag", str(tmp_path / "run.bag")], 1.0, sig,
                                    after_line="simulating free")
    assert code == 130 and "interrupted" in err
    bag = read_bag(tmp_path / "run.bag", tw.load_robot("baxter_left").joint_names)
    assert bag.duration > 10.0


def test_an_interrupted_evaluation_keeps_the_finished_scenarios(tmp_path):
    import json

    # the quick suite with one detector: calibration, then fifteen scenarios of 1–3 s each
    code, _, err = _interrupt_after(["evaluate", "--suite", "quick", "--out", str(tmp_path / "ev"), "--jobs", "1",
                                     "--detector", "residual"], 4.0, "SIGINT", after_line="running 15 scenarios")
    assert code == 130 and "interrupted" in err and "Traceback" not in err, err
    metrics = json.loads((tmp_path / "ev" / "metrics.json").read_text())
    assert metrics["interrupted"] and 0 < metrics["scenarios"] < metrics["scenarios_planned"]
    assert "Interrupted" in (tmp_path / "ev" / "report.md").read_text()


def test_an_interrupted_evaluation_on_local_processes_stops_its_workers(tmp_path):
    """Ctrl-C while two worker processes run 10-minute collision-free scenarios (a minute or more of work
    each): the workers are ended, not waited for."""
    code, _, err = _interrupt_after(["evaluate", "--suite", "full", "--hours", "0.2", "--jobs", "2", "--detector",
                                     "residual", "--out", str(tmp_path / "ev")], 2.0, "SIGINT",
                                    after_line="running 72 scenarios")
    assert code == 130 and "nothing written" in err and "Traceback" not in err, err
    assert _interrupt_after.exit_s < 10.0


def test_an_interrupted_demo_is_one_line(tmp_path):
    code, _, err = _interrupt_after(["demo", "--out", str(tmp_path / "demo")], 1.0, "SIGINT", after_line="calibrating")
    assert code == 130 and "interrupted: the demo did not finish" in err and "Traceback" not in err


@pytest.mark.parametrize("phase,sig", [("calibrating", "SIGINT"), ("mapping", "SIGTERM")])
def test_an_interrupted_sensitivity_map_ends_in_one_line(tmp_path, phase, sig):
    """Ctrl-C during the calibration run, SIGTERM during the mapping (dynamics_pf at 1 kHz simulates its check):
    exit 130, one line, no traceback, no sensitivity.json."""
    args = ["sensitivity", "--detector", "dynamics_pf", "--rate", "1000", "--out", str(tmp_path / "map")]
    if phase == "mapping":
        args.append("--no-calibrate")
    code, _, err = _interrupt_after(args, 0.5, sig, after_line="calibrating dynamics_pf" if phase ==
                                    "calibrating" else "calibration skipped")
    assert code == 130 and "interrupted: nothing was written" in err and "Traceback" not in err, err
    assert not (tmp_path / "map" / "sensitivity.json").exists()


def test_detector_benchmarks_time_one_sample_of_a_moving_arm():
    """The per-sample detector benchmarks run at n = 1 only (a sample has no batch), whatever sizes are asked."""
    import numpy as np

    import torquewatch as tw
    from torquewatch.bench import detector_stream, run_benchmarks

    robot = tw.load_robot("baxter_left")
    rows = run_benchmarks(robot, kernels=["momentum_observer_update", "residual_update"], quick=True)
    assert [(r.kernel, r.n) for r in rows] == [("momentum_observer_update", 1), ("residual_update", 1)]
    assert all(r.us > 0 and r.pinocchio_loop_us > 0 for r in rows)
    # the stream moves, its time advances, and it closes its loop at rest (no jump for the detectors)
    next_sample = detector_stream(robot, np.random.default_rng(0))
    samples = [next_sample() for _ in range(1500)]
    assert np.all(np.diff([s.t for s in samples]) > 0)
    assert max(np.abs(s.qd).max() for s in samples) > 0.1
    assert max(np.abs(a.q - b.q).max() for a, b in zip(samples, samples[1:])) < 0.05


def test_an_interrupted_calibration_is_one_line_and_writes_nothing(tmp_path):
    import torquewatch as tw
    from torquewatch.io import write_log
    from torquewatch.sim import SimConfig, simulate_scenario

    log = simulate_scenario(tw.load_robot("baxter_left"), "free", duration=60.0, config=SimConfig(seed=2)).log
    write_log(tmp_path / "free.npz", log)
    code, _, err = _interrupt_after(["calibrate", str(tmp_path / "free.npz"), "--detector", "dynamics_pf", "--out",
                                     str(tmp_path / "d.json")], 4.0, "SIGINT")  # within its ~10 s of calibration
    assert code == 130 and "interrupted: the calibration did not finish" in err and "Traceback" not in err, err
    assert not (tmp_path / "d.json").exists()


def _simulated_log(tmp_path, robot: str, fmt: str = "npz") -> str:
    out = tmp_path / (f"{robot}.npz" if fmt == "npz" else f"{robot}.bag")
    args = ("--out", str(out)) if fmt == "npz" else ("--bag", str(out))
    result = run("simulate", "--robot", robot, "--scenario", "free", "--duration", "3", "--rate", "100", *args)
    assert result.returncode == 0, result.stderr
    return str(out)


def test_info_on_a_recording_summarizes_it(tmp_path):
    """`info FILE` on a bag or an .npz log: topics, the joint-state topic, joints, samples, rate, gaps and the known
    robots it matches; a file that is neither a URDF nor a recording is one line (no C++ parser's error)."""
    bag = _simulated_log(tmp_path, "baxter_left", "bag")
    result = run("info", bag, "--json")
    assert result.returncode == 0, result.stderr
    summary = json.loads(result.stdout)
    assert summary["kind"] == "ROS 1 bag" and summary["joint_states_topic"] == "/robot/joint_states"
    topics = {t["topic"]: t for t in summary["topics"]}
    assert topics["/robot/joint_states"]["type"] == "sensor_msgs/msg/JointState"
    assert topics["/robot/joint_states"]["messages"] == summary["samples"] == 300
    assert abs(summary["rate_hz"] - 100.0) < 0.5 and abs(summary["duration_s"] - 2.99) < 0.02
    assert summary["robots"] == ["baxter_left", "baxter_right"] and "left_s1" in summary["joints"]
    shown = subprocess.run([sys.executable, "-m", "torquewatch", "info", bag], capture_output=True, text=True,
                           timeout=120, env={**os.environ, "COLUMNS": "80"})
    # at 80 columns a message type is a name kept whole on its line, written as ROS 1 writes it
    assert "baxter_core_msgs/JointCommand " in shown.stdout and "sensor_msgs/JointState " in shown.stdout
    assert all(len(line) <= 80 for line in shown.stdout.splitlines())
    npz = _simulated_log(tmp_path, "ur5")
    table = subprocess.run([sys.executable, "-m", "torquewatch", "info", npz], capture_output=True, text=True,
                           timeout=120, env={**os.environ, "COLUMNS": "80"})
    assert table.returncode == 0, table.stderr
    assert "shoulder_pan_joint" in table.stdout and "known robots it matches: ur3, ur5, ur10" in table.stdout
    other = tmp_path / "notes.txt"
    other.write_text("not a robot\n")
    refused = run("info", str(other))
    assert refused.returncode == 1 and "neither a URDF nor a recording" in refused.stderr
    assert "XML" not in refused.stderr and "Traceback" not in refused.stderr


def test_replay_without_robot_takes_it_from_the_joint_names(tmp_path):
    """A Panda log replays without --robot (one known robot matches) and says so; a UR log, whose joints three UR
    models share, names them and asks for --robot."""
    panda = _simulated_log(tmp_path, "panda")
    result = run("replay", panda, "--json")
    assert result.returncode == 0, result.stderr
    assert "robot: panda" in result.stderr and json.loads(result.stdout)["samples"] == 300
    ur = _simulated_log(tmp_path, "ur5")
    ambiguous = run("replay", ur)
    assert ambiguous.returncode == 1 and "ur3, ur5, ur10" in ambiguous.stderr and "--robot" in ambiguous.stderr
    assert run("replay", ur, "--robot", "ur5", "--json").returncode == 0


def _run80(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "torquewatch", *args], capture_output=True, text=True, timeout=600,
                          env={**os.environ, "COLUMNS": "80"})


def _no_cut_names(text: str, names) -> None:
    assert "…" not in text, text
    for name in names:
        assert name in text, (name, text)


def _whole_table(text: str, width: int = 80) -> None:
    """Every line of the table in ``text`` fits ``width`` with both its borders."""
    lines = [line.rstrip() for line in text.splitlines() if line[:1] and line[:1] in "┏┃┡│└"]
    assert lines, text
    assert all(len(line) <= width and line[-1] in "┓┃┩│┘" for line in lines), text


def test_a_table_keeps_its_border_and_its_headers_words_at_80_columns():
    """rich would shrink the headers' columns below their words and grow them back, one character past the
    terminal: the right border lost and "Pinocchio" broken in two (bench's table with its real-time column)."""
    from rich.console import Console

    from torquewatch.cli import Table, _name_column, _number_column

    rows = [["momentum_observer_update", "1", "8.7", "53", "6.1×", ""],
            ["simulate", "10000", "70675.3", "126468", "1.8×", "141×"]]
    columns = ["kernel", "n", "ours (µs)", "Pinocchio loop (µs)", "speed-up", "real time"]
    table = Table(title="torquewatch bench (AMD EPYC (AVX2), 2 cores; avx2 kernels; baxter_left)")
    _name_column(table, columns[0], [row[0] for row in rows])
    for k, column in enumerate(columns[1:], 1):
        _number_column(table, column, [row[k] for row in rows])
    for row in rows:
        table.add_row(*row)
    console = Console(width=80)
    with console.capture() as captured:
        console.print(table)
    text = captured.get()
    _whole_table(text)
    _no_cut_names(text, ["momentum_observer_update", "Pinocchio", "speed-up", "70675.3", "126468"])
    # a column that does not wrap (and has no min_width) keeps its cells: only wrapping columns give way
    table = Table()
    table.add_column("t (s)", justify="right", no_wrap=True)
    _name_column(table, columns[0], [row[0] for row in rows])
    for k, column in enumerate(columns[1:], 1):
        _number_column(table, column, [row[k] for row in rows])
    for row in rows:
        table.add_row("12345.67", *row)
    console = Console(width=88)
    with console.capture() as captured:
        console.print(table)
    text = captured.get()
    _whole_table(text, 88)
    _no_cut_names(text, ["12345.67", "momentum_observer_update", "Pinocchio", "70675.3"])


def test_scores_print_at_one_precision():
    from torquewatch.cli import _score_text

    assert [_score_text(v) for v in (1.5, 2.8, 12.345, 0.004, None)] == ["1.50", "2.80", "12.35", "0.00", "—"]


def test_tables_keep_whole_names_at_80_columns(tmp_path):
    """At COLUMNS=80 no table cuts a joint or link name: the prefix all rows share is said in the title and dropped,
    what is left is never cut (info, replay, calibrate, bench, sensitivity; demo and evaluate print their names
    outside tables)."""
    from torquewatch.model import load_robot

    baxter, ur5 = load_robot("baxter_left"), load_robot("ur5")
    short = [n.removeprefix("left_") for n in baxter.link_names]
    result = _run80("info", "baxter_left")
    assert result.returncode == 0 and "without 'left_'" in result.stdout
    # a title that fits the terminal stays on one line (the table grows to it, not the title broken in two)
    assert "baxter_left: 7 joints, moving mass 19.711 kg (names without 'left_')" in result.stdout
    _no_cut_names(result.stdout, short + [n.removeprefix("left_") for n in baxter.joint_names])
    result = _run80("info", "ur5")
    assert result.returncode == 0
    _no_cut_names(result.stdout, ur5.joint_names + ur5.link_names)
    free = _simulated_log(tmp_path, "baxter_left")
    config = tmp_path / "c.json"
    calibrated = _run80("calibrate", free, "--out", str(config), "--no-identify")
    assert calibrated.returncode == 0, calibrated.stderr
    _no_cut_names(calibrated.stderr, [n.removeprefix("left_") for n in baxter.joint_names])
    push = tmp_path / "push.npz"
    assert run("simulate", "--scenario", "push", "--duration", "8", "--out", str(push)).returncode == 0
    replayed = _run80("replay", str(push))
    assert replayed.returncode == 0 and "without 'left_'" in replayed.stdout
    assert "…" not in replayed.stdout
    # scores at one precision (two decimals), and the contact episodes' line never ends in an empty list
    rows = [line.split("│") for line in replayed.stdout.splitlines() if line.startswith("│")]
    assert rows and all(re.fullmatch(r"\d+\.\d\d|—", row[4].strip()) for row in rows), rows
    episodes = [line for line in replayed.stdout.splitlines() if "contact-level episode" in line]
    assert episodes and not episodes[0].rstrip().endswith(":"), episodes
    bench = _run80("bench", "--quick", "--kernel", "momentum_observer_update", "--kernel", "dynamics_pf_update",
                   "--kernel", "simulate")
    assert bench.returncode == 0, bench.stderr
    _no_cut_names(bench.stdout, ["momentum_observer_update", "dynamics_pf_update", "Pinocchio", "speed-up"])
    _whole_table(bench.stdout)
    mapped = _run80("sensitivity", "--detector", "momentum_observer", "--no-calibrate", "--pose", "neutral", "--out",
                    str(tmp_path / "map"))
    assert mapped.returncode == 0, mapped.stderr
    _no_cut_names(mapped.stdout, short)
