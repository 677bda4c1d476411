"""The ``torquewatch`` command line (typer). It parses arguments and calls the library; results go
to stdout (``--json``) or ``--out``, logs to stderr, and library errors exit 1 with one line."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path
from typing import Optional

import typer
from rich.console import Console
from rich.table import Table as _RichTable


class Table(_RichTable):
    """rich's Table with cells that wrap instead of ending in an ellipsis: every name stays whole at 80 columns,
    and the table is at least as wide as its title (up to the terminal's width), so the title is not broken."""

    def __init__(self, *args, **kwargs) -> None:
        title = kwargs.get("title")
        if isinstance(title, str) and "min_width" not in kwargs:
            kwargs["min_width"] = len(title) + 4
        super().__init__(*args, **kwargs)

    def add_column(self, *args, **kwargs) -> None:
        kwargs.setdefault("overflow", "fold")
        super().add_column(*args, **kwargs)

    def _calculate_column_widths(self, console, options) -> list[int]:
        # rich shrinks the widest wrapping columns below their min_width and then grows them back to it, one
        # character past the terminal (its right border lost): take the excess from wrapping columns above their
        # minimum (columns that do not wrap, or have a fixed width, stay as rich sets them)
        widths = super()._calculate_column_widths(console, options)
        floors = [(column.min_width or 1) + self._get_padding_width(column._index) for column in self.columns]
        wrapping = [not column.no_wrap and column.width is None for column in self.columns]
        excess = sum(widths) - options.max_width
        while excess > 0:
            above = [k for k, (w, f) in enumerate(zip(widths, floors)) if w > f and wrapping[k]]
            if not above:
                break
            widest = max(above, key=lambda k: widths[k] - floors[k])
            widths[widest] -= 1
            excess -= 1
        return widths


def _common_prefix(names) -> str:
    """The prefix all ``names`` share, up to and including its last ``_`` (``left_`` for Baxter's left arm's joints
    and links); "" when there is none or a name would be left empty."""
    names = list(names)
    if len(names) < 2:
        return ""
    prefix = os.path.commonprefix(names)
    prefix = prefix[: prefix.rfind("_") + 1]
    return prefix if prefix and all(len(n) > len(prefix) for n in names) else ""


def _drop_prefix(name: str, prefix: str) -> str:
    return name[len(prefix):] if prefix and name.startswith(prefix) else name


def _number_column(table: "Table", header: str, values) -> None:
    """A right-aligned column whose numbers are never cut nor wrapped (its header may wrap between words, never
    inside one)."""
    width = max([*(len(v) for v in values), *(len(word) for word in header.split())])
    table.add_column(header, justify="right", min_width=width, overflow="fold")


def _score_text(score: float | None) -> str:
    """A detector's score (its ratio to the collision level) in a table: two decimals, "—" when there is none."""
    return "—" if score is None else f"{score:.2f}"


def _name_column(table: "Table", header: str, names) -> None:
    """A column of names that is never cut nor wrapped: as wide as its longest name (the others give way)."""
    width = max([len(header), *(len(n) for n in names)])
    table.add_column(header, no_wrap=True, min_width=width, overflow="fold")

from .samples import InputError

app = typer.Typer(add_completion=False, no_args_is_help=True,
                  help="Proprioceptive collision detection for robot arms.")
err_console = Console(stderr=True)
out_console = Console()


class _TerminateAsInterrupt:
    """While active, SIGINT and SIGTERM raise KeyboardInterrupt, so long runs end the same way for both (SIGINT
    explicitly: a process started in the background by a shell inherits it ignored). A signal that comes during
    an import is taken 50 ms later instead: an import broken off half-way (scipy's, say) made the interpreter end
    by the signal after the command had reported it, rather than with exit code 130."""

    def __enter__(self):
        import os
        import signal
        import threading

        def handler(signum, frame):
            while frame is not None:
                if frame.f_code.co_filename.startswith("<frozen importlib"):
                    threading.Timer(0.05, os.kill, (os.getpid(), signum)).start()
                    return
                frame = frame.f_back
            raise KeyboardInterrupt

        self._previous = {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)}
        return self

    def __exit__(self, *exc):
        import signal

        for sig, previous in self._previous.items():
            signal.signal(sig, previous)
        return False


def _number(value: float | None, digits: int = 1) -> str:
    return "—" if value is None else f"{value:.{digits}f}"


def _print_json(payload: dict) -> None:
    sys.stdout.write(json.dumps(payload, indent=2) + "\n")


@app.command()
def info(
    robot: str = typer.Argument("baxter_left", help="Known robot name or URDF path; or a recording (ROS 1 .bag, "
                                "ROS 2 bag folder, .npz log) to summarize."),
    base: Optional[str] = typer.Option(None, help="Base link of the chain."),
    tip: Optional[str] = typer.Option(None, help="Tip link of the chain."),
    as_json: bool = typer.Option(False, "--json", help="Print the model (or the recording's summary) as JSON."),
) -> None:
    """Show a robot model (joints, limits, link masses, gravity torques at reference poses) or summarize a
    recording (topics, joints, duration, rate, gaps, the known robots it matches)."""
    from . import _kernels
    from .io.summary import is_recording
    from .model import known_robots, load_robot

    path = Path(robot)
    if robot not in known_robots() and is_recording(path):
        _info_recording(path, as_json)
        return
    if robot not in known_robots() and path.exists() and (path.is_dir() or path.suffix.lower() not in (".urdf", ".xml")):
        raise InputError(f"info: {robot!r} is neither a URDF nor a recording (.bag, ROS 2 bag folder, .npz)")
    model = load_robot(robot, base=base, tip=tip)
    poses = model.named_poses
    gravity = {name: model.gravity(q) for name, q in poses.items()}
    kernels_line = (f"compiled kernels: {_kernels.ISA} (this CPU: {', '.join(_kernels.supported_isas())}; "
                    f"TORQUEWATCH_ISA chooses)")
    if as_json:
        _print_json({
            "isa": _kernels.ISA, "supported_isas": list(_kernels.supported_isas()),
            "robot": model.name, "nq": model.nq, "joint_names": list(model.joint_names),
            "link_names": list(model.link_names), "position_lower": model.position_lower.tolist(),
            "position_upper": model.position_upper.tolist(), "velocity_limit": model.velocity_limit.tolist(),
            "effort_limit": model.effort_limit.tolist(), "damping": model.damping.tolist(),
            "link_masses": model.link_masses.tolist(), "moving_mass": float(model.link_masses.sum()),
            "poses": {name: q.tolist() for name, q in poses.items()},
            "gravity": {name: g.tolist() for name, g in gravity.items()},
        })
        return
    joint_prefix, link_prefix = _common_prefix(model.joint_names), _common_prefix(model.link_names)
    joints = [_drop_prefix(n, joint_prefix) for n in model.joint_names]
    links = [_drop_prefix(n, link_prefix) for n in model.link_names]
    dropped = sorted({p for p in (joint_prefix, link_prefix) if p})
    table = Table(title=f"{model.name}: {model.nq} joints, moving mass {model.link_masses.sum():.3f} kg"
                  + (f" (names without {', '.join(repr(p) for p in dropped)})" if dropped else ""))
    table.add_column("#", justify="right", no_wrap=True)
    _name_column(table, "joint", joints)
    _name_column(table, "link", links)
    table.add_column("mass (kg)", justify="right", no_wrap=True)
    for j in range(model.nq):
        table.add_row(str(j + 1), joints[j], links[j], f"{model.link_masses[j]:.3f}")
    out_console.print(table)
    limits = Table(title="Joint limits and damping")
    _name_column(limits, "joint", joints)
    cells = {"lower (rad)": [f"{v:.3f}" for v in model.position_lower],
             "upper (rad)": [f"{v:.3f}" for v in model.position_upper],
             "velocity (rad/s)": [f"{v:.2f}" for v in model.velocity_limit],
             "effort (N·m)": [f"{v:.1f}" for v in model.effort_limit],
             "damping (N·m·s/rad)": [f"{v:.2f}" for v in model.damping]}
    for header, values in cells.items():
        _number_column(limits, header, values)
    for j in range(model.nq):
        limits.add_row(joints[j], *(values[j] for values in cells.values()))
    out_console.print(limits)
    gtable = Table(title="Gravity torque g(q) (N·m) at reference poses (q: below)")
    _name_column(gtable, "joint", joints)
    for name in poses:
        gtable.add_column(name, justify="right")
    for j in range(model.nq):
        gtable.add_row(joints[j], *(f"{gravity[name][j]:+.3f}" for name in poses))
    out_console.print(gtable)
    for name, q in poses.items():
        out_console.print(f"{name}: q = [{', '.join(f'{v:.2f}' for v in q)}] rad", highlight=False)
    out_console.print(kernels_line)


