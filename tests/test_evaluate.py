"""Evaluation of the detectors side by side on simulated scenarios."""

import json
import subprocess
import sys

import pytest

from torquewatch.evaluate.suite import detector_metrics, run_suite

METRIC_KEYS = {"false_alarms_per_hour", "detection_rate", "median_delay_s", "p95_delay_s", "isolation_rate",
               "force_rel_err_median", "min_detectable_force_n", "auc"}


def test_local_processes_give_the_serial_result():
    serial = run_suite("smoke", jobs=1, detectors=("momentum_observer",))
    parallel = run_suite("smoke", jobs=2, detectors=("momentum_observer",))
    assert serial["metrics"] == parallel["metrics"]
    assert serial["results"] == parallel["results"]
    metrics = serial["metrics"]
    assert set(metrics) == {"suite", "scenarios", "sim_hours", "detectors"}
    assert metrics["scenarios"] == 2 and metrics["sim_hours"] > 0
    m = metrics["detectors"]["momentum_observer"]
    assert set(m) == METRIC_KEYS
    assert m["false_alarms_per_hour"] == 0.0 and m["detection_rate"] >= 0.5


def test_metrics_from_hand_made_results():
    def outcome(detected, delay, link_true, link_est, force, err):
        return {"onset_t": 0.0, "end_t": 0.3, "link_true": link_true, "force_true_n": force, "detected": detected,
                "delay_s": delay, "link_estimated": link_est, "force_rel_err": err}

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
    assert m["min_detectable_force_n"] == 10.0  # every contact of 10 N and more was detected
    assert m["auc"] == pytest.approx(15 / 16)  # 0.5 loses only to the 1.0 window


def test_cli_evaluate_writes_the_report(tmp_path):
    result = subprocess.run([sys.executable, "-m", "torquewatch", "evaluate", "--suite", "smoke", "--out",
                             str(tmp_path), "--json", "--detector", "residual", "--jobs", "1"],
                            capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr
    metrics = json.loads(result.stdout)
    assert metrics == json.loads((tmp_path / "metrics.json").read_text())
    assert list(metrics["detectors"]) == ["residual"]
    report = (tmp_path / "report.md").read_text()
    assert "| residual |" in report and "torquewatch evaluate --suite smoke" in report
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
