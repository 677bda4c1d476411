"""The ``torquewatch`` command line (typer). It parses arguments and calls the library; results go
to stdout (``--json``) or ``--out``, logs to stderr, and library errors exit 1 with one line."""

from __future__ import annotations

import json
import sys
from typing import Optional

import typer
from rich.console import Console
from rich.table import Table

from .samples import InputError

app = typer.Typer(add_completion=False, no_args_is_help=True,
                  help="Proprioceptive collision detection for robot arms.")
err_console = Console(stderr=True)
out_console = Console()


def _print_json(payload: dict) -> None:
    sys.stdout.write(json.dumps(payload, indent=2) + "\n")


@app.command()
def info(
    robot: str = typer.Argument("baxter_left", help="Known robot name or URDF path."),
    base: Optional[str] = typer.Option(None, help="Base link of the chain."),
    tip: Optional[str] = typer.Option(None, help="Tip link of the chain."),
    as_json: bool = typer.Option(False, "--json", help="Print the model as JSON on stdout."),
) -> None:
    """Show a robot model: joints, limits, link masses and gravity torques at reference poses."""
    from .model import load_robot

    model = load_robot(robot, base=base, tip=tip)
    poses = model.named_poses
    gravity = {name: model.gravity(q) for name, q in poses.items()}
    if as_json:
        _print_json({
            "robot": model.name, "nq": model.nq, "joint_names": list(model.joint_names),
            "link_names": list(model.link_names), "position_lower": model.position_lower.tolist(),
            "position_upper": model.position_upper.tolist(), "velocity_limit": model.velocity_limit.tolist(),
            "effort_limit": model.effort_limit.tolist(), "damping": model.damping.tolist(),
            "link_masses": model.link_masses.tolist(), "moving_mass": float(model.link_masses.sum()),
            "poses": {name: q.tolist() for name, q in poses.items()},
            "gravity": {name: g.tolist() for name, g in gravity.items()},
        })
        return
    table = Table(title=f"{model.name}: {model.nq} joints, moving mass {model.link_masses.sum():.5f} kg")
    for column in ("#", "joint", "link", "lower (rad)", "upper (rad)", "vel (rad/s)", "effort (N·m)",
                   "damping (N·m·s/rad)", "link mass (kg)"):
        table.add_column(column, justify="left" if column in ("joint", "link") else "right")
    for j in range(model.nq):
        table.add_row(str(j + 1), model.joint_names[j], model.link_names[j], f"{model.position_lower[j]:.4f}",
                      f"{model.position_upper[j]:.4f}", f"{model.velocity_limit[j]:.2f}",
                      f"{model.effort_limit[j]:.1f}", f"{model.damping[j]:.2f}", f"{model.link_masses[j]:.5f}")
    out_console.print(table)
    gtable = Table(title="Gravity torque g(q) (N·m) at reference poses")
    gtable.add_column("joint")
    for name, q in poses.items():
        gtable.add_column(f"{name}\nq = [{', '.join(f'{v:.2f}' for v in q)}]", justify="right")
    for j in range(model.nq):
        gtable.add_row(model.joint_names[j], *(f"{gravity[name][j]:+.3f}" for name in poses))
    out_console.print(gtable)


@app.command()
def bench(
    as_json: bool = typer.Option(False, "--json", help="Print results as JSON on stdout."),
    quick: bool = typer.Option(False, "--quick", help="Short repeats (a smoke test; noisier ratios)."),
    robot: str = typer.Option("baxter_left", help="Known robot name or URDF path."),
    kernel: Optional[list[str]] = typer.Option(None, help="Benchmark only these kernels (repeatable)."),
) -> None:
    """Time the kernels at n = 100, 1000, 10000 against a Pinocchio loop timed in the same run."""
    from rich.progress import Progress

    from . import bench as bench_module
    from .model import load_robot

    model = load_robot(robot)
    names = kernel or bench_module.available_benchmarks()
    with Progress(console=err_console, transient=True) as progress:
        task = progress.add_task("benchmarking", total=len(names) * len(bench_module.SIZES))

        def step(name: str, n: int) -> None:
            progress.update(task, advance=1, description=f"{name} n={n}")

        results = bench_module.run_benchmarks(model, kernels=names, quick=quick, progress=step)
    payload = {"results": [r.as_dict() for r in results], "cpu": bench_module.cpu_description(),
               "first_call_s": bench_module.first_call_seconds(robot)}
    if as_json:
        _print_json(payload)
        return
    table = Table(title=f"torquewatch bench ({payload['cpu']}; {model.name})")
    for column in ("kernel", "n", "ours (µs)", "Pinocchio loop (µs)", "speed-up"):
        table.add_column(column, justify="left" if column == "kernel" else "right")
    for r in results:
        table.add_row(r.kernel, str(r.n), f"{r.us:.1f}", f"{r.pinocchio_loop_us:.1f}",
                      f"{r.speedup_vs_pinocchio_loop:.1f}×")
    out_console.print(table)
    out_console.print(f"first call in a new process (import, load, gravity): {payload['first_call_s']:.2f} s")


def main() -> None:
    """Entry point: run the app; a library error becomes one line on stderr and exit code 1."""
    try:
        app(standalone_mode=False)
    except InputError as err:
        err_console.print(f"[bold red]error:[/] {err}", highlight=False)
        sys.exit(1)
    except typer.Abort:
        err_console.print("aborted")
        sys.exit(130)
    except Exception as err:  # click usage errors carry their own exit code
        import click

        if isinstance(err, click.ClickException):
            err.show()
            sys.exit(err.exit_code)
        raise