def _info_recording(path: Path, as_json: bool) -> None:
    from .io.summary import describe_recording

    summary = describe_recording(path)
    if as_json:
        _print_json(summary)
        return
    if summary["topics"] is not None:
        table = Table(title=f"{summary['kind']} {path.name}: {len(summary['topics'])} topics")
        ros1 = summary["kind"].startswith("ROS 1")
        # a ROS 1 bag's types as ROS 1 writes them (pkg/Name); a type is a name: never folded
        types = [t["type"].replace("/msg/", "/") if ros1 else t["type"] for t in summary["topics"]]
        # a topic folds where the terminal is narrow, but keeps a width (it is the name a user looks for); a type
        # stays whole where the terminal leaves room for it and both others
        topic_width = min(12, max(len(t["topic"]) for t in summary["topics"]))
        table.add_column("topic", overflow="fold", min_width=topic_width)
        if topic_width + max(len(t) for t in types) + len("messages") + 10 <= out_console.width:
            _name_column(table, "type", types)
        else:
            table.add_column("type", overflow="fold")
        table.add_column("messages", justify="right", no_wrap=True, min_width=len("messages"))
        for topic, msgtype in zip(summary["topics"], types):
            table.add_row(topic["topic"], msgtype, str(topic["messages"]))
        out_console.print(table)
    rate = summary["rate_hz"]
    gaps = ", ".join(f"{1000 * g:.1f}" for g in summary["largest_gaps_s"]) or "—"
    lines = [f"{summary['kind']} {path}" if summary["topics"] is None else None,
             f"joint states: {summary['joint_states_topic']}" if summary["joint_states_topic"] else None,
             f"joints ({len(summary['joints'])}): {', '.join(summary['joints']) or 'none'}",
             f"{summary['samples']} samples over {summary['duration_s']:.3f} s"
             + (f", median rate {rate:.1f} Hz" if rate else "") + f"; largest gaps (ms): {gaps}",
             "known robots it matches: " + (", ".join(summary["robots"]) or "none (give --robot with a URDF)")]
    for line in lines:
        if line:
            out_console.print(line, highlight=False)


@app.command()
def bench(
    as_json: bool = typer.Option(False, "--json", help="Print results as JSON on stdout."),
    quick: bool = typer.Option(False, "--quick", help="Short repeats (a smoke test; noisier ratios)."),
    robot: str = typer.Option("baxter_left", help="Known robot name or URDF path."),
    kernel: Optional[list[str]] = typer.Option(None, help="Benchmark only these kernels (repeatable)."),
    ros2_live: Optional[float] = typer.Option(None, "--ros2-live", help="Instead: the live ROS 2 benchmark for this "
                                              "many seconds (ros2-sim's Panda at 1 kHz, the node with the default "
                                              "detector, and the transport's floor beside it)."),
) -> None:
    """Time the kernels at n = 100, 1000, 10000 against a Pinocchio loop timed in the same run."""
    from rich.progress import Progress

    from . import _kernels, bench as bench_module
    from .model import load_robot

    if ros2_live is not None:
        _bench_ros2_live(ros2_live, "panda" if robot == "baxter_left" else robot, as_json)
        return

    model = load_robot(robot)
    known = bench_module.available_benchmarks()  # imports the modules that register theirs (and their sizes)
    names = kernel or known
    with Progress(console=err_console, transient=True) as progress:
        task = progress.add_task("benchmarking", total=sum(len(bench_module.benchmark_sizes(name)) for name in names))

        def step(name: str, n: int) -> None:
            progress.update(task, advance=1, description=f"{name} n={n}")

        results = bench_module.run_benchmarks(model, kernels=names, quick=quick, progress=step)
    fractions = bench_module.physics_fractions(results)
    rows = []
    for result in results:
        row = result.as_dict()
        if result.kernel == "simulate" and result.n in fractions:
            row["fraction_of_mujoco_step"] = fractions[result.n]
        rows.append(row)
    payload = {"results": rows, "cpu": bench_module.cpu_description(), "isa": _kernels.ISA,
               "first_call_s": bench_module.first_call_seconds(robot)}
    if as_json:
        _print_json(payload)
        return
    table = Table(title=f"torquewatch bench ({payload['cpu']}; {payload['isa']} kernels; {model.name})")
    columns = ["kernel", "n", "ours (µs)", "Pinocchio loop (µs)", "speed-up"]
    real_time = any("real_time_factor" in row for row in payload["results"])  # simulate: n steps of 1 ms
    if real_time:
        columns.append("real time")
    rows = []
    for row in payload["results"]:
        cells = [row["kernel"], str(row["n"]), f"{row['us']:.1f}", f"{row['pinocchio_loop_us']:.0f}",
                 f"{row['speedup_vs_pinocchio_loop']:.1f}×"]
        if real_time:
            cells.append(f"{row['real_time_factor']:.0f}×" if "real_time_factor" in row else "")
        rows.append(cells)
    _name_column(table, "kernel", [cells[0] for cells in rows])
    for k, column in enumerate(columns[1:], 1):
        _number_column(table, column, [cells[k] for cells in rows] or [""])
    for cells in rows:
        table.add_row(*cells)
    out_console.print(table)
    for n, fraction in sorted(fractions.items()):
        out_console.print(f"simulate at n={n}: {fraction:.2f} of mujoco_step's speed (MuJoCo's own mj_step)")
    out_console.print(f"first call in a new process (import, load, gravity): {payload['first_call_s']:.2f} s")


@app.command()
def demo(
    detector: str = typer.Option("momentum_observer", help="Detector: seed_pf, residual, momentum_observer or dynamics_pf."),
    seed: int = typer.Option(0, help="Random seed (model error, moves, noise)."),
    out: Path = typer.Option(Path("demo-output"), help="Folder for summary.json, plots and logs."),
    no_calibrate: bool = typer.Option(False, "--no-calibrate", help="Skip the calibration run."),
    payload: float = typer.Option(0.0, help="Payload at the hand (kg), unknown to the detector until calibrated."),
    model_error: float = typer.Option(0.03, help="Relative error of the arm's link masses and centres of mass."),
    reaction: str = typer.Option("halt", help="After the alarm: halt (hold the measured position), retract (back "
                                 "along the path to where the arm was --retract-s before) or comply (zero-g)."),
    retract_s: float = typer.Option(0.3, help="With --reaction retract: how far back along the path (s)."),
    comply_s: Optional[float] = typer.Option(None, help="With --reaction comply: hold position again after this "
                                             "many seconds (default: until the end of the run)."),
    as_json: bool = typer.Option(False, "--json", help="Print summary.json on stdout."),
) -> None:
    """The seed's experiment in simulation: calibrate, 10 free moves, then a hand holds the arm after move 3."""
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    from .detect import detector_class
    from .evaluate.demo import expected_outcome, run_demo
    from .reaction import Reaction

    detector_class(detector)  # unknown names fail before any simulation
    policy = Reaction(reaction, retract_s=retract_s, comply_s=comply_s)
    _log_to_stderr()
    stages = ["calibration run", "run free", "run hold_after_move_3"] if not no_calibrate else \
        ["run free", "run hold_after_move_3"]
    with Progress(TextColumn("{task.description}"), BarColumn(), TextColumn("{task.percentage:>3.0f}%"),
                  TimeElapsedColumn(), console=err_console, transient=False) as progress:
        tasks = {name: progress.add_task(name, total=1.0) for name in stages}

        def report(stage: str, fraction: float) -> None:
            progress.update(tasks[stage], completed=min(fraction, 1.0))

        if no_calibrate:
            err_console.print("calibration skipped (--no-calibrate): the detector uses the nominal URDF model")
        else:
            err_console.print(f"calibrating {detector} on a separate collision-free run of the simulated arm, "
                              "as you would on your own robot")
        try:
            with _TerminateAsInterrupt():
                result = run_demo(detector=detector, seed=seed, calibrate=not no_calibrate, out=out, progress=report,
                                  payload_kg=payload, model_error=model_error, reaction=policy)
        except KeyboardInterrupt:
            progress.stop()
            err_console.print("interrupted: the demo did not finish (nothing was written)")
            raise typer.Exit(130) from None
        for task in tasks.values():
            progress.update(task, completed=1.0)
    if result.calibration is not None:
        c = result.calibration
        err_console.print(f"calibration: {c.samples} samples ({c.duration_s:.0f} s); model RMS error "
                          f"{c.rms_before_nm.max():.2f} -> {c.rms_after_nm.max():.2f} N·m (worst joint); "
                          f"thresholds for {c.false_alarms_per_hour} false alarms/h")
    summary = result.summary
    problems = expected_outcome(summary)
    if as_json:
        _print_json(summary)
    else:
        _print_demo(summary, detector, seed)
        out_console.print(f"wrote {len(result.files)} files to {out}/ (summary.json, plots, logs, detector.json)")
    if problems:
        for problem in problems:
            err_console.print(f"[bold red]unexpected:[/] {problem}", highlight=False)
        raise typer.Exit(2)
    err_console.print("as expected: no alarm in the free run; the hold was detected during move 4 and the arm "
                      + {"halt": "halted", "retract": "retracted", "comply": "complied (zero-g)"}[policy.kind])


