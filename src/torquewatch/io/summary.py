"""What a recording holds (``torquewatch info FILE``): a ROS 1 bag, a ROS 2 bag (folder) or an ``.npz`` log —
topics with their message types and counts, the joint-state topic a replay would read, its joints, duration,
median rate and largest gaps, and the known robots whose joints it carries."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..samples import InputError

__all__ = ["is_recording", "describe_recording", "recording_joint_names"]

#: how many of the largest gaps (s) between joint states the summary lists
GAPS_LISTED = 3


def is_recording(path: str | Path) -> bool:
    """A ``.bag`` file, a ROS 2 bag folder (``metadata.yaml``) or an ``.npz`` log."""
    path = Path(path)
    return path.suffix in (".bag", ".npz") or (path.is_dir() and (path / "metadata.yaml").exists())


def _timing(t: np.ndarray) -> dict:
    t = np.asarray(t, dtype=float)
    if len(t) < 2:
        return {"duration_s": 0.0, "rate_hz": None, "largest_gaps_s": []}
    dt = np.diff(t)
    positive = dt[dt > 0]
    largest = np.sort(dt)[::-1][:GAPS_LISTED]
    return {"duration_s": float(t[-1] - t[0]), "rate_hz": float(1.0 / np.median(positive)) if len(positive) else None,
            "largest_gaps_s": [float(g) for g in largest]}


def _bag_joint_states(path: Path, *, names_only: bool = False) -> tuple[list[dict], str | None, tuple[str, ...],
                                                                       np.ndarray]:
    """(topics, the joint-state topic carrying the most joints, its joint names, its receive times s);
    ``names_only``: stop reading once every joint-state topic has shown its names (counts and times partial)."""
    from .bags import JOINT_STATE_TYPE, _messages, typestore

    store = typestore()
    connections, iterate, deserialize, _note = _messages(path, store)
    counts: dict[str, int] = {}
    types = dict(connections)
    names_by_topic: dict[str, tuple[str, ...]] = {}
    times: dict[str, list[float]] = {}
    states = {topic for topic, msgtype in connections if msgtype == JOINT_STATE_TYPE}
    for message in iterate({topic for topic, _ in connections}):
        counts[message.topic] = counts.get(message.topic, 0) + 1
        if message.topic in states:
            times.setdefault(message.topic, []).append(message.timestamp * 1e-9)
            if message.topic not in names_by_topic:
                names_by_topic[message.topic] = tuple(deserialize(message.raw, message.msgtype).name)
                if names_only and len(names_by_topic) == len(states):
                    break
    topics = [{"topic": topic, "type": types[topic], "messages": counts.get(topic, 0)} for topic in sorted(types)]
    if not names_by_topic:
        return topics, None, (), np.zeros(0)
    widest = max(len(names) for names in names_by_topic.values())
    if names_only and sum(len(names) == widest for names in names_by_topic.values()) > 1:
        return _bag_joint_states(path)  # a tie is broken by the message counts: read them all
    chosen = max(names_by_topic, key=lambda topic: (len(names_by_topic[topic]), counts.get(topic, 0)))
    return topics, chosen, names_by_topic[chosen], np.array(times[chosen])


def recording_joint_names(path: str | Path) -> tuple[str, ...]:
    """The joints a recording carries (a bag: those of its joint-state topic with the most joints)."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"{'log' if path.suffix == '.npz' else 'bag'}: no such file {str(path)!r}")
    if path.suffix == ".npz":
        from .logs import read_log

        log, _ = read_log(path)
        return tuple(log.joint_names)
    _, _, names, _ = _bag_joint_states(path, names_only=True)  # (the caller reads the bag itself next)
    return names


def describe_recording(path: str | Path) -> dict:
    """The summary of a recording (see the module docstring); ``robots``: the known robots whose joints it
    carries (by name)."""
    from ..model import robots_matching

    path = Path(path)
    if not path.exists():
        raise InputError(f"{'log' if path.suffix == '.npz' else 'bag'}: no such file {str(path)!r}")
    if path.suffix == ".npz":
        from .logs import read_log

        log, meta = read_log(path)
        names = tuple(log.joint_names)
        result = {"file": str(path), "kind": "npz log", "topics": None, "joint_states_topic": None,
                  "joints": list(names), "samples": int(len(log.t)), **_timing(log.t),
                  "contact_samples": int(np.count_nonzero(log.contact)) if log.contact is not None else None}
    else:
        topics, chosen, names, times = _bag_joint_states(path)
        kind = "ROS 1 bag" if path.is_file() else "ROS 2 bag"
        result = {"file": str(path), "kind": kind, "topics": topics, "joint_states_topic": chosen,
                  "joints": list(names), "samples": int(len(times)), **_timing(times)}
    result["robots"] = robots_matching(names)
    return result
