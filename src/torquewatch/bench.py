"""Benchmarks: our batched kernels against a Python loop over Pinocchio, timed in the same run.

These machines are noisy, so every figure is a ratio against a reference measured alongside it:
our call and the reference are timed in alternation and each takes the minimum over its repeats.
"""

from __future__ import annotations

import platform
import time
from dataclasses import asdict, dataclass
from typing import Callable, Iterable

import numpy as np

from .model import Robot

__all__ = ["BenchResult", "run_benchmarks", "benchmark_sizes", "cpu_description", "register_benchmark",
           "detector_stream", "physics_fractions", "LIVE_BENCHMARKS", "run_live_benchmark"]

SIZES = (100, 1000, 10000)


@dataclass(frozen=True)
class BenchResult:
    kernel: str
    n: int
    us: float
    pinocchio_loop_us: float
    speedup_vs_pinocchio_loop: float

    def as_dict(self) -> dict:
        row = asdict(self)
        if self.kernel in ("simulate", "mujoco_step"):  # n physics steps of 1 ms: simulated time over wall time
            row["real_time_factor"] = self.n * 1e3 / self.us
        return row


def physics_fractions(results: Iterable[BenchResult]) -> dict[int, float]:
    """Per size n, ``simulate``'s speed as a fraction of MuJoCo's own ``mj_step`` on the same model (1: the servo,
    sensors and contacts cost nothing beside the physics). Both rows are ratios against the same Python reference
    timed alongside each, so the fraction is their speed-ups' ratio: the machine's drift between the two cancels."""
    rows = {(r.kernel, r.n): r for r in results}
    return {n: rows["simulate", n].speedup_vs_pinocchio_loop / rows["mujoco_step", n].speedup_vs_pinocchio_loop
            for kernel, n in rows if kernel == "simulate" and ("mujoco_step", n) in rows}


# A benchmark builds, for (robot, n, rng), a pair of zero-argument callables (ours, reference)
# that do the same work; `n` is the batch size (configurations or particles).
BenchFactory = Callable[[Robot, int, np.random.Generator], tuple[Callable[[], object], Callable[[], object]]]
_BENCHMARKS: dict[str, BenchFactory] = {}
_FIXED_SIZES: dict[str, tuple[int, ...]] = {}


def register_benchmark(name: str, *, sizes: tuple[int, ...] | None = None) -> Callable[[BenchFactory], BenchFactory]:
    """Register a benchmark factory under ``name`` (detectors and the simulator add theirs); ``sizes`` fixes the
    sizes it runs at whatever the caller asks (a per-sample detector update has no batch: ``(1,)``)."""

    def decorate(factory: BenchFactory) -> BenchFactory:
        _BENCHMARKS[name] = factory
        if sizes is not None:
            _FIXED_SIZES[name] = tuple(sizes)
        return factory

    return decorate


@register_benchmark("gravity")
def _bench_gravity(robot: Robot, n: int, rng: np.random.Generator):
    import pinocchio as pin

    q = robot.random_configuration(n, rng)
    model = robot.pin_model
    data = model.createData()

    def reference() -> None:
        for row in q:
            pin.computeGeneralizedGravity(model, data, row)

    return (lambda: robot.gravity(q)), reference


@register_benchmark("inverse_dynamics")
def _bench_inverse_dynamics(robot: Robot, n: int, rng: np.random.Generator):
    import pinocchio as pin

    q = robot.random_configuration(n, rng)
    qd = rng.normal(size=q.shape)
    qdd = rng.normal(size=q.shape)
    model = robot.pin_model
    data = model.createData()

    def reference() -> None:
        for a, b, c in zip(q, qd, qdd):
            pin.rnea(model, data, a, b, c)

    return (lambda: robot.inverse_dynamics(q, qd, qdd)), reference