@app.command()
def simulate(
    scenario: str = typer.Option("free", help="free, hold, push, obstacle, sweep or pick (the hand picks up a load "
                                 "and puts it down, pushes before, during and after)."),
    out: Optional[Path] = typer.Option(None, help="Log file to write (.npz, with ground truth)."),
    bag: Optional[Path] = typer.Option(None, help="ROS 1 bag to write instead (Baxter's topics, no ground truth)."),
    duration: float = typer.Option(30.0, help="Simulated time (s)."),
    seed: int = typer.Option(0, help="Random seed (moves, contacts, noise)."),
    arm_seed: int = typer.Option(0, help="Random seed of the simulated arm itself (model error, friction, spring, "
                                 "sensor offsets): keep it to record several runs of the same arm."),
    rate: float = typer.Option(100.0, help="Sample publication rate (Hz), up to 1000."),
    noise: float = typer.Option(0.5, help="Joint torque noise (N·m, standard deviation)."),
    model_error: float = typer.Option(0.03, help="Relative error of link masses and centres of mass."),
    payload: float = typer.Option(0.0, help="Unmodelled payload at the hand (kg)."),
    robot: str = typer.Option("baxter_left", help="Known robot name or URDF path."),
    pick_kg: float = typer.Option(0.5, help="With --scenario pick: the load picked up (kg)."),
    announce: str = typer.Option("none", help="With --scenario pick: what the user's program announces at the pick "
                                 "and the place (on /torquewatch/payload in a bag): none, mass or unknown."),
    as_json: bool = typer.Option(False, "--json", help="Print a summary as JSON on stdout."),
) -> None:
    """Simulate a scenario and write a sample log with ground truth (t, q, qd, tau, q_cmd, contact, link, force)."""
    from rich.progress import Progress

    from .io import write_bag, write_log
    from .model import load_robot
    from .sim import SimConfig, simulate_scenario

    if (out is None) == (bag is None):
        raise InputError("out, bag: give one of --out FILE.npz or --bag FILE.bag")
    if out is not None and out.suffix != ".npz":
        raise InputError(f"out: expected a .npz file, got {str(out)!r}")
    if bag is not None and bag.suffix != ".bag":
        raise InputError(f"bag: expected a .bag file, got {str(bag)!r}")
    if not duration > 0:
        raise InputError(f"duration: expected > 0 s, got {duration}")
    modes = {"none": "unannounced", "mass": "announced", "unknown": "unknown"}
    if announce not in modes:
        raise InputError(f"announce: expected none, mass or unknown, got {announce!r}")
    model = load_robot(robot)
    config = SimConfig(rate_hz=rate, torque_noise=noise, model_error=model_error, payload_kg=payload, seed=seed,
                       arm_seed=arm_seed)
    err_console.print(f"simulating {scenario} for {duration:g} s at {rate:g} Hz (Ctrl-C keeps the samples so far)",
                      highlight=False)
    with Progress(console=err_console, transient=True) as progress, _TerminateAsInterrupt():
        task = progress.add_task(f"simulating {scenario}", total=1.0)
        run = simulate_scenario(model, scenario, duration=duration, config=config, keep_on_interrupt=True,
                                progress=lambda t, end: progress.update(task, completed=t / end), pick_kg=pick_kg)
    if run.loads:
        import dataclasses

        from .evaluate.loads import announcements_for

        run.log = dataclasses.replace(run.log, announcements=announcements_for(modes[announce], run.loads))
    meta = {"robot": model.name, "scenario": scenario, "seed": seed, "arm_seed": arm_seed, "rate_hz": rate,
            "torque_noise": noise,
            "model_error": model_error, "payload_kg": payload,
            **({"pick_kg": pick_kg, "announce": announce} if scenario == "pick" else {})}
    if out is not None:
        write_log(out, run.log, meta=meta)
    else:
        write_bag(bag, run.log, joint_names=model.joint_names)
    target = out if out is not None else bag
    summary = {**meta, "file": str(target), "samples": len(run.log), "duration_s": run.log.duration,
               "contact_samples": int(run.log.contact.sum()), "contact_onset_t": run.contact_onset_t,
               "interrupted": run.interrupted}
    if as_json:
        _print_json(summary)
    else:
        err_console.print(f"wrote {len(run.log)} samples ({run.log.duration:.1f} s, {summary['contact_samples']} "
                          f"with contact) to {target}")
    if run.interrupted:
        err_console.print(f"interrupted at t = {run.log.duration:.2f} s: {target} holds the samples so far")
        raise typer.Exit(130)


def _load_log(path: Path, model, topic: str | None = None, task_topic: str | None = None,
              payload_states: str | None = None):
    from .io import load_samples, parse_payload_states

    if (task_topic is None) != (payload_states is None):
        raise InputError("task-topic, payload-states: give both (e.g. --task-topic /task_state --payload-states "
                         "5=unknown,4=0)")
    return load_samples(path, model.joint_names, topic=topic, task_topic=task_topic,
                        payload_states=None if payload_states is None else parse_payload_states(payload_states))


PAYLOAD_KG_HELP = ("A load the hand carries throughout (kg; its centre of mass --payload-com, default the robot's "
                   "tool point): set in the detector as Detector.set_payload does.")
PAYLOAD_COM_HELP = "The load's centre of mass X Y Z (m, in the last link's frame)."
TASK_TOPIC_HELP = ("A bag's task-state topic (std_msgs/UInt8, e.g. /task_state) whose states announce the load "
                   "(with --payload-states), in place of /torquewatch/payload.")
PAYLOAD_STATES_HELP = ("Which task states announce which load: STATE=KG or STATE=unknown, comma-separated "
                       "(e.g. 5=unknown,4=0: a load of unknown mass from state 5, none from state 4).")


def _payload_option(payload_kg: float | None, payload_com: tuple[float, float, float] | None):
    """(mass, com) of --payload-kg / --payload-com, or None."""
    if payload_kg is None:
        if payload_com is not None:
            raise InputError("payload-com: needs --payload-kg")
        return None
    return payload_kg, None if payload_com is None else list(payload_com)


def _with_announced_payload(log, payload):
    """``log`` with a load announced from its first sample (--payload-kg), before its own announcements."""
    import dataclasses

    from .samples import PayloadAnnouncement

    if payload is None:
        return log
    first = PayloadAnnouncement(float(log.t[0]), payload[0], None if payload[1] is None else tuple(payload[1]))
    return dataclasses.replace(log, announcements=(first, *[a for a in log.announcements if a.t > log.t[0]]))


