"""Metrics of a detector's decisions against a stream's ground truth (DESIGN §7)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..detect import Decision
from ..samples import InputError, SampleLog

__all__ = ["ContactOutcome", "StreamMetrics", "contact_intervals", "episodes", "alarm_onsets", "score_stream",
           "force_after_alarm", "FORCE_AFTER_ALARM_S"]

#: A reaction is judged by the true contact force this long (s) after the alarm (ISO/TS 15066: transient, then
#: quasi-static contact).
FORCE_AFTER_ALARM_S = (0.5, 2.0)


def force_after_alarm(log: SampleLog, alarm_t: float | None) -> dict[str, float | None]:
    """The true contact force |F| (N) at the alarm and :data:`FORCE_AFTER_ALARM_S` after it, from the log's ground
    truth: ``{"alarm", "0.5", "2.0"}`` (None where there is no alarm or the log ends before)."""
    keys = ["alarm"] + [f"{offset:.1f}" for offset in FORCE_AFTER_ALARM_S]
    if alarm_t is None or log.force is None:
        return dict.fromkeys(keys)
    result: dict[str, float | None] = {}
    for key, offset in zip(keys, (0.0,) + FORCE_AFTER_ALARM_S):
        index = int(np.searchsorted(log.t, alarm_t + offset - 1e-9))
        result[key] = float(np.linalg.norm(log.force[index])) if index < len(log) else None
    return result


@dataclass(frozen=True)
class ContactOutcome:
    """One ground-truth contact: when, whether and how fast it was detected, isolation and force error."""

    onset_t: float
    end_t: float
    link_true: int
    force_true_n: float
    detected: bool
    delay_s: float | None
    link_estimated: int | None
    force_rel_err: float | None
    force_magnitude_rel_err: float | None = None


@dataclass
class StreamMetrics:
    duration_s: float
    contact_free_s: float
    false_alarm_onsets: int
    outcomes: list[ContactOutcome] = field(default_factory=list)

    @property
    def detection_rate(self) -> float:
        return float(np.mean([o.detected for o in self.outcomes])) if self.outcomes else float("nan")

    @property
    def delays(self) -> np.ndarray:
        return np.array([o.delay_s for o in self.outcomes if o.detected])

    @property
    def isolation_rate(self) -> float:
        hits = [o.link_estimated == o.link_true for o in self.outcomes if o.detected]
        return float(np.mean(hits)) if hits else float("nan")

    @property
    def force_errors(self) -> np.ndarray:
        return np.array([o.force_rel_err for o in self.outcomes if o.force_rel_err is not None])

    @property
    def force_magnitude_errors(self) -> np.ndarray:
        return np.array([o.force_magnitude_rel_err for o in self.outcomes if o.force_magnitude_rel_err is not None])

    def merge(self, other: "StreamMetrics") -> "StreamMetrics":
        return StreamMetrics(self.duration_s + other.duration_s, self.contact_free_s + other.contact_free_s,
                             self.false_alarm_onsets + other.false_alarm_onsets, self.outcomes + other.outcomes)


def contact_intervals(contact: np.ndarray, *, merge_gap: int = 0) -> list[tuple[int, int]]:
    """Index ranges [start, stop) of the runs of True in ``contact`` (T,); runs separated by at most
    ``merge_gap`` samples are one contact episode (a contact that chatters)."""
    padded = np.concatenate([[False], np.asarray(contact, bool), [False]])
    edges = np.flatnonzero(np.diff(padded.astype(int)))
    runs = list(zip(edges[::2].tolist(), edges[1::2].tolist()))
    merged: list[tuple[int, int]] = []
    for start, stop in runs:
        if merged and start - merged[-1][1] <= merge_gap:
            merged[-1] = (merged[-1][0], stop)
        else:
            merged.append((start, stop))
    return merged


def episodes(log: SampleLog, grace_s: float = 0.3) -> list[tuple[int, int]]:
    """Contact episodes of a log: contact intervals with gaps shorter than ``grace_s`` merged."""
    step = float(np.median(np.diff(log.t))) if len(log) > 1 else 1.0
    return contact_intervals(log.contact, merge_gap=int(round(grace_s / step)))


def alarm_onsets(collision: np.ndarray) -> np.ndarray:
    """Indices where ``collision`` (T,) turns True."""
    collision = np.asarray(collision, bool)
    return np.flatnonzero(collision & ~np.concatenate([[False], collision[:-1]]))


def score_stream(log: SampleLog, decisions: list[Decision], *, grace_s: float = 0.3,
                 force_window_s: float = 0.1, robot=None) -> StreamMetrics:
    """Compare decisions with the ground truth of ``log``.

    Contact intervals less than ``grace_s`` apart are one contact (a chattering contact). An alarm onset
    inside a contact (or up to ``grace_s`` after it) belongs to that contact; any other is
    a false alarm (fault decisions included). A contact is detected by an alarm during it; its delay
    runs from contact onset to the first alarm. Isolation uses the link estimated at the last alarm in
    the ``force_window_s`` after detection (the estimate once the residual has settled), and so does the
    force-magnitude error ||F̂| − |F|| / |F|; the force error is the median of |F̂ − F| / |F| over the
    alarms in that window.
    """
    if log.contact is None:
        raise InputError("log: has no ground truth (contact)")
    if len(decisions) != len(log):
        raise InputError(f"decisions: {len(decisions)} for {len(log)} samples")
    t = log.t
    collision = np.array([d.collision for d in decisions])
    owned = np.zeros(len(log), bool)
    outcomes = []
    for start, stop in episodes(log, grace_s):
        end_t = t[stop - 1]
        grace_stop = int(np.searchsorted(t, end_t + grace_s, side="right"))
        owned[start:grace_stop] = True
        hits = np.flatnonzero(collision[start:stop])
        truth_force = log.force[start:stop]
        if hits.size:
            first = start + hits[0]
            window = [i for i in range(first, stop) if collision[i] and t[i] <= t[first] + force_window_s
                      and decisions[i].force is not None]
            link_name = decisions[window[-1]].link if window else decisions[first].link
            link_est = None if link_name is None else _link_index(link_name, robot)
            errors = [np.linalg.norm(decisions[i].force - log.force[i]) / max(np.linalg.norm(log.force[i]), 1e-9)
                      for i in window]
            magnitude_error = None
            if window:
                last = window[-1]
                true_magnitude = max(float(np.linalg.norm(log.force[last])), 1e-9)
                magnitude_error = abs(float(np.linalg.norm(decisions[last].force)) - true_magnitude) / true_magnitude
            outcomes.append(ContactOutcome(t[start], end_t, int(log.link[start]),
                                           float(np.linalg.norm(truth_force, axis=1).max()), True,
                                           float(t[first] - t[start]), link_est,
                                           float(np.median(errors)) if errors else None, magnitude_error))
        else:
            outcomes.append(ContactOutcome(t[start], end_t, int(log.link[start]),
                                           float(np.linalg.norm(truth_force, axis=1).max()), False, None, None, None))
    false_onsets = int(np.sum(~owned[alarm_onsets(collision)]))
    dt = np.diff(t, append=t[-1])
    return StreamMetrics(duration_s=log.duration, contact_free_s=float(np.sum(dt[~owned])),
                         false_alarm_onsets=false_onsets, outcomes=outcomes)


def _link_index(name: str, robot) -> int | None:
    if robot is None:
        return None
    return robot.link_names.index(name)
