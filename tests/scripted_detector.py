"""A detector whose decisions are scripted by sample time, for the tests of what follows a decision (the monitor's
latch and reaction, the live node): collision from ``on`` s until ``off`` s, contact level from ``contact`` s until
``off`` s (and wherever there is a collision)."""

import torquewatch as tw
from torquewatch.detect.base import Parameter, level_of


class ScriptedDetector(tw.Detector):
    kind = "scripted"
    summary = "test"
    PARAMETERS = {"on": Parameter(1.0, "s", "collision from"), "off": Parameter(1e9, "s", "collision until"),
                  "contact": Parameter(0.5, "s", "contact from")}

    def _default_thresholds(self):
        return {"threshold": 1.0}

    def _restart(self, sample):
        pass

    def _step(self, sample, dt):
        p = self._params
        collision = p["on"] <= sample.t < p["off"]
        contact = collision or p["contact"] <= sample.t < p["off"]
        self.last_q_cmd = sample.q_cmd
        return tw.Decision(t=sample.t, collision=collision, score=float(collision), threshold=1.0, evaluated=True,
                           level=level_of(collision, contact))

    def _calibration_scores(self, log):
        raise NotImplementedError

    def _thresholds_from_scores(self, values, samples_per_hour, false_alarms_per_hour, contact_alarms_per_hour):
        raise NotImplementedError