@app.command()
def calibrate(
    log_files: list[Path] = typer.Argument(..., help="Collision-free logs (.npz, ROS 1 .bag or ROS 2 bag folder) of "
                                           "the robot in use: one or several trials (filters restart at each)."),
    out: Path = typer.Option(..., help="Detector configuration to write (.json)."),
    detector: str = typer.Option("momentum_observer", help="Detector: seed_pf, residual, momentum_observer or dynamics_pf."),
    false_alarms_per_hour: float = typer.Option(0.1, help="Target false-alarm rate (1/h) of the collision level."),
    contact_alarms_per_hour: Optional[float] = typer.Option(None, help="Target rate (1/h) of the contact level, "
                                                            "reported, not reacted to (default: max(10, the "
                                                            "false-alarm rate))."),
    identify: bool = typer.Option(True, help="Identify link parameters, friction, sensor offsets and springs "
                                  "before setting thresholds."),
    spring_joint: Optional[list[str]] = typer.Option(None, help="A joint with a parallel spring (repeatable; "
                                                     "default: the robot's, Baxter's s1; 'none' for none)."),
    robot: Optional[str] = typer.Option(None, help="Known robot name or URDF path (default: the known robot whose "
                                        "joints the log carries; Baxter's left arm when both arms are there)."),
    topic: Optional[str] = typer.Option(None, help="Joint-state topic of the bags (default: the first "
                                        "sensor_msgs/JointState topic carrying all the robot's joints)."),
    payload_kg: Optional[float] = typer.Option(None, help=PAYLOAD_KG_HELP),
    payload_com: Optional[tuple[float, float, float]] = typer.Option(None, help=PAYLOAD_COM_HELP),
    task_topic: Optional[str] = typer.Option(None, help=TASK_TOPIC_HELP),
    payload_states: Optional[str] = typer.Option(None, help=PAYLOAD_STATES_HELP),
    as_json: bool = typer.Option(False, "--json", help="Print the calibration as JSON on stdout."),
) -> None:
    """Calibrate a detector on collision-free trials: identified model and thresholds, saved as JSON.

    Loads the trials announce (a bag's /torquewatch/payload, or --task-topic with --payload-states; --payload-kg for
    a load carried throughout) are taken out of their torques first: the model and thresholds are the arm's alone,
    and the detector is told of loads as they come. A load announced as unknown is estimated per stretch.

    Thresholds are chosen on data the identification did not fit (cross-validation over the trials, or
    over blocks of a single trial); the reported model error is out of sample."""
    from rich.progress import Progress

    from .detect import make_detector

    _log_to_stderr()
    model = _robot_for_logs(robot, log_files)
    det = make_detector(detector, model)
    springs = None if not spring_joint else tuple(j for j in spring_joint if j.lower() != "none")
    payload = _payload_option(payload_kg, payload_com)
    try:
        with Progress(console=err_console, transient=True) as progress, _TerminateAsInterrupt():
            task = progress.add_task("reading trials", total=len(log_files))
            trials = []
            for path in log_files:
                trials.append(_with_announced_payload(_load_log(path, model, topic, task_topic, payload_states),
                                                      payload))
                progress.update(task, advance=1)
            progress.update(task, description=f"calibrating {detector} on {len(trials)} trial(s)", total=None)
            calibration = det.calibrate(trials, false_alarms_per_hour=false_alarms_per_hour,
                                        contact_alarms_per_hour=contact_alarms_per_hour, identify=identify,
                                        spring_joints=springs)
    except KeyboardInterrupt:
        err_console.print(f"interrupted: the calibration did not finish ({out} not written)", highlight=False)
        raise typer.Exit(130) from None
    if payload is not None:  # the load carried throughout stays announced in the configuration
        det.set_payload(*payload)
    det.save(out)
    if as_json:
        _print_json({"detector": detector, "config": str(out), **calibration.as_dict()})
        return
    table = Table(title=f"{detector}: {calibration.trials} trial(s), {calibration.samples} samples "
                        f"({calibration.duration_s / 60:.1f} min)")
    c = calibration
    prefix = _common_prefix(model.joint_names)
    joints = [_drop_prefix(n, prefix) for n in model.joint_names]
    if prefix:
        table.title += f"; joints without {prefix!r}"
    _name_column(table, "joint", joints)
    for column in ("noise", "nominal RMS", "fit RMS", "held-out RMS", "offset"):
        table.add_column(column + " (N·m)", justify="right", min_width=6)
    for j, name in enumerate(joints):
        table.add_row(name, f"{c.noise_nm[j]:.3f}", f"{c.rms_before_nm[j]:.2f}", f"{c.rms_in_sample_nm[j]:.3f}",
                      f"{c.rms_after_nm[j]:.3f}", f"{c.torque_offset[j]:+.2f}")
    err_console.print(table)
    if c.spring_joints:
        err_console.print(f"parallel spring modelled on {', '.join(c.spring_joints)}")
    if c.velocity_filter_s is not None:
        err_console.print(f"velocity low-pass {c.velocity_filter_s * 1000:g} ms (chosen on the held-out folds from "
                          + ", ".join(f"{float(k) * 1000:g} ms" for k in (c.velocity_filter_costs_nm or {})) + ")"
                          if c.velocity_filter_costs_nm else f"velocity low-pass {c.velocity_filter_s * 1000:g} ms")
    for load in c.loads or []:
        err_console.print(f"took a load of {load['mass_kg']:.2f} kg ({load['source']}) out of trial {load['trial'] + 1} "
                          f"({load['duration_s']:.1f} s of it)")
    err_console.print(f"thresholds for {c.false_alarms_per_hour} false alarms/h chosen on {c.folds} held-out "
                      f"fold(s); wrote {out}")


@app.command()
def replay(
    log_file: Path = typer.Argument(..., help="Log to replay: .npz, a ROS 1 .bag or a ROS 2 bag folder."),
    detector: Optional[str] = typer.Option(None, help="Detector with default parameters (default: momentum_observer)."),
    config: Optional[Path] = typer.Option(None, help="Calibrated detector configuration (from `calibrate`)."),
    robot: Optional[str] = typer.Option(None, help="Known robot name or URDF path (default: the known robot whose "
                                        "joints the log carries; Baxter's left arm when both arms are there)."),
    topic: Optional[str] = typer.Option(None, help="Joint-state topic of a bag (default: the first "
                                        "sensor_msgs/JointState topic carrying all the robot's joints)."),
    payload_kg: Optional[float] = typer.Option(None, help=PAYLOAD_KG_HELP),
    payload_com: Optional[tuple[float, float, float]] = typer.Option(None, help=PAYLOAD_COM_HELP),
    task_topic: Optional[str] = typer.Option(None, help=TASK_TOPIC_HELP),
    payload_states: Optional[str] = typer.Option(None, help=PAYLOAD_STATES_HELP),
    as_json: bool = typer.Option(False, "--json", help="Print the result as JSON on stdout."),
) -> None:
    """Run a detector over a recorded log; one detection per alarm onset, and the contact-level episodes apart.

    The load announcements the log holds (a bag's /torquewatch/payload, or --task-topic with --payload-states) are
    made as they came, so a recording replays as it ran live; each detection says what it looks like (cause:
    contact, payload or model_mismatch)."""
    import numpy as np

    from .detect import DEFAULT_DETECTOR, load_detector, make_detector

    if detector is not None and config is not None:
        raise InputError("detector, config: give one of them")
    _log_to_stderr()
    model = _robot_for_logs(robot, [log_file], config)
    log = _with_announced_payload(_load_log(log_file, model, topic, task_topic, payload_states),
                                  _payload_option(payload_kg, payload_com))
    det = load_detector(config, model) if config is not None else make_detector(detector or DEFAULT_DETECTOR, model)
    from .detect.payload import explain_cause
    from .monitor import Monitor

    monitor = Monitor(det, halt=False)
    detections, contacts, estimates = [], [], []
    open_contact = None
    pending = list(log.announcements)
    last = None
    for i, sample in enumerate(log.samples()):
        while pending and pending[0].t <= sample.t:
            det.announce(pending.pop(0))
        step = monitor.step(sample)
        d = step.decision
        if d.payload is not None and d.payload.source == "estimated" and d.payload is not last:
            estimates.append({**d.payload.as_dict(), "stamp": float(log.t[i]), "t": float(log.t[i] - log.t[0])})
        last = d.payload
        if detections and d.collision and d.cause is not None and "cause" in detections[-1] \
                and detections[-1].get("_open"):  # the diagnosis as the alarm goes on
            detections[-1].update(cause=d.cause, payload_kg=None if d.cause != "payload" or d.payload is None
                                  else float(d.payload.mass_kg), diagnosis=explain_cause(d.cause, d.payload))
        if detections and not d.collision:
            detections[-1].pop("_open", None)
        if step.contact_onset:
            open_contact = {"stamp": float(log.t[i]), "t": float(log.t[i] - log.t[0]), "duration_s": 0.0,
                            "reached_collision": False}
            contacts.append(open_contact)
        if open_contact is not None:
            if d.level == "none":
                open_contact = None
            else:
                open_contact["duration_s"] = float(log.t[i] - open_contact["stamp"])
                open_contact["reached_collision"] |= d.collision
        if not step.onset:
            continue
        if detections:
            detections[-1].pop("_open", None)
        detections.append({"stamp": float(log.t[i]), "t": float(log.t[i] - log.t[0]), "link": d.link,
                           "force": None if d.force is None else [float(v) for v in d.force],
                           "score": None if not np.isfinite(d.score) else float(d.score),
                           "cause": d.cause, "payload_kg": None, "diagnosis": explain_cause(d.cause, d.payload),
                           "_open": True, **({"fault": d.fault} if d.fault else {})})
    for detection in detections:
        detection.pop("_open", None)
    result = {"detector": det.kind, "samples": len(log), "duration_s": log.duration,
              "first_detection_stamp": detections[0]["stamp"] if detections else None, "detections": detections,
              "contacts": contacts, "announcements": len(log.announcements), "payload_estimates": estimates}
    if as_json:
        _print_json(result)
        return
    table = Table(title=f"{det.kind} over {log_file} ({len(log)} samples, {log.duration:.1f} s)")
    shown_links = [d["link"] or (d.get("fault") or "—") for d in detections]
    link_prefix = _common_prefix(model.link_names)
    table.add_column("t (s)", justify="right", no_wrap=True)
    _name_column(table, "link" + (f" (without {link_prefix!r})" if link_prefix else ""),
                 [_drop_prefix(n, link_prefix) for n in shown_links] or ["—"])
    table.add_column("|F| (N)", justify="right")
    table.add_column("score", justify="right")
    table.add_column("cause")
    for d in detections:
        force = "—" if d["force"] is None else f"{np.linalg.norm(d['force']):.1f}"
        cause = d["cause"] or "—"
        if d["cause"] == "payload" and d["payload_kg"] is not None:
            cause = f"payload {d['payload_kg']:.2f} kg"
        table.add_row(f"{d['t']:.2f}", _drop_prefix(d["link"] or (d.get("fault") or "—"), link_prefix), force,
                      _score_text(d["score"]), cause)
    out_console.print(table if detections else f"no detection in {log_file}")
    for d in detections:
        if d["cause"] in ("payload", "model_mismatch"):
            out_console.print(f"{d['t']:.2f} s: {d['diagnosis']}", highlight=False)
    shown = None
    for e in estimates:  # the estimate, and its refinements where they move it by more than its uncertainty
        if shown is None or abs(e["mass_kg"] - shown["mass_kg"]) > 3.0 * max(shown["mass_std_kg"], 0.01):
            out_console.print(f"{e['t']:.2f} s: {'estimated' if shown is None else 'refined'} load "
                              f"{e['mass_kg']:.2f} ± {e['mass_std_kg']:.2f} kg", highlight=False)
            shown = e
    below = [c for c in contacts if not c["reached_collision"]]
    if contacts and not below:
        out_console.print(f"{len(contacts)} contact-level episode(s), every one of them reaching the collision level",
                          highlight=False)
    elif contacts:
        out_console.print(f"{len(contacts)} contact-level episode(s), {len(below)} of them below the collision "
                          "level: " + ", ".join(f"{c['t']:.2f} s ({c['duration_s']:.2f} s)" for c in below[:10])
                          + (" …" if len(below) > 10 else ""), highlight=False)