def detector_stream(robot: Robot, rng: np.random.Generator):
    """A moving arm's samples for per-sample detector benchmarks: the simulated arm (100 Hz) on a round trip from
    rest at its neutral pose to a random target and back to rest, replayed in a loop with advancing time stamps
    (the loop closes at rest); returns next_sample() -> Sample."""
    from .samples import Sample
    from .sim import ArmSimulator, SimConfig, random_targets

    start = robot.named_poses.get("neutral", robot.named_poses["mid_range"])
    # the arm as modelled (no spring, no model error): the detectors stay below their thresholds, as in use
    sim = ArmSimulator(robot, SimConfig(seed=int(rng.integers(1 << 30)), spring=None, model_error=0.0),
                       start=start)
    samples = []
    for target in (random_targets(robot, rng, 1, start=start, amplitude=0.3)[0], start):
        sim.command(target)
        while sim.moving:
            samples.append(sim.advance()[0])
        samples.extend(sim.advance()[0] for _ in range(int(0.5 * sim.config.rate_hz)))
    period = 1.0 / sim.config.rate_hz
    state = {"k": 0}

    def next_sample() -> Sample:
        k = state["k"]
        state["k"] = k + 1
        base = samples[k % len(samples)]
        return Sample(t=k * period, q=base.q, qd=base.qd, tau=base.tau, q_cmd=base.q_cmd)

    return next_sample


def _time_call(fn: Callable[[], object], budget_s: float) -> float:
    """Seconds per call: calls are grouped so one group lasts about ``budget_s``."""
    start = time.perf_counter()
    fn()
    once = max(time.perf_counter() - start, 1e-7)
    number = max(1, int(budget_s / once))
    start = time.perf_counter()
    for _ in range(number):
        fn()
    return (time.perf_counter() - start) / number


def _compare(ours: Callable[[], object], reference: Callable[[], object], repeats: int,
             budget_s: float) -> tuple[float, float]:
    ours()  # warm up
    reference()
    best_ours, best_ref = np.inf, np.inf
    for _ in range(repeats):
        best_ours = min(best_ours, _time_call(ours, budget_s))
        best_ref = min(best_ref, _time_call(reference, budget_s))
    return best_ours, best_ref


# -- the benchmarks, all declared here: kernels above, detector updates and the simulator below ------------------
from .detect.dynamics_pf import ContactLocator, reference_update  # noqa: E402  (bench sits above detect and sim)
from .detect.filters import lowpass_gain  # noqa: E402
from .detect.momentum_observer import MomentumObserver  # noqa: E402
from .detect.residual import TorqueResidual  # noqa: E402
from .detect.seed_pf import SeedParticleFilter, reference_step  # noqa: E402
from .samples import Sample  # noqa: E402


# -- seed_pf
@register_benchmark("seed_pf_update")
def _bench_seed_pf(robot, n: int, rng: np.random.Generator):
    q = robot.named_poses.get("neutral", robot.named_poses["mid_range"])
    tau = robot.gravity(q) + rng.normal(scale=0.5, size=robot.nq)
    detector = SeedParticleFilter(robot, n_particles=n, settle_time=0.0)
    t = [0.0]

    def ours() -> None:
        t[0] += 0.01
        detector.update(Sample(t=t[0], q=q, qd=np.zeros(robot.nq), tau=tau))

    model = robot.pin_model
    data = model.createData()
    step = [0]

    def reference() -> None:
        step[0] += 1
        reference_step(model, data, q, tau, sigma_q=0.0087, sigma_tau=0.5, n_particles=n, seed=0, step=step[0])

    ours()
    return ours, reference


# -- momentum_observer
@register_benchmark("momentum_observer_update", sizes=(1,))
def _bench_momentum_observer(robot, n: int, rng: np.random.Generator):
    """One sample of a moving arm (``update``: checks, observer, thresholds, the decision); reference: the
    observer's own arithmetic on Pinocchio (CRBA, Coriolis matrix, gravity) in a Python loop."""
    import pinocchio as pin

    next_sample = detector_stream(robot, rng)
    detector = MomentumObserver(robot, threshold_nm=5.0)  # above this stream's unmodelled friction: no alarm
    model = robot.pin_model
    data = model.createData()
    state = {"p": np.zeros(robot.nq), "beta": np.zeros(robot.nq), "r": np.zeros(robot.nq)}
    gain, dt = detector.params["gain"], 0.01

    def reference() -> None:
        sample = next_sample()
        q, qd = sample.q, sample.qd
        mass = pin.crba(model, data, q)
        mass = np.triu(mass) + np.triu(mass, 1).T
        momentum = mass @ qd
        beta = sample.tau + pin.computeCoriolisMatrix(model, data, q, qd).T @ qd \
            - pin.computeGeneralizedGravity(model, data, q) - robot.damping * qd
        a = 1.0 - np.exp(-gain * dt)
        state["r"] += a * ((momentum - state["p"]) / dt - 0.5 * (beta + state["beta"]) - state["r"])
        state["p"], state["beta"] = momentum, beta
        bool(np.any(np.abs(state["r"]) > 2.5))

    return (lambda: detector.update(next_sample())), reference


