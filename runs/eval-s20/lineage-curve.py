#!/usr/bin/env python3
"""One training curve for the shipped registration weights (README "At a glance").

The shipped weights come from four runs, each started from the checkpoint of the one before
(`start step` in each train.log): pose-s4 from scratch, pose-s5 at step 6977, pose-s6 at 7852,
pose-s7 at 8093, shipped as the weight average of step 8788. This keeps, from each run's
curve.csv, the validations before the next run took over (and, in pose-s7, up to step 8788),
drops rows that a resume of the same run wrote again, and writes them to
runs/pose-lineage/curve.csv. The in-training validation uses the same 10 pairs (validation
seeds 0-9) at the full protocol throughout, also during pose-s4's rotation ramp (to step
3000). pose-s4's rows score its raw weights, pose-s5's to pose-s7's their weight average. The
loss columns changed meaning between runs (pose-s6 added an overlap term), so only the
validation columns compare across the joins.

Run from the repository root, then draw it:
  python3 runs/eval-s20/lineage-curve.py
  target/release/rcp-curve runs/pose-lineage --out runs/pose-lineage/curve.png
"""
import os
import re

RUNS = ["pose-s4", "pose-s5", "pose-s6", "pose-s7"]
SHIPPED_STEP = 8788


def start_step(run):
    with open(f"runs/{run}/train.log") as f:
        return int(re.search(r"start step (\d+)", f.read()).group(1))


def run_rows(run, end):
    """A run's validations before `end`; a resume that repeats steps replaces the older rows."""
    with open(f"runs/{run}/curve.csv") as f:
        lines = [l for l in f.read().split("\n") if l]
    rows = []
    for line in lines[1:]:
        step = int(line.split(",")[0])
        rows = [r for r in rows if int(r.split(",")[0]) < step]
        if step < end:
            rows.append(line)
    return lines[0], rows


def main():
    ends = [start_step(r) for r in RUNS[1:]] + [SHIPPED_STEP + 1]
    header, rows = None, []
    for run, end in zip(RUNS, ends):
        head, kept = run_rows(run, end)
        header = header or head
        assert head == header, f"{run}: another curve.csv header"
        rows += kept
    os.makedirs("runs/pose-lineage", exist_ok=True)
    with open("runs/pose-lineage/curve.csv", "w") as f:
        f.write("\n".join([header] + rows) + "\n")
    print(f"{len(rows)} validations, steps {rows[0].split(',')[0]}-{rows[-1].split(',')[0]}")


main()