@app.command()
def payload(
    log_file: Path = typer.Argument(..., help="Log: .npz, a ROS 1 .bag or a ROS 2 bag folder."),
    config: Optional[Path] = typer.Option(None, help="Calibrated detector configuration (from `calibrate`): its "
                                          "model is the arm without the load."),
    detector: Optional[str] = typer.Option(None, help="Detector with default parameters, without --config "
                                           "(default: momentum_observer)."),
    robot: Optional[str] = typer.Option(None, help="Known robot name or URDF path (default: the known robot whose "
                                        "joints the log carries; Baxter's left arm when both arms are there)."),
    topic: Optional[str] = typer.Option(None, help="Joint-state topic of a bag."),
    start: Optional[float] = typer.Option(None, "--from", help="Window start (s from the log's first sample; "
                                          "default: its start)."),
    stop: Optional[float] = typer.Option(None, "--to", help="Window end (s from the log's first sample; default: "
                                         "its end)."),
    as_json: bool = typer.Option(False, "--json", help="Print the estimate as JSON on stdout."),
) -> None:
    """The load the arm carried in a window of a recording: mass and centre of mass at the hand, with their
    uncertainty (the detector's estimate of τ_ext fitted with the last link's regressor, as `set_payload(None)`
    does live, with its load model empty)."""
    from .detect import DEFAULT_DETECTOR, load_detector, make_detector
    from .detect.payload import estimate_payload_in

    if detector is not None and config is not None:
        raise InputError("detector, config: give one of them")
    _log_to_stderr()
    model = _robot_for_logs(robot, [log_file], config)
    det = load_detector(config, model) if config is not None else make_detector(detector or DEFAULT_DETECTOR, model)
    try:
        with _TerminateAsInterrupt():
            log = _load_log(log_file, model, topic)
            t0 = float(log.t[0])
            window = (t0 + (0.0 if start is None else start), t0 + (log.duration if stop is None else stop))
            estimate, unexplained, used = estimate_payload_in(det, log, *window)
    except KeyboardInterrupt:
        err_console.print("interrupted: no estimate", highlight=False)
        raise typer.Exit(130) from None
    result = {"detector": det.kind, "from_s": window[0] - t0, "to_s": window[1] - t0, "samples": used,
              **estimate.as_dict(), "unexplained_share": unexplained}
    if as_json:
        _print_json(result)
        return
    out_console.print(f"{log_file}, {result['from_s']:.2f}–{result['to_s']:.2f} s ({used} samples, {det.kind}): "
                      f"{estimate.describe()}; the load leaves {unexplained:.0%} of the residual unexplained",
                      highlight=False)


@app.command()
def evaluate(
    suite: str = typer.Option("quick", help="Scenario suite: quick (minutes), full (simulated hours) or smoke."),
    out: Path = typer.Option(..., help="Folder for metrics.json, plots and report.md."),
    jobs: int = typer.Option(0, min=0, help="Workers: local processes, or the CPUs of a local Ray instance (0: one per core)."),
    executor: str = typer.Option("local", help="local (processes on this machine) or ray (a Ray cluster)."),
    address: Optional[str] = typer.Option(None, help="With --executor ray: the cluster's address (default: start "
                                          "a local Ray instance for the run)."),
    hours: Optional[float] = typer.Option(None, help="With --suite full: hours of collision-free motion (default 10)."),
    detector: Optional[list[str]] = typer.Option(None, help="Evaluate only these detectors (repeatable)."),
    robot: str = typer.Option("baxter_left", help="Known robot name or URDF path."),
    reaction: Optional[str] = typer.Option(None, help="Also judge a reaction (halt, retract or comply; halt beside "
                                           "it): holds and obstacles rerun with each detector in the loop, the "
                                           "true force 0.5 s and 2 s after the alarm."),
    as_json: bool = typer.Option(False, "--json", help="Print metrics.json on stdout."),
) -> None:
    """Every detector side by side on simulated scenarios: false alarms, detection, delay, isolation, force."""
    import os

    from rich.progress import Progress

    from .detect import detector_class
    from .evaluate.suite import ScenarioFailed, run_suite, suite_tasks, write_report

    from .evaluate.executors import make_runner

    suite_tasks(suite, hours=hours)
    make_runner(executor, jobs=1, address=address)  # bad options fail before any work
    if reaction is not None:
        from .reaction import Reaction

        Reaction(reaction)
    for kind in detector or ():
        detector_class(kind)
    workers = jobs if jobs > 0 else (os.cpu_count() or 1)
    try:
        with Progress(console=err_console, transient=True) as progress, _TerminateAsInterrupt():
            task = progress.add_task(f"suite {suite}", total=1.0)
            n_arms = len(suite_tasks(suite, hours=hours)[0])

            def report(done: int, total: int) -> None:
                progress.update(task, completed=done / total)
                if done == n_arms:
                    err_console.print(f"calibrated {n_arms} arm(s); running {total - n_arms} scenarios on "
                                      f"{executor} ({workers} worker(s))")

            failure = None
            try:
                evaluation = run_suite(suite, robot=robot, detectors=tuple(detector) if detector else None,
                                       jobs=workers, executor=executor, address=address, hours=hours,
                                       reaction=reaction, progress=report)
            except ScenarioFailed as err:
                failure = err
                evaluation = err.evaluation
    except KeyboardInterrupt:
        err_console.print("interrupted before any scenario finished: nothing written")
        raise typer.Exit(130) from None
    if failure is not None and (evaluation is None or not evaluation["results"]):
        err_console.print(f"[bold red]error:[/] {failure.task} failed: {failure.cause}; no scenario finished: "
                          "nothing written", highlight=False)
        raise typer.Exit(1)
    command = (f"torquewatch evaluate --suite {suite} --out {out}" + (f" --hours {hours:g}" if hours else "")
               + "".join(f" --detector {d}" for d in detector or ()) + (f" --reaction {reaction}" if reaction else ""))
    write_report(out, evaluation, command=command)
    metrics = evaluation["metrics"]
    if as_json:
        _print_json(metrics)
    else:
        _print_evaluation_table(metrics, suite, out)
    if failure is not None:
        err_console.print(f"[bold red]error:[/] {failure.task} failed: {failure.cause}; the report in {out}/ covers "
                          f"the {metrics['scenarios']} of {metrics['scenarios_planned']} scenarios that finished",
                          highlight=False)
        raise typer.Exit(1)
    if metrics.get("interrupted"):
        err_console.print(f"interrupted: the report covers the {metrics['scenarios']} of "
                          f"{metrics['scenarios_planned']} scenarios that finished")
        raise typer.Exit(130)


def _print_demo(summary: dict, detector: str, seed: int) -> None:
    """The demo's table and the lines under it (the estimates, the reaction) on stdout."""
    from rich import box

    from .evaluate.demo import short_link

    table = Table(title=f"torquewatch demo: {detector}, seed {seed} (times in s, forces in N)",
                  box=box.SIMPLE_HEAD, pad_edge=False)
    for column in ("run", "moves", "alarm", "halt", "onset", "alarm t", "delay", "F true", "F est"):
        table.add_column(column, justify="left" if column == "run" else "right", no_wrap=True,
                         min_width=len(column))
    for run in summary["runs"]:
        onset, found = run["contact_onset_t"], run["detection_t"]
        delay = f"{found - onset:.2f}" if onset is not None and found is not None else "—"
        alarm = (f"move {run['detected_during_move']}" if run["detected_during_move"] else "yes") \
            if run["collision_detected"] else "no"
        table.add_row(run["name"].replace("_after_move_", " after "),
                      f"{run['moves_completed']}/{run['moves_commanded']}", alarm,
                      "yes" if run["halted"] else "no", _number(onset, 2), _number(found, 2), delay,
                      _number(run["true_force_n"]), _number(run["estimated_force_n"]))
    out_console.print(table)
    for run in summary["runs"]:
        if run["detection_t"] is not None:
            later = run["estimate_after_100ms"]
            out_console.print(
                f"{run['name']}: estimate at the alarm {short_link(run['estimated_link'])} "
                f"{_number(run['estimated_force_n'])} N (true {short_link(run['true_link'])} "
                f"{_number(run['true_force_n'])} N); +100 ms {short_link(later['estimated_link'])} "
                f"{_number(later['estimated_force_n'])} N (true {short_link(later['true_link'])} "
                f"{_number(later['true_force_n'])} N)", highlight=False)
        after = run["force_after_alarm_n"]
        if after["alarm"] is not None:
            out_console.print(f"{run['name']}: reaction {run['reaction']}; true |F| at the alarm "
                              f"{_number(after['alarm'])} N, +0.5 s {_number(after['0.5'])} N, "
                              f"+2 s {_number(after['2.0'])} N", highlight=False)