# -- dynamics_pf
@register_benchmark("dynamics_pf_update")
def _bench_dynamics_pf(robot, n: int, rng: np.random.Generator):
    from .detect.contact import ContactFitSettings

    q = robot.named_poses.get("neutral", robot.named_poses["mid_range"])
    measured = rng.normal(scale=2.0, size=robot.nq)
    sigma = np.full(robot.nq, 0.5)
    locator = ContactLocator(robot, n_particles=n)
    locator.update(q, measured, sigma)

    def ours() -> None:  # the update and its estimate
        locator.update(q, measured, sigma)

    link, point = locator.particles
    settings = ContactFitSettings()
    step = [0]

    def reference() -> None:
        step[0] += 1
        reference_update(robot, q, measured, sigma, link, point, diffusion=0.01, birth_fraction=0.1,
                         settings=settings, seed=0, step=step[0])

    return ours, reference


# -- residual
@register_benchmark("residual_update", sizes=(1,))
def _bench_residual(robot, n: int, rng: np.random.Generator):
    """One sample of a moving arm (``update``: checks, filters, inverse dynamics, thresholds, the decision);
    reference: the same filters and Pinocchio's RNEA in a Python loop."""
    import pinocchio as pin

    next_sample = detector_stream(robot, rng)
    detector = TorqueResidual(robot, threshold_nm=5.0)  # above this stream's unmodelled friction: no alarm
    model = robot.pin_model
    data = model.createData()
    first = next_sample()
    state = {"qd": first.qd.copy(), "qdd": np.zeros(robot.nq), "tau": first.tau.copy()}
    a, dt = lowpass_gain(detector.params["cutoff_hz"], 0.01), 0.01

    def reference() -> None:
        sample = next_sample()
        qd_prev = state["qd"]
        state["qd"] = qd_prev + a * (sample.qd - qd_prev)
        state["qdd"] += a * ((state["qd"] - qd_prev) / dt - state["qdd"])
        state["tau"] += a * (sample.tau - state["tau"])
        predicted = pin.rnea(model, data, sample.q, state["qd"], state["qdd"]) + robot.damping * state["qd"]
        bool(np.any(np.abs(predicted - state["tau"]) > 2.5))

    return (lambda: detector.update(next_sample())), reference


def moving_simulator(robot: Robot, rng: np.random.Generator):
    from .sim import ArmSimulator, SimConfig, random_targets

    start = robot.named_poses.get("neutral", robot.named_poses["mid_range"])
    target = random_targets(robot, rng, 1, start=start)[0]
    config = SimConfig(seed=int(rng.integers(1 << 30)))
    return ArmSimulator(robot, config, start=start), start, target

@register_benchmark("mujoco_step")
def _bench_mujoco_step(robot: Robot, n: int, rng: np.random.Generator):
    """MuJoCo's own ``mj_step``, n steps in one call on the simulator's mjModel/mjData during a move (the servo's
    actuators, the joints' friction loss): the physics' limit for ``simulate``; reference as for simulate."""
    import mujoco

    sim, start, target = moving_simulator(robot, rng)
    sim.command(target)
    sim.advance()
    state = np.empty(mujoco.mj_stateSize(sim.model, mujoco.mjtState.mjSTATE_INTEGRATION))
    mujoco.mj_getState(sim.model, sim.data, state, mujoco.mjtState.mjSTATE_INTEGRATION)

    def ours() -> None:  # every call from the same state (a move in progress), n steps in one call
        mujoco.mj_setState(sim.model, sim.data, state, mujoco.mjtState.mjSTATE_INTEGRATION)
        mujoco.mj_step(sim.model, sim.data, nstep=n)

    return ours, _aba_reference(robot, sim, start, target, n)

