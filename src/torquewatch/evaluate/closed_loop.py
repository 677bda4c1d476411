"""Where detection meets simulation: a detector's :class:`torquewatch.monitor.Monitor` in the simulated arm's loop
(``run_moves`` / ``simulate_scenario``'s ``in_loop``). The simulator itself knows no detector."""

from __future__ import annotations

from typing import Callable

from ..monitor import Monitor
from ..reaction import Reaction

__all__ = ["monitor_in_loop"]


def monitor_in_loop(detector, reaction: Reaction | None = None, *, halt: bool = True) -> Callable:
    """``in_loop`` for :func:`torquewatch.sim.run_moves`: the detector's monitor, keeping its decisions, reacting to
    its first alarm with ``reaction`` (default: halt) when ``halt``; the controller's gravity model is known to it as
    on Baxter (``/robot/limb/<arm>/gravity_compensation_torques``): the simulated servo's feed-forward."""

    def build(sim) -> Monitor:
        return Monitor(detector, halt=halt, reaction=reaction, keep_decisions=True,
                       controller_gravity=sim.feedforward_torque)

    return build
