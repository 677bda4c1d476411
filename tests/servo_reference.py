"""The simulated servo and sensors as they were in Python, one physics step per call: the reference the
compiled loop (torquewatch.sim._servo) is tested against, sample for sample. Kept verbatim from the
simulator before the loop was compiled; it runs on an ArmSimulator's own state."""

from __future__ import annotations

import math

import mujoco
import numpy as np

from torquewatch.samples import Sample
from torquewatch.sim.simulator import CONTACT_ON_N, ArmSimulator


class PythonServo:
    """Steps ``sim`` in Python (its setpoints, mode, integral, forces and noise generator are the simulator's);
    its own copies of the sensor drift and noise stream, drawn one sample at a time as before."""

    def __init__(self, sim: ArmSimulator) -> None:
        self.sim = sim
        cfg = sim.config
        self.drift = sim._drift.copy()  # its initial value: build the reference before the run starts
        self.noise = np.random.default_rng([cfg.seed, 2])
        self.jacp = np.zeros((3, sim.model.nv))

    def apply_forces(self) -> None:
        sim = self.sim
        qfrc = sim.data.qfrc_applied
        qfrc[:] = 0.0
        for joint in sim.spring_joints:
            qfrc[joint] = sim.true_spring.torque(sim.data.qpos[joint])
        if not sim._forces:
            return
        sim._forces = [f for f in sim._forces if sim.t < f.until]
        sim._force_table = None
        for source in sim._forces:
            point = sim._point_world(source.body, source.point_local)
            if source.anchor is not None:
                mujoco.mj_jac(sim.model, sim.data, self.jacp, None, point, source.body)
                velocity = self.jacp @ sim.data.qvel
                offset = point - source.anchor
                distance = float(np.linalg.norm(offset))
                if distance <= source.slack:
                    force = np.zeros(3)
                else:
                    force = -source.stiffness * (distance - source.slack) * offset / distance \
                        - source.damping * velocity
                magnitude = np.linalg.norm(force)
                if magnitude > source.max_force:
                    force *= source.max_force / magnitude
            else:
                force = source.force
            source.last_force, source.last_point = force, point
            source.touching = source.touching or float(np.linalg.norm(force)) > CONTACT_ON_N
            mujoco.mj_applyFT(sim.model, sim.data, force, np.zeros(3), point, source.body, qfrc)

    def step(self) -> None:
        sim = self.sim
        nq = sim.robot.nq
        setpoint = sim._setpoints[min(sim._setpoint_index, len(sim._setpoints) - 1)]
        q = sim.data.qpos
        integral = sim._integral
        if sim._ki_on:
            integral += sim._ki_dt * (setpoint - q)
            np.minimum(integral, sim._integral_limit, out=integral)
            np.maximum(integral, -sim._integral_limit, out=integral)
        if sim.mode == "position":
            sim.data.ctrl[:nq] = setpoint
            sim.data.ctrl[nq:] = sim.feedforward_torque(q) + integral
        elif sim.mode == "torque":
            sim.data.ctrl[nq:] = sim.feedforward_torque(q) + sim._torque_command
        else:
            sim.data.ctrl[:] = 0.0
        sim._setpoint_index += 1
        self.apply_forces()
        mujoco.mj_step(sim.model, sim.data)
        sim._step += 1

    def advance(self):
        for _ in range(self.sim._steps_per_sample):
            self.step()
        return self.measure()

    def measure(self):
        sim = self.sim
        cfg = sim.config
        mujoco.mj_forward(sim.model, sim.data)
        q = sim.data.qpos.copy()
        if cfg.encoder_resolution > 0:
            q = np.round(q / cfg.encoder_resolution) * cfg.encoder_resolution
        qd = sim.data.qvel + self.noise.normal(scale=cfg.velocity_noise, size=sim.robot.nq)
        if cfg.torque_drift_std > 0:
            decay = math.exp(-1.0 / (cfg.rate_hz * cfg.drift_time))
            self.drift = decay * self.drift + cfg.torque_drift_std * math.sqrt(1.0 - decay * decay) * \
                self.noise.normal(size=sim.robot.nq)
        tau = (sim.data.qfrc_actuator + sim.torque_offset + self.drift
               + self.noise.normal(scale=cfg.torque_noise, size=sim.robot.nq))
        sample = Sample(t=sim.t, q=q, qd=qd, tau=tau, q_cmd=sim.q_cmd.copy())
        sim._last_sample = sample
        return sample, sim._truth()
