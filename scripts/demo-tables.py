"""The two tables of docs/demo.md, measured again: `python scripts/demo-tables.py [--jobs N] [--out DIR]`.

Runs `torquewatch demo --json` for every detector, seed 0–3 and reaction (the true force left on the gripping
hand at the alarm, +0.5 s and +2 s), and for the detector/payload combinations of the outcome table, then
prints both tables as Markdown. The runs' JSON stay in --out (default: a temporary directory); a run whose
JSON is already there is not repeated."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from rich.progress import Progress

REACTION_DETECTORS = ("momentum_observer", "residual", "dynamics_pf")
REACTIONS = ("halt", "retract", "comply")
SEEDS = (0, 1, 2, 3)
OUTCOME_RUNS = [(d, p) for p in (0.0, 2.0) for d in ("momentum_observer", "residual", "seed_pf")]


def _run(out: Path, name: str, args: list[str]) -> dict:
    path = out / f"{name}.json"
    if not path.exists():
        done = subprocess.run([sys.executable, "-m", "torquewatch", "demo", "--json", "--out", str(out / name), *args],
                              capture_output=True, text=True)
        # exit 2 with a summary: the outcome was not the expected one, still a result to show (a usage error also
        # exits 2, without one)
        try:
            summary = json.loads(done.stdout) if done.returncode in (0, 2) else None
        except json.JSONDecodeError:
            summary = None
        if summary is None:
            raise RuntimeError(f"torquewatch demo {' '.join(args)} failed (exit {done.returncode}):\n"
                               f"{done.stderr[-2000:]}")
        path.write_text(done.stdout)  # written once parsed: a failed run is not kept as a result
    return json.loads(path.read_text())


def _hold(summary: dict) -> dict:
    runs = [r for r in summary["runs"] if r["name"] == "hold_after_move_3"]
    if not runs:
        raise RuntimeError(f"a demo summary without its hold_after_move_3 run: {[r['name'] for r in summary['runs']]}")
    return runs[0]


def _forces(run: dict) -> tuple[float | None, float | None, float | None]:
    """The true force at the alarm, +0.5 s and +2 s (N; None where the hold was not caught)."""
    f = run["force_after_alarm_n"]
    return f["alarm"], f["0.5"], f["2.0"]


def _number(value: float | None) -> str:
    return "—" if value is None else f"{value:.1f}"


def _span(values: list[float | None]) -> str:
    known = [v for v in values if v is not None]
    if not known:
        return "—"
    lo, hi = min(known), max(known)
    span = _number(lo) if _number(lo) == _number(hi) else f"{lo:.1f}–{hi:.1f}"
    return span + (" (a miss)" if len(known) < len(values) else "")


def _short(link: str | None) -> str:
    return "—" if link is None else link.removeprefix("left_")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--out", type=Path, default=None)
    options = parser.parse_args()
    out = options.out or Path(tempfile.mkdtemp(prefix="demo-tables-"))
    out.mkdir(parents=True, exist_ok=True)
    jobs = [(f"{d}-{s}-{r}", ["--detector", d, "--seed", str(s), "--reaction", r])
            for d in REACTION_DETECTORS for s in SEEDS for r in REACTIONS]
    jobs += [(f"p-{d}-{p}", ["--detector", d, "--seed", "0", "--payload", str(p)]) for d, p in OUTCOME_RUNS]
    results: dict[str, dict] = {}
    with Progress() as progress, ThreadPoolExecutor(options.jobs) as pool:
        task = progress.add_task("torquewatch demo runs", total=len(jobs))
        futures = {name: pool.submit(_run, out, name, args) for name, args in jobs}
        try:
            for name, future in futures.items():
                results[name] = future.result()
                progress.advance(task)
        except RuntimeError as err:  # one run failed: the others not started are dropped, and it is said why
            for future in futures.values():
                future.cancel()
            raise SystemExit(str(err)) from None

    caught = sum(_hold(results[name])["detected_during_move"] == 4 for name, _ in jobs[:len(jobs) - len(OUTCOME_RUNS)])
    print(f"\nhold caught during move 4 in {caught} of {len(jobs) - len(OUTCOME_RUNS)} runs; "
          "true |F| at the alarm / +0.5 s / +2 s (N)\n")
    print("| detector | seed | halt | retract | comply |\n|---|---|---|---|---|")
    for d in REACTION_DETECTORS:
        rows = [(str(s), [_forces(_hold(results[f"{d}-{s}-{r}"])) for r in REACTIONS]) for s in SEEDS]
        if d == "momentum_observer":
            for seed, cells in rows:
                print(f"| {d} | {seed} | " + " | ".join(" / ".join(_number(v) for v in c) for c in cells) + " |")
        else:
            cells = [" / ".join(_span([rows[i][1][k][j] for i in range(len(SEEDS))]) for j in range(3))
                     for k in range(len(REACTIONS))]
            print(f"| {d} | {SEEDS[0]}–{SEEDS[-1]} | " + " | ".join(cells) + " |")

    print("\n| detector | payload | free run | hold after move 3: detected during move | contact → alarm "
          "| at the alarm: true / estimated | +100 ms: true / estimated | halted |")
    print("|---|---|---|---|---|---|---|---|")
    for d, p in OUTCOME_RUNS:
        summary = results[f"p-{d}-{p}"]
        free = next(r for r in summary["runs"] if r["name"] == "free")
        hold = _hold(summary)
        later = hold["estimate_after_100ms"]
        free_text = f"{free['moves_completed']}/{free['moves_commanded']} moves, " + (
            "no alarm" if not free["collision_detected"] else f"alarm in move {free['detected_during_move']}")
        delay = "—" if hold["detection_t"] is None else f"{hold['detection_t'] - hold['contact_onset_t']:.2f} s"

        def pair(true_link, true_n, est_link, est_n) -> str:
            if true_n is None:
                return "—"
            return f"{_short(true_link)} {true_n:.1f} / {_short(est_link)} {_number(est_n)} N"

        print(f"| {d} | {'0' if p == 0 else f'{p:.1f} kg'} | {free_text} | {hold['detected_during_move']} | {delay} | "
              f"{pair(hold['true_link'], hold['true_force_n'], hold['estimated_link'], hold['estimated_force_n'])} | "
              f"{pair(later['true_link'], later['true_force_n'], later['estimated_link'], later['estimated_force_n'])}"
              f" | {'yes' if hold['halted'] else 'no'} |")
    print(f"\n(the runs' JSON: {out})")


if __name__ == "__main__":
    main()