@register_benchmark("simulate")
def _bench_simulate(robot: Robot, n: int, rng: np.random.Generator):
    """n physics steps (1 kHz, Baxter-like servo, a move in progress, samples at 100 Hz); reference: the
    same servo loop integrated with Pinocchio's ABA (semi-implicit Euler) in Python."""
    sim, start, target = moving_simulator(robot, rng)
    targets = [target, start]

    def ours() -> None:  # the simulator is built once; every call commands the next move
        sim.command(targets[0])
        targets.reverse()
        for _ in range(n // sim._steps_per_sample):
            sim.advance()

    return ours, _aba_reference(robot, sim, start, target, n)

def _aba_reference(robot: Robot, sim, start: np.ndarray, target: np.ndarray, n: int):
    import pinocchio as pin

    config = sim.config
    model = robot.pin_model
    data = model.createData()
    gains = sim.gains
    dt = 1.0 / config.physics_hz

    def reference() -> None:
        q, v = start.copy(), np.zeros(robot.nq)
        for k in range(n):
            setpoint = start + (target - start) * min(1.0, k * dt / 3.0)
            tau = (gains.kp * (setpoint - q) - gains.kv * v + pin.computeGeneralizedGravity(model, data, q))
            a = pin.aba(model, data, q, v, tau - robot.damping * v)
            v = v + dt * a
            q = q + dt * v

    return reference


def benchmark_sizes(name: str, sizes: Iterable[int] = SIZES) -> tuple[int, ...]:
    """The sizes ``name`` runs at when ``sizes`` are asked (a per-sample benchmark has its own: ``(1,)``)."""
    return _FIXED_SIZES.get(name, tuple(sizes))


def available_benchmarks() -> list[str]:
    """Names of the benchmarks (all declared in this module)."""
    return list(_BENCHMARKS)


def run_benchmarks(robot: Robot, *, kernels: Iterable[str] | None = None, sizes: Iterable[int] = SIZES,
                   quick: bool = False, seed: int = 0,
                   progress: Callable[[str, int], None] | None = None) -> list[BenchResult]:
    """Time each kernel at each size against its Pinocchio-loop reference.

    ``quick`` uses fewer and shorter repeats (a smoke test; ratios are noisier).
    """
    known = available_benchmarks()  # imports the modules that register theirs
    names = list(kernels) if kernels is not None else known
    unknown = [k for k in names if k not in _BENCHMARKS]
    if unknown:
        from .samples import InputError

        raise InputError(f"kernel: unknown benchmark(s) {', '.join(unknown)}; known: {', '.join(_BENCHMARKS)}")
    repeats, budget = (2, 0.01) if quick else (7, 0.05)
    rng = np.random.default_rng(seed)
    results = []
    sizes = tuple(sizes)
    for name in names:
        for n in benchmark_sizes(name, sizes):
            if progress:
                progress(name, n)
            ours, reference = _BENCHMARKS[name](robot, n, rng)
            t_ours, t_ref = _compare(ours, reference, repeats, budget)
            results.append(BenchResult(name, n, t_ours * 1e6, t_ref * 1e6, t_ref / t_ours))
    return results


#: benchmarks that run the live system rather than a kernel: name -> "module:function" (declared here, run by
#: ``torquewatch bench --ros2-live S``; they need their middleware, imported only when run)
LIVE_BENCHMARKS = {"ros2_live": "torquewatch.ros.live_bench:run_live_benchmark"}


def run_live_benchmark(name: str, **options) -> dict:
    """Run the live benchmark ``name`` of :data:`LIVE_BENCHMARKS` with its ``options``."""
    import importlib

    module, function = LIVE_BENCHMARKS[name].split(":")
    return getattr(importlib.import_module(module), function)(**options)


def cpu_description() -> str:
    """The CPU model and its widest SIMD extension, e.g. ``Intel Xeon (AVX-512), 2 cores``."""
    import os

    model, flags = platform.processor() or platform.machine(), set()
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as handle:
            for line in handle:
                if line.startswith("model name") and model in ("", platform.machine(), platform.processor()):
                    model = line.split(":", 1)[1].strip()
                elif line.startswith("flags"):
                    flags = set(line.split(":", 1)[1].split())
    except OSError:
        pass
    simd = "AVX-512" if "avx512f" in flags else "AVX2" if "avx2" in flags else "SSE" if flags else "unknown SIMD"
    return f"{model} ({simd}), {os.cpu_count()} cores"


def first_call_seconds(robot_name: str = "baxter_left") -> float:
    """Wall time (s) of ``import torquewatch``, ``load_robot`` and a first gravity call, in a new process."""
    import subprocess
    import sys

    code = ("import time; t = time.perf_counter(); import numpy as np; import torquewatch as tw; "
            f"robot = tw.load_robot({robot_name!r}); robot.gravity(np.zeros((1000, robot.nq))); "
            "print(time.perf_counter() - t)")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return float(result.stdout.strip())
