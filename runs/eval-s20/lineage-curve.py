#!/usr/bin/env python3
"""One training curve for the shipped registration weights (README "At a glance").

The shipped weights come from four runs, each started from the checkpoint of the one before
(`start step` in each train.log): pose-s4 from scratch, pose-s5 at step 6977, pose-s6 at 7852,
pose-s7 at 8093, shipped as the weight average of step 8788. This keeps, from each run's
curve.csv, the validations before the next run took over, and writes them to
runs/pose-lineage/curve.csv. The in-training validation uses the same 10 pairs (validation
seeds 0-9) at the full protocol throughout, also during pose-s4's
rotation ramp; the loss columns changed meaning between runs (s6 added an overlap
term), so only the validation columns compare across the joins.

Run from the repository root, then draw it:
  python3 runs/eval-s20/lineage-curve.py
  target/release/rcp-curve runs/pose-lineage --out runs/pose-lineage/curve.png
"""
import os
import re

RUNS = ["pose-s4", "pose-s5", "pose-s6", "pose-s7"]


def start_step(run):
    with open(f"runs/{run}/train.log") as f:
        return int(re.search(r"start step (\d+)", f.read()).group(1))


def main():
    starts = [start_step(r) for r in RUNS] + [None]
    header, rows = None, []
    for run, end in zip(RUNS, starts[1:]):
        with open(f"runs/{run}/curve.csv") as f:
            lines = f.read().split("\n")
        header = header or lines[0]
        assert lines[0] == header, f"{run}: another curve.csv header"
        rows += [l for l in lines[1:] if l and (end is None or int(l.split(",")[0]) < end)]
    os.makedirs("runs/pose-lineage", exist_ok=True)
    with open("runs/pose-lineage/curve.csv", "w") as f:
        f.write("\n".join([header] + rows) + "\n")
    print(f"{len(rows)} validations, steps {rows[0].split(',')[0]}-{rows[-1].split(',')[0]}")


main()
