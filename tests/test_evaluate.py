"""Evaluation of the detectors side by side on simulated scenarios."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from torquewatch.evaluate.suite import detector_metrics, run_suite

METRIC_KEYS = {"false_alarms_per_hour", "detection_rate", "median_delay_s", "p95_delay_s", "isolation_rate",
               "force_rel_err_median", "force_magnitude_rel_err_median", "force_magnitude_rel_err_p90",
               "min_detectable_force_n", "auc", "false_alarms_per_hour_upper95",
               "false_alarm_onsets", "contact_free_hours", "detection_by_force", "detection_by_force_and_link",
               "min_detectable_force_by_link_n", "detection_rate_10n_and_above", "detection_by_signature",
               "contacts_by_signature", "detection_rate_signature_10_and_above", "sensitivity_map_check_by_link"}


def test_local_processes_give_the_serial_result():
    serial = run_suite("smoke", jobs=1, detectors=("momentum_observer",))
    parallel = run_suite("smoke", jobs=2, detectors=("momentum_observer",))
    assert serial["metrics"] == parallel["metrics"]
    assert serial["results"] == parallel["results"]
    metrics = serial["metrics"]
    assert set(metrics) == {"suite", "scenarios", "sim_hours", "detectors"}
    assert serial["executor"] == "local" and parallel["jobs"] == 2
    assert metrics["scenarios"] == 2 and metrics["sim_hours"] > 0
    m = metrics["detectors"]["momentum_observer"]
    assert set(m) == METRIC_KEYS
    assert m["false_alarms_per_hour"] == 0.0 and m["detection_rate"] >= 0.5


def test_metrics_from_hand_made_results():
    def outcome(detected, delay, link_true, link_est, force, err, level=None):
        return {"onset_t": 0.0, "end_t": 0.3, "link_true": link_true, "force_true_n": force, "detected": detected,
                "delay_s": delay, "link_estimated": link_est, "force_rel_err": err, "force_level_n": level,
                "force_magnitude_rel_err": None if err is None else err / 2}

    results = [{"sim_s": 3600.0, "detectors": {"d": {
        "contact_free_s": 1800.0, "false_alarm_onsets": 3,
        "outcomes": [outcome(True, 0.01, 4, 4, 30.0, 0.1), outcome(True, 0.03, 5, 4, 20.0, 0.3),
                     outcome(False, None, 6, None, 2.0, None), outcome(True, 0.02, 6, 6, 10.0, 0.2)],
        "positives": [3.0, 2.0, 0.5, 1.5], "negatives": [0.2, 0.4, 1.0, 0.1]}}}]
    m = detector_metrics(results, "d")
    assert m["false_alarms_per_hour"] == pytest.approx(6.0)
    assert m["detection_rate"] == pytest.approx(0.75)
    assert m["median_delay_s"] == pytest.approx(0.02)
    assert m["isolation_rate"] == pytest.approx(2 / 3)
    assert m["force_rel_err_median"] == pytest.approx(0.2)
    assert m["force_magnitude_rel_err_median"] == pytest.approx(0.1)
    assert m["force_magnitude_rel_err_p90"] == pytest.approx(np.percentile([0.05, 0.15, 0.1], 90))
    assert m["min_detectable_force_n"] == 10.0  # every contact of 10 N and more was detected
    assert m["detection_rate_10n_and_above"] == 1.0
    assert m["auc"] == pytest.approx(15 / 16)  # 0.5 loses only to the 1.0 window
    # 3 false alarms in 0.5 h: the one-sided 95 % Poisson bound is 7.75 events, 15.5/h
    assert m["false_alarms_per_hour_upper95"] == pytest.approx(15.507, abs=1e-3)


def test_detection_by_force_and_the_bound_of_no_false_alarm():
    def swept(link, level, detected):
        return {"onset_t": 0.0, "end_t": 0.3, "link_true": link, "force_true_n": level, "detected": detected,
                "delay_s": 0.02 if detected else None, "link_estimated": link if detected else None,
                "force_rel_err": 0.1 if detected else None, "force_level_n": level}

    outcomes = ([swept(2, 3.0, False), swept(2, 5.0, True), swept(2, 10.0, True), swept(2, 20.0, True),
                 swept(2, 40.0, True)] + [swept(6, 3.0, False), swept(6, 5.0, False), swept(6, 10.0, False),
                                          swept(6, 20.0, True), swept(6, 40.0, True), swept(6, 10.0, True)])
    outcomes[-1]["force_true_n"] = 9.97  # a sweep's push counts at its level, though its peak fell short
    results = [{"sim_s": 36000.0, "detectors": {"d": {"contact_free_s": 36000.0, "false_alarm_onsets": 0,
                                                      "outcomes": outcomes, "positives": [1.0], "negatives": [0.1]}}}]
    m = detector_metrics(results, "d")
    assert m["false_alarms_per_hour"] == 0.0 and m["contact_free_hours"] == pytest.approx(10.0)
    assert m["false_alarms_per_hour_upper95"] == pytest.approx(0.2996, abs=1e-4)  # 0 in 10 h: < 0.3/h
    assert m["detection_by_force"] == {"3": 0.0, "5": 0.5, "10": pytest.approx(2 / 3), "20": 1.0, "40": 1.0}
    assert m["detection_by_force_and_link"]["6"]["10"] == 0.5
    assert m["min_detectable_force_by_link_n"] == {"2": 5.0, "6": 20.0}
    assert m["detection_rate_10n_and_above"] == pytest.approx(6 / 7)


def test_detection_by_signature_and_the_map_check():
    """Contacts are binned by their torque signature s; per link, the level the sensitivity map predicts (a push is
    detectable when its level reaches the map's minimum along it) is set beside the measured one, and a link the
    map calls insensitive but that is detected from low forces does not agree."""
    def contact(link, level, detected, signature, map_min):
        return {"onset_t": 0.0, "end_t": 0.3, "link_true": link, "force_true_n": level, "detected": detected,
                "delay_s": 0.02 if detected else None, "link_estimated": link if detected else None,
                "force_rel_err": 0.1 if detected else None, "force_level_n": level, "signature": signature,
                "map_min_force_n": map_min}

    levels = (3.0, 5.0, 10.0, 20.0, 40.0)
    # link 4: detected from 10 N, the map says 8 N (agrees); link 1: detected from 10 N, the map says 30 N: it
    # predicts 40 N, two levels off (disagrees)
    outcomes = [contact(4, f, f >= 10.0, f / 1.0, 8.0) for f in levels] + \
        [contact(1, f, f >= 10.0, f / 2.0, 30.0) for f in levels]
    results = [{"sim_s": 3600.0, "detectors": {"d": {"contact_free_s": 3600.0, "false_alarm_onsets": 0,
                                                      "outcomes": outcomes, "positives": [1.0], "negatives": [0.1]}}}]
    m = detector_metrics(results, "d")
    # signatures: link 4: 3, 5, 10, 20, 40; link 1: 1.5, 2.5, 5, 10, 20
    assert m["contacts_by_signature"] == {"<3": 2, "3-5": 1, "5-10": 2, "10-20": 2, ">=20": 3}
    assert m["detection_by_signature"] == {"<3": 0.0, "3-5": 0.0, "5-10": 0.5, "10-20": 1.0, ">=20": 1.0}
    assert m["detection_rate_signature_10_and_above"] == 1.0
    check = m["sensitivity_map_check_by_link"]
    assert check["4"] == {"measured_n": 10.0, "map_n": 10.0, "agrees": True, "push_agreement": 1.0}
    assert check["1"]["measured_n"] == 10.0 and check["1"]["map_n"] == 40.0 and not check["1"]["agrees"]
    assert check["1"]["push_agreement"] == pytest.approx(0.6)


def test_ray_gives_the_local_result():
    """The same tasks on a local Ray instance started for the run: metrics.json identical to the serial run,
    and every per-scenario float to the last bit (Ray's workers have one BLAS thread, so must the others)."""
    pytest.importorskip("ray", reason="ray is not installed (the Makefile installs the pinned extra: '.[test,ray]')")
    serial = run_suite("smoke", jobs=1, detectors=("momentum_observer", "seed_pf"))
    on_ray = run_suite("smoke", jobs=2, executor="ray", detectors=("momentum_observer", "seed_pf"))
    assert json.dumps(on_ray["metrics"], sort_keys=True) == json.dumps(serial["metrics"], sort_keys=True)
    assert on_ray["results"] == serial["results"]
    assert on_ray["executor"] == "ray" and on_ray["metrics"]["scenarios"] == 2


def test_sweep_pushes_every_link_at_every_force_level():
    import numpy as np

    import torquewatch as tw
    from torquewatch.evaluate.metrics import contact_intervals
    from torquewatch.sim import SimConfig, simulate_scenario

    robot = tw.load_robot("baxter_left")
    log = simulate_scenario(robot, "sweep", duration=75.0, config=SimConfig(seed=3)).log
    pushes = contact_intervals(log.contact)
    assert len(pushes) == 36
    seen = {(int(log.link[a]), round(float(np.linalg.norm(log.force[a + 5])))) for a, _ in pushes}
    assert {link for link, _ in seen} == set(range(7))
    assert {force for _, force in seen} == {3, 5, 10, 20, 40}


def test_cli_evaluate_writes_the_report(tmp_path):
    result = subprocess.run([sys.executable, "-m", "torquewatch", "evaluate", "--suite", "smoke", "--out",
                             str(tmp_path), "--json", "--detector", "residual", "--jobs", "1", "--reaction", "retract"],
                            capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr
    metrics = json.loads(result.stdout)
    assert metrics == json.loads((tmp_path / "metrics.json").read_text())
    # its table at 80 columns, with every detector's name whole (the metrics copied under each name)
    import io

    from rich.console import Console

    import torquewatch.cli as cli

    every = {**metrics, "detectors": {kind: metrics["detectors"]["residual"]
                                      for kind in ("seed_pf", "residual", "momentum_observer", "dynamics_pf")}}
    buffer = io.StringIO()
    saved, cli.out_console = cli.out_console, Console(file=buffer, width=80)
    try:
        cli._print_evaluation_table(every, "smoke", tmp_path)
    finally:
        cli.out_console = saved
    text = buffer.getvalue()
    assert "…" not in text and all(kind in text for kind in every["detectors"]), text
    assert list(metrics["detectors"]) == ["residual"] and metrics["reaction"] == "retract"
    # the hold, rerun with the detector in the loop: retract lets go of the hand, halt keeps pressing
    by_reaction = metrics["detectors"]["residual"]["force_after_alarm_by_reaction_n"]
    assert set(by_reaction) == {"halt", "retract"} and by_reaction["retract"]["contacts"] == 1
    retract, halt = by_reaction["retract"], by_reaction["halt"]
    assert metrics["detectors"]["residual"]["force_after_alarm_n"] == retract
    assert retract["alarm"] == halt["alarm"] and retract["2.0"] <= max(1.0, 0.1 * retract["alarm"]) < halt["2.0"]
    report = (tmp_path / "report.md").read_text()
    assert "| residual |" in report and "torquewatch evaluate --suite smoke" in report
    assert "| residual | retract | 1 |" in report and "--reaction retract" in report
    assert (tmp_path / "roc.png").stat().st_size > 0 and (tmp_path / "delays.png").stat().st_size > 0
    bad = subprocess.run([sys.executable, "-m", "torquewatch", "evaluate", "--suite", "huge", "--out", str(tmp_path)],
                         capture_output=True, text=True, timeout=600)
    assert bad.returncode == 1 and "suite: expected one of" in bad.stderr


@pytest.mark.slow
@pytest.mark.parametrize("suite", ["quick", "full"])
def test_suites(suite):
    metrics = run_suite(suite, jobs=2)["metrics"]
    observer = metrics["detectors"]["momentum_observer"]
    assert observer["false_alarms_per_hour"] <= 1.0
    assert observer["detection_rate"] >= 0.8 and observer["auc"] >= 0.95
    assert observer["median_delay_s"] <= 0.05


def _crash_on_the_second_hold(robot_name, arm, scenario, configs, reactions=()):
    """Stands in for the scenario task: the worker of the hold scenario dies as an out-of-memory kill would."""
    import os
    import signal

    from torquewatch.evaluate import suite

    finished = Path(os.environ["TW_TEST_PUSH_FINISHED"])
    if scenario.kind == "hold":  # once the push scenario beside it has finished (a broken pool loses the rest)
        import time

        deadline = time.monotonic() + 300
        while not finished.exists() and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(2.0)  # its result on its way to the parent
        os.kill(os.getpid(), signal.SIGKILL)
    result = suite._real_run_scenario(robot_name, arm, scenario, configs, reactions)
    finished.touch()
    return result


def test_a_crashed_worker_is_named_with_its_cause_and_the_finished_scenarios_kept(tmp_path, monkeypatch):
    from typer.testing import CliRunner

    from torquewatch.cli import app
    from torquewatch.evaluate import suite

    monkeypatch.setattr(suite, "_real_run_scenario", suite._run_scenario, raising=False)
    monkeypatch.setattr(suite, "_run_scenario", _crash_on_the_second_hold)  # forked workers inherit it
    monkeypatch.setenv("TW_TEST_PUSH_FINISHED", str(tmp_path / "push-finished"))
    with pytest.raises(suite.ScenarioFailed) as failure:
        run_suite("smoke", jobs=2, detectors=("momentum_observer",))
    assert "scenario 2 of 2 (hold on baxter_3pct" in failure.value.task
    assert "killed by SIGKILL (out of memory?)" in failure.value.cause
    kept = failure.value.evaluation
    assert [r["scenario"]["kind"] for r in kept["results"]] == ["push"]
    assert kept["metrics"]["failed"]["cause"] == failure.value.cause and kept["metrics"]["scenarios"] == 1
    (tmp_path / "push-finished").unlink()
    result = CliRunner().invoke(app, ["evaluate", "--suite", "smoke", "--out", str(tmp_path / "ev"), "--jobs", "2",
                                      "--detector", "momentum_observer"])
    assert result.exit_code == 1, result.output
    assert "scenario 2 of 2 (hold on baxter_3pct" in result.output and "SIGKILL" in result.output
    assert "Traceback" not in result.output and "KeyboardInterrupt" not in result.output
    assert json.loads((tmp_path / "ev" / "metrics.json").read_text())["scenarios"] == 1
    assert "failed" in (tmp_path / "ev" / "report.md").read_text()


def test_a_task_that_raises_is_named_on_every_runner():
    from torquewatch.evaluate.executors import TaskFailed, make_runner

    for jobs in (1, 2):
        with make_runner("local", jobs=jobs) as runner:
            with pytest.raises(TaskFailed) as failure:
                runner.map(np.sqrt, [(4.0,), ("four",), (9.0,)])
        assert failure.value.index == 1 and "TypeError" in failure.value.cause


def test_negative_jobs_are_a_usage_error():
    result = subprocess.run([sys.executable, "-m", "torquewatch", "evaluate", "--suite", "smoke", "--out", "x",
                             "--jobs", "-3"], capture_output=True, text=True, timeout=120)
    assert result.returncode == 2 and "--jobs" in result.stderr and "Traceback" not in result.stderr


def _sleep_then(seconds, crash):
    import os
    import signal
    import time

    if crash:
        os.kill(os.getpid(), signal.SIGKILL)
    time.sleep(seconds)
    return seconds


def test_the_crashed_task_is_the_one_its_dead_worker_ran():
    """Task 1 dies while task 0, submitted first, still runs: the failure names task 1, not the first unfinished."""
    from torquewatch.evaluate.executors import TaskFailed, make_runner

    with make_runner("local", jobs=2) as runner:
        with pytest.raises(TaskFailed) as failure:
            runner.map(_sleep_then, [(3.0, False), (0.0, True)])
    assert failure.value.index == 1 and "SIGKILL" in failure.value.cause


def test_a_scenario_pauses_the_cyclic_gc_and_restores_it_even_on_error():
    """The suite's scenarios run with the cyclic collector paused (a speed measure): it is on again after a task,
    also one that raises, and stays off if it was off."""
    import gc

    from torquewatch.evaluate.suite import _cyclic_gc_paused

    assert gc.isenabled()
    with _cyclic_gc_paused():
        assert not gc.isenabled()
    assert gc.isenabled()
    with pytest.raises(RuntimeError), _cyclic_gc_paused():
        raise RuntimeError("task failed")
    assert gc.isenabled()
    gc.disable()
    try:
        with _cyclic_gc_paused():
            pass
        assert not gc.isenabled()
    finally:
        gc.enable()


def test_the_90_percent_force_compares_forces_at_10_significant_digits():
    """A 3 N push whose norm comes out as 3.0000000000000004 is a 3 N push: the smallest force above which 90 % of
    contacts are detected does not make it a level of its own (compared exactly, it would be the answer here)."""
    def outcome(force, detected):
        return {"onset_t": 0.0, "end_t": 0.3, "link_true": 3, "force_true_n": force, "detected": detected,
                "delay_s": 0.02 if detected else None, "link_estimated": 3 if detected else None,
                "force_rel_err": 0.1 if detected else None, "force_level_n": None}

    outcomes = [outcome(3.0, False) for _ in range(3)] + [outcome(3.0000000000000004, True)]
    outcomes += [outcome(5.0, True) for _ in range(20)]
    results = [{"sim_s": 60.0, "detectors": {"d": {"contact_free_s": 30.0, "false_alarm_onsets": 0,
                                                   "outcomes": outcomes, "positives": [1.0], "negatives": [0.1]}}}]
    # at 3 N: 21 of 24 detected (87.5 %, < 90 %); above it, every 5 N push
    assert detector_metrics(results, "d")["min_detectable_force_n"] == 5.0