def _print_evaluation_table(metrics: dict, suite: str, out: Path) -> None:
    from rich import box

    table = Table(title=f"suite {suite}: {metrics['scenarios']} scenarios, {metrics['sim_hours'] * 60:.1f} sim. min",
                  box=box.SIMPLE_HEAD, pad_edge=False)
    for column in ("detector", "FA/h", "detected", "delay ms", "link ok", "F err", "AUC"):
        table.add_column(column, justify="left" if column == "detector" else "right", no_wrap=True,
                         min_width=max(len(column), 5))

    def pct(value):
        return "—" if value is None else f"{100 * value:.0f} %"

    for kind, m in metrics["detectors"].items():
        table.add_row(kind, "—" if m["false_alarms_per_hour"] is None else f"{m['false_alarms_per_hour']:.1f}",
                      pct(m["detection_rate"]), "—" if m["median_delay_s"] is None else f"{1000 * m['median_delay_s']:.0f}",
                      pct(m["isolation_rate"]), pct(m["force_rel_err_median"]),
                      "—" if m["auc"] is None else f"{m['auc']:.2f}")
    out_console.print(table)
    out_console.print(f"wrote metrics.json, report.md and plots to {out}/")


def _parse_pose(text: str, model) -> "np.ndarray":
    """A pose given on the command line: a named pose of the robot, or nq numbers (rad) split by commas or spaces."""
    import numpy as np

    from .samples import as_joint_vector

    if text in model.named_poses:
        return model.named_poses[text].copy()
    try:
        values = [float(v) for v in text.replace(",", " ").split()]
    except ValueError:
        raise InputError(f"pose: expected a named pose ({', '.join(model.named_poses)}) or {model.nq} angles (rad), "
                         f"got {text!r}") from None
    return as_joint_vector(np.array(values), "pose", model.nq)


@app.command()
def sensitivity(
    config: Optional[Path] = typer.Option(None, help="Calibrated detector configuration (from `calibrate`)."),
    detector: Optional[str] = typer.Option(None, help="Detector, calibrated here on a collision-free run of the "
                                           "simulated arm (default: the default detector; not with --config)."),
    robot: str = typer.Option("baxter_left", help="Known robot name or URDF path."),
    pose: Optional[list[str]] = typer.Option(None, help="Pose: a named pose (neutral, zero, mid_range) or the joint "
                                             "angles in rad, comma-separated; repeat for several (default: neutral)."),
    log_file: Optional[Path] = typer.Option(None, "--log", help="Every pose of this log (npz, ROS bag), one every "
                                            "--every s."),
    every: float = typer.Option(0.5, help="With --log: the time between the poses taken (s)."),
    topic: Optional[str] = typer.Option(None, help="With a bag: its joint-state topic."),
    friction: float = typer.Option(0.5, help="Friction coefficient of the cone of push directions."),
    rate: float = typer.Option(100.0, help="Sample rate the detector runs at (Hz; matters for dynamics_pf)."),
    seed: int = typer.Option(0, help="Without --config: the simulated arm's seed (model error, calibration moves)."),
    model_error: float = typer.Option(0.03, help="Without --config: the simulated arm's model error."),
    payload: float = typer.Option(0.0, help="Without --config: the simulated arm's payload (kg)."),
    no_calibrate: bool = typer.Option(False, "--no-calibrate", help="Without --config: keep the detector's "
                                      "uncalibrated default thresholds."),
    out: Path = typer.Option(Path("sensitivity-output"), help="Folder for sensitivity.json and sensitivity.png."),
    as_json: bool = typer.Option(False, "--json", help="Print sensitivity.json on stdout."),
) -> None:
    """The smallest push each point of the arm can feel: per link, along the normal and in the worst direction."""
    import math

    import numpy as np
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    from .detect import DEFAULT_DETECTOR, detector_class, load_detector, make_detector
    from .evaluate.sensitivity import run_sensitivity
    from .model import load_robot

    if config is not None and detector is not None:
        raise InputError("detector, config: give one of them")
    if log_file is not None and pose:
        raise InputError("pose, log: give one of them")
    if not (math.isfinite(every) and every > 0):
        raise InputError(f"every: expected a positive time (s), got {every}")
    if not (math.isfinite(rate) and rate > 0):
        raise InputError(f"rate: expected a positive rate (Hz), got {rate}")
    if not (math.isfinite(friction) and friction >= 0):
        raise InputError(f"friction: expected a non-negative coefficient, got {friction}")
    model = load_robot(robot)
    kind = detector or DEFAULT_DETECTOR
    if config is None:
        detector_class(kind)
    if log_file is not None:
        log = _load_log(log_file, model, topic)
        take = np.unique(np.searchsorted(log.t, np.arange(log.t[0], log.t[-1] + 1e-9, every)))
        poses = log.q[take[take < len(log)]]
        label: str | list = f"{log_file.name}: {len(poses)} poses, every {every:g} s"
    else:
        names = pose or ["neutral" if "neutral" in model.named_poses else "mid_range"]
        poses = np.array([_parse_pose(text, model) for text in names])
        label = names[0] if len(names) == 1 and names[0] in model.named_poses else \
            (poses[0].tolist() if len(poses) == 1 else [p.tolist() for p in poses])
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise InputError(f"out: cannot create {str(out)!r}: {err.strerror}") from None
    _log_to_stderr()
    det = load_detector(config, model) if config is not None else make_detector(kind, model)
    if config is not None and det.calibration is None:
        err_console.print(f"warning: {config} is not calibrated: the map shows the default thresholds")
    elif config is None and no_calibrate:
        err_console.print("calibration skipped (--no-calibrate): the map shows the default thresholds")
    try:
        with _TerminateAsInterrupt():  # Ctrl-C or SIGTERM during the calibration run or the mapping
            if config is None and not no_calibrate:
                from .evaluate.demo import calibrate_on_simulated_arm
                from .sim import SimConfig

                err_console.print(f"calibrating {kind} on a collision-free run of the simulated arm (seed {seed}, "
                                  f"model error {model_error:g}, payload {payload:g} kg); give --config for your own "
                                  "arm's")
                calibrate_on_simulated_arm(det, SimConfig(seed=seed, model_error=model_error, payload_kg=payload),
                                           seed=seed)
            with Progress(TextColumn("{task.description}"), BarColumn(), TextColumn("{task.completed}/{task.total}"),
                          TimeElapsedColumn(), console=err_console, transient=True) as progress:
                task = progress.add_task(f"mapping {det.kind}", total=len(poses))
                result = run_sensitivity(det, poses, pose_label=label, out=out, friction=friction, rate_hz=rate,
                                         progress=lambda done, total: progress.update(task, completed=done))
    except KeyboardInterrupt:
        err_console.print("interrupted: nothing was written")
        raise typer.Exit(130) from None
    summary = result.summary
    if as_json:
        _print_json(summary)
        return
    table = Table(title=f"{det.kind}: minimum detectable force (N) over each link's surface "
                  f"({'calibrated' if summary['calibrated'] else 'uncalibrated'}, {len(poses)} pose(s))")
    prefix = _common_prefix(summary["links"])
    if prefix:
        table.title += f"; links without {prefix!r}"
    _name_column(table, "link", [_drop_prefix(link, prefix) for link in summary["links"]])
    for column in ("normal median", "normal p90", "worst median", "worst p90", f"> {summary['unfelt_n']:g} N"):
        table.add_column(column, justify="right", min_width=5)
    for link, entry in summary["links"].items():
        table.add_row(_drop_prefix(link, prefix), *(_number(entry[d][q]) for d in ("normal", "worst") for q in ("median_n", "p90_n")),
                      f"{100 * entry['unfelt_share']:.0f} %")
    out_console.print(table)
    out_console.print(f"method: {summary['method']}", highlight=False)
    out_console.print(f"wrote {', '.join(str(f) for f in result.files)}")


