"""The README's speed tables: `torquewatch bench --json` run RUNS times with each instruction set this CPU
supports forced (TORQUEWATCH_ISA), the median of the runs per kernel at n = 1000 (n = 1 for the per-sample
detectors) printed as a Markdown table per instruction set. Every ratio is against the reference timed in the same
run. Usage: python scripts/bench-isas.py [RUNS] [--json FILE]  (make bench-isas)."""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys

from torquewatch import _kernels
from torquewatch.bench import cpu_description

TARGETS = {  # issue 29's targets on an AVX2 machine (ratios against the reference timed in the same run)
    ("avx2", "gravity"): "≥ 50×", ("avx2", "inverse_dynamics"): "≥ 35×", ("baseline", "gravity"): "≥ 15×",
    ("avx2", "seed_pf_update"): "≥ 25×", ("avx2", "dynamics_pf_update"): "≥ 1500×",
    ("avx2", "momentum_observer_update"): "≤ 10 µs, ≥ 4×", ("avx2", "residual_update"): "≤ 10 µs, ≥ 4×",
}


def main() -> None:
    args = sys.argv[1:]
    out_json = None
    if "--json" in args:
        out_json = args[args.index("--json") + 1]
        del args[args.index("--json"):args.index("--json") + 2]
    runs = int(args[0]) if args else 3
    collected: dict[str, list[dict]] = {}
    for isa in _kernels.supported_isas():
        for run in range(runs):
            print(f"{isa}: run {run + 1} of {runs}", file=sys.stderr, flush=True)
            result = subprocess.run([sys.executable, "-m", "torquewatch", "bench", "--json"], check=True,
                                    capture_output=True, text=True, env=dict(os.environ, TORQUEWATCH_ISA=isa))
            collected.setdefault(isa, []).append(json.loads(result.stdout))
    if out_json:
        with open(out_json, "w", encoding="utf-8") as handle:
            json.dump(collected, handle, indent=1)
    print(f"{cpu_description()}; median of {runs} runs of `torquewatch bench --json` per instruction set\n")
    for isa, payloads in collected.items():
        rows: dict[str, list[dict]] = {}
        for payload in payloads:
            assert payload["isa"] == isa, (payload["isa"], isa)
            for row in payload["results"]:
                if row["n"] in (1, 1000):
                    rows.setdefault(row["kernel"], []).append(row)
        print(f"`TORQUEWATCH_ISA={isa}`\n")
        print("| kernel | ours (µs) | reference (µs) | speed-up | target |")
        print("|---|---|---|---|---|")
        for kernel, values in rows.items():
            ours = statistics.median(r["us"] for r in values)
            reference = statistics.median(r["pinocchio_loop_us"] for r in values)
            ratio = statistics.median(r["speedup_vs_pinocchio_loop"] for r in values)
            extra = ""
            if kernel == "simulate":
                fraction = statistics.median(r["fraction_of_mujoco_step"] for r in values)
                real_time = statistics.median(r["real_time_factor"] for r in values)
                extra = f" ({real_time:.0f}× real time; {fraction:.2f} of mujoco_step's speed, target ≥ 0.6)"
            print(f"| {kernel} | {ours:.1f} | {reference:.1f} | {ratio:.1f}×{extra} | {TARGETS.get((isa, kernel), '')} |")
        print()


if __name__ == "__main__":
    main()