@app.command("ros")
def ros_node(
    detector: Optional[str] = typer.Option(None, help="Detector with default parameters (default: momentum_observer)."),
    config: Optional[Path] = typer.Option(None, help="Calibrated detector configuration (from `calibrate`)."),
    arm: str = typer.Option("left", help="Baxter's arm: left or right (topics /robot/limb/<arm>/...)."),
    robot: Optional[str] = typer.Option(None, help="Robot model (default: baxter_<arm>)."),
    moves: int = typer.Option(0, help="Also drive the seed's experiment: N random moves ±0.3 rad around neutral."),
    seed: int = typer.Option(0, help="Random seed of the driven moves (as `demo`)."),
    no_halt: bool = typer.Option(False, "--no-halt", help="Only monitor: never command the arm (with --gate, the "
                                 "user's commands are forwarded always)."),
    reaction: str = typer.Option("halt", help="After an alarm: halt (hold the measured position), retract (back "
                                 "along the path to where the arm was --retract-s before) or comply (zero-g)."),
    retract_s: float = typer.Option(0.3, help="With --reaction retract: how far back along the path (s)."),
    comply_s: Optional[float] = typer.Option(None, help="With --reaction comply: hold position again after this "
                                             "many seconds (default: until /torquewatch/reset)."),
    gate: bool = typer.Option(False, "--gate", help="Be the arm's command gate: forward the user's commands from "
                              "/torquewatch/limb/<arm>/joint_command while no alarm is latched, drop them after."),
    escalate: bool = typer.Option(False, "--escalate", help="When the halt is overridden, also publish Baxter's "
                                  "stop (/robot/set_super_stop: the arm's motors are disabled)."),
    record: Optional[Path] = typer.Option(None, help="ROS 1 bag to write what the node receives, decides and "
                                          "commands."),
    duration: Optional[float] = typer.Option(None, help="Stop after this many seconds."),
    wait: Optional[float] = typer.Option(None, "--wait-s", "--wait", help="Exit (1) when no joint state carrying "
                                         "the arm's joints came within this many seconds (default: wait as long "
                                         "as it runs)."),
    payload_kg: Optional[float] = typer.Option(None, help=PAYLOAD_KG_HELP + " The user's program announces "
                                               "changes on /torquewatch/payload (geometry_msgs/Inertia)."),
    payload_com: Optional[tuple[float, float, float]] = typer.Option(None, help=PAYLOAD_COM_HELP),
    as_json: bool = typer.Option(False, "--json", help="Print a summary as JSON on stdout when the node stops."),
) -> None:
    """The live ROS 1 monitor: detect on every joint state, publish the decision, react on an alarm."""
    from .detect import DEFAULT_DETECTOR, load_detector, make_detector
    from .ros.ros1 import run_monitor_node
    from .model import load_robot
    from .reaction import Reaction

    policy = Reaction(reaction, retract_s=retract_s, comply_s=comply_s)
    if wait is not None and not wait > 0:
        raise InputError(f"wait_s: expected > 0 s, got {wait}")
    if arm not in ("left", "right"):
        raise InputError(f"arm: expected left or right, got {arm!r}")
    if detector is not None and config is not None:
        raise InputError("detector, config: give one of them")
    if record is not None and record.suffix != ".bag":
        raise InputError(f"record: expected a .bag file, got {str(record)!r}")
    model = load_robot(robot or f"baxter_{arm}")
    det = load_detector(config, model) if config is not None else make_detector(detector or DEFAULT_DETECTOR, model)
    payload = _payload_option(payload_kg, payload_com)
    if payload is not None:
        det.set_payload(*payload)
    _log_to_stderr()
    summary, node = run_monitor_node(model, det, arm=arm, halt=not no_halt, reaction=policy, gate=gate,
                                     escalate=escalate, moves=moves, seed=seed, record=record, duration=duration,
                                     wait_s=wait)
    interrupted = node.stop_reason in ("SIGINT", "SIGTERM")
    if as_json:
        _print_json(summary)
    else:
        err_console.print(f"{summary['samples']} samples; collision: {summary['collision_detected']}; latency "
                          f"median {_number(summary['latency_ms']['median'], 2)} ms, "
                          f"p99 {_number(summary['latency_ms']['p99'], 2)} ms (from the header stamp: "
                          f"{_number(summary['stamp_latency_ms']['median'], 2)} / "
                          f"{_number(summary['stamp_latency_ms']['p99'], 2)} ms)"
                          + (f"; {summary['gated_commands']} user commands dropped by the gate" if gate else "")
                          + ("; the halt was OVERRIDDEN" if summary["halt_overridden"] else ""))
    if record is not None:
        err_console.print(f"recorded {record}")
    if interrupted:
        err_console.print(f"interrupted ({node.stop_reason})")
        raise typer.Exit(130)


@app.command("ros-sim")
def ros_sim(
    scenario: str = typer.Option("free", help="free, hold_after_move_3 or push."),
    seed: int = typer.Option(0, help="Random seed (noise, pushes)."),
    arm_seed: int = typer.Option(0, help="Random seed of the simulated arm itself (as `simulate`)."),
    arm: str = typer.Option("left", help="Which of Baxter's arms to simulate."),
    summary: Optional[Path] = typer.Option(None, help="JSON summary written on exit (SIGINT/SIGTERM)."),
    push_every: float = typer.Option(3.0, help="With --scenario push: seconds between pushes."),
    push_start: float = typer.Option(2.0, help="With --scenario push: the first push (s after the start)."),
    rate: float = typer.Option(100.0, help="Joint-state publication rate (Hz, dividing 1000), as Baxter's 100 Hz."),
) -> None:
    """The simulated Baxter behind its ROS topics, in real time, until SIGINT/SIGTERM; it obeys joint commands as
    Baxter's controller does (last command wins, 0.2 s command timeout, torque mode, /robot/set_super_stop)."""
    from .ros.sim_node import run_sim_node
    from .model import load_robot

    if arm not in ("left", "right"):
        raise InputError(f"arm: expected left or right, got {arm!r}")
    _log_to_stderr()
    result = run_sim_node(load_robot(f"baxter_{arm}"), summary_path=summary, scenario=scenario, seed=seed,
                          arm_seed=arm_seed, push_every=push_every, push_start=push_start, rate_hz=rate)
    err_console.print(f"ros-sim {scenario}: {result['targets_reached']} targets reached, "
                      f"{result['timeouts']} command timeouts"
                      + (f"; wrote {summary}" if summary else ""))


def _bench_ros2_live(seconds: float, robot: str, as_json: bool) -> None:
    from . import bench as bench_module

    if not seconds > 0:
        raise InputError(f"ros2_live: expected > 0 s, got {seconds}")
    err_console.print(f"live ROS 2 benchmark: {seconds:g} s of ros2-sim's {robot} …")
    result = bench_module.run_live_benchmark("ros2_live", seconds=seconds, robot=robot)
    result["cpu"] = bench_module.cpu_description()
    if as_json:
        _print_json(result)
        return
    table = Table(title=f"live ROS 2 at {_number(result['node']['rate_hz'], 0)} Hz, {seconds:g} s ({result['cpu']})")
    for column in ("", "samples", "dropped", "receipt → publish median / p99 (ms)",
                   "stamp → publish median / p99 (ms)"):
        table.add_column(column, justify="left" if not column else "right")
    for name, row in (("node", result["node"]), ("floor", result["floor"])):
        table.add_row(name, str(row["samples"]), str(row["dropped_samples"]),
                      f"{_number(row['latency_ms']['median'], 3)} / {_number(row['latency_ms']['p99'], 3)}",
                      f"{_number(row['stamp_latency_ms']['median'], 3)} / {_number(row['stamp_latency_ms']['p99'], 3)}")
    out_console.print(table)
    out_console.print(f"stamp → publish p99, node over floor: {_number(result['stamp_p99_over_floor'], 2)}")


@app.command("ros2")
def ros2_node(
    robot: str = typer.Option("panda", help="Robot model: a known name (panda, ur5, …) or a URDF path; its joints "
                              "are matched by name in the joint states."),
    detector: Optional[str] = typer.Option(None, help="Detector with default parameters (default: momentum_observer)."),
    config: Optional[Path] = typer.Option(None, help="Calibrated detector configuration (from `calibrate`)."),
    joint_states: str = typer.Option("/joint_states", help="sensor_msgs/JointState topic; effort must be the "
                                     "measured joint torque (N·m)."),
    controller: str = typer.Option("joint_trajectory_controller", help="The JointTrajectoryController to halt: "
                                   "the node sends its trajectories to /<controller>/joint_trajectory."),
    no_halt: bool = typer.Option(False, "--no-halt", help="Only monitor: never command the arm."),
    reaction: str = typer.Option("halt", help="After an alarm: halt (a one-point trajectory at the measured "
                                 "position) or retract (the travelled path in reverse, --retract-s back)."),
    retract_s: float = typer.Option(0.3, help="With --reaction retract: how far back along the path (s)."),
    gate: bool = typer.Option(False, "--gate", help="Be the controller's gate: forward the user's trajectories "
                              "from /torquewatch/<controller>/joint_trajectory while no alarm is latched, drop them "
                              "after, until /torquewatch/reset."),
    escalate: bool = typer.Option(False, "--escalate", help="When the halt is overridden, say so as an error "
                                  "diagnostic (ROS 2 has no common robot stop to call: see the README)."),
    domain_id: Optional[int] = typer.Option(None, help="DDS domain (default: ROS_DOMAIN_ID, else 0)."),
    distro: str = typer.Option("jazzy", help="jazzy (from Iron on) or humble: the discovery GID's length and the "
                               "type hashes."),
    record: Optional[Path] = typer.Option(None, help="ROS 2 bag (a folder, MCAP storage) to write every topic the "
                                          "node reads and writes; `torquewatch replay` reads it."),
    duration: Optional[float] = typer.Option(None, help="Stop after this many seconds."),
    wait: Optional[float] = typer.Option(None, "--wait-s", help="Exit (1) when no joint state carrying the arm's "
                                         "joints came within this many seconds (default: wait as long as it runs)."),
    payload_kg: Optional[float] = typer.Option(None, help=PAYLOAD_KG_HELP + " The user's program announces "
                                               "changes on /torquewatch/payload (geometry_msgs/Inertia)."),
    payload_com: Optional[tuple[float, float, float]] = typer.Option(None, help=PAYLOAD_COM_HELP),
    summary_file: Optional[Path] = typer.Option(None, "--summary", help="JSON summary written when the node stops."),
    as_json: bool = typer.Option(False, "--json", help="Print the summary as JSON on stdout when the node stops."),
) -> None:
    """The live ROS 2 monitor (DDS, no rclpy needed): detect on every joint state of a ros2_control arm, publish
    the decision, halt its JointTrajectoryController on an alarm."""
    from .detect import DEFAULT_DETECTOR, load_detector, make_detector
    from .model import load_robot
    from .reaction import Reaction
    from .ros.ros2 import DISTROS, run_ros2_node

    if reaction not in ("halt", "retract"):
        raise InputError(f"reaction: expected halt or retract on ROS 2 (a JointTrajectoryController takes "
                         f"positions), got {reaction!r}")
    policy = Reaction(reaction, retract_s=retract_s)
    if wait is not None and not wait > 0:
        raise InputError(f"wait_s: expected > 0 s, got {wait}")
    if duration is not None and not duration > 0:
        raise InputError(f"duration: expected > 0 s, got {duration}")
    if detector is not None and config is not None:
        raise InputError("detector, config: give one of them")
    if distro not in DISTROS:
        raise InputError(f"distro: expected one of {', '.join(DISTROS)}, got {distro!r}")
    if not joint_states.startswith("/"):
        raise InputError(f"joint_states: expected an absolute topic name (/…), got {joint_states!r}")
    model = load_robot(robot)
    det = load_detector(config, model) if config is not None else make_detector(detector or DEFAULT_DETECTOR, model)
    payload = _payload_option(payload_kg, payload_com)
    if payload is not None:
        det.set_payload(*payload)
    _log_to_stderr()
    summary, node = run_ros2_node(model, det, joint_states=joint_states, controller=controller,
                                  domain_id=domain_id, distro=distro, record=record, halt=not no_halt,
                                  reaction=policy, gate=gate, escalate=escalate, duration=duration, wait_s=wait)
    interrupted = node.stop_reason in ("SIGINT", "SIGTERM")
    if summary_file is not None:
        summary_file.write_text(json.dumps(summary, indent=2) + "\n")
    if as_json:
        _print_json(summary)
    else:
        err_console.print(f"{summary['samples']} samples ({_number(summary['rate_hz'], 0)} Hz, "
                          f"{summary['dropped_samples']} dropped); collision: {summary['collision_detected']}; "
                          f"latency median {_number(summary['latency_ms']['median'], 2)} ms, "
                          f"p99 {_number(summary['latency_ms']['p99'], 2)} ms (from the header stamp: "
                          f"{_number(summary['stamp_latency_ms']['median'], 2)} / "
                          f"{_number(summary['stamp_latency_ms']['p99'], 2)} ms)"
                          + (f"; {summary['gated_commands']} user trajectories dropped by the gate" if gate else "")
                          + ("; the halt was OVERRIDDEN" if summary["halt_overridden"] else ""))
    if record is not None:
        err_console.print(f"recorded {summary.get('record', record)}")
    if interrupted:
        err_console.print(f"interrupted ({node.stop_reason})")
        raise typer.Exit(130)


@app.command("ros2-sim")
def ros2_sim(
    robot: str = typer.Option("panda", help="The simulated arm: panda (1 kHz joint states) or ur5 (500 Hz), or any "
                              "known robot or URDF."),
    scenario: str = typer.Option("free", help="free, hold (a hand grips once the arm reached its third target) or "
                                 "push (pushes on random links every --push-every s)."),
    seed: int = typer.Option(0, help="Random seed (noise, pushes)."),
    arm_seed: int = typer.Option(0, help="Random seed of the simulated arm itself (as `simulate`)."),
    controller: str = typer.Option("joint_trajectory_controller", help="The controller whose "
                                   "/<controller>/joint_trajectory it follows."),
    joint_states: str = typer.Option("/joint_states", help="Where it publishes its joint states."),
    rate: Optional[float] = typer.Option(None, help="Joint-state rate (Hz; default the robot's: panda 1000, UR 500)."),
    push_every: float = typer.Option(3.0, help="With --scenario push: seconds between pushes."),
    push_start: float = typer.Option(2.0, help="With --scenario push: the first push (s after the start)."),
    domain_id: Optional[int] = typer.Option(None, help="DDS domain (default: ROS_DOMAIN_ID, else 0)."),
    distro: str = typer.Option("jazzy", help="jazzy or humble (discovery GIDs, type hashes)."),
    summary: Optional[Path] = typer.Option(None, help="JSON summary written on exit (SIGINT/SIGTERM)."),
) -> None:
    """A simulated ros2_control arm behind its ROS 2 topics, in real time, until SIGINT/SIGTERM: /joint_states
    with efforts, and a JointTrajectoryController's way with trajectories (the last one wins, it holds at its
    end)."""
    from .model import load_robot
    from .ros.ros2 import DISTROS
    from .ros.sim_node import run_ros2_sim_node

    if distro not in DISTROS:
        raise InputError(f"distro: expected one of {', '.join(DISTROS)}, got {distro!r}")
    if rate is not None and not rate > 0:
        raise InputError(f"rate: expected > 0 Hz, got {rate}")
    model = load_robot(robot)
    _log_to_stderr()
    options = {} if rate is None else {"rate_hz": rate}
    result = run_ros2_sim_node(model, summary_path=summary, scenario=scenario, seed=seed, arm_seed=arm_seed,
                               controller=controller, joint_states=joint_states, domain_id=domain_id,
                               distro=distro, push_every=push_every, push_start=push_start, **options)
    err_console.print(f"ros2-sim {model.name} {scenario}: {result['targets_reached']} targets reached, "
                      f"{result['commands']['position']} trajectories taken, {result['commands']['ignored']} "
                      "rejected" + (f"; wrote {summary}" if summary else ""))


def _robot_for_logs(robot: str | None, log_files, config: Path | None = None):
    """``--robot``; without it, the robot of ``config`` (a known name), else the known robot whose joints the first
    log carries (said on stderr): Baxter's left arm when both of Baxter's arms are there, as before."""
    import logging

    from .io.summary import recording_joint_names
    from .model import known_robots, load_robot, robots_matching, robot_for_joints

    if robot is not None:
        return load_robot(robot)
    if config is not None and config.exists():
        try:
            named = json.loads(config.read_text()).get("robot")
        except (ValueError, OSError, AttributeError):
            named = None
        if named in known_robots():
            return load_robot(named)
    names = recording_joint_names(log_files[0])
    matches = robots_matching(names)
    if len(matches) > 1 and "baxter_left" in matches:
        others = [m for m in matches if m != "baxter_left"]
        logging.getLogger("torquewatch").info("robot: baxter_left (the log also carries %s: --robot chooses)",
                                              ", ".join(others))
        return load_robot("baxter_left")
    name = robot_for_joints(names)
    logging.getLogger("torquewatch").info("robot: %s (from the log's joint names)", name)
    return load_robot(name)


def _log_to_stderr() -> None:
    import logging

    from rich.logging import RichHandler

    logging.basicConfig(level=logging.INFO, format="%(message)s", handlers=[RichHandler(console=err_console,
                                                                                        show_path=False)])
    for noisy in ("rospy", "rosout", "rosgraph"):  # rospy's own start-up chatter
        logging.getLogger(noisy).setLevel(logging.WARNING)


def main() -> None:
    """Entry point: run the app; a library error becomes one line on stderr and exit code 1, a usage error
    typer's usage message and exit code 2."""
    # standalone mode: usage errors (unknown command or option, missing argument, bad value) print the usage
    # and exit 2, Ctrl-C exits 1 with "Aborted!"; library errors come out here
    app.pretty_exceptions_enable = False
    try:
        app(standalone_mode=True, prog_name="torquewatch")
    except InputError as err:
        err_console.print(f"[bold red]error:[/] {err}", highlight=False)
        sys.exit(err.exit_code)
