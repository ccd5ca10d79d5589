#!/usr/bin/env python3
"""The served pose, the network alone, ICP and the refinement without the network, over every
check split that no choice looked at (README "Accuracy", "At a glance"), from the committed
reports of the served default. Each split's newest whole report is used: nothing served
changed after session 17, and the session-16 and session-17 re-runs moved no pair of the
reports from session 15 listed here (runs/eval-s17/s17-figures.sh prints that).

Run from the repository root: python3 runs/eval-s20/pooled.py
"""
import json

SPLITS = {
    "reported 1000000-1000049": ["runs/eval-s17/served/1000000.json"],
    "11000000-11000099": ["runs/eval-s15/served/11000000-early.json"],
    "19000000-19000199": [
        "runs/eval-s15/served/19000000-early.json",
        "runs/eval-s15/served/19000100-early.json",
    ],
    "23000000-23000199": [
        "runs/eval-s17/served/23000000.json",
        "runs/eval-s17/served/23000100.json",
    ],
    "25000000-25000199": [
        "runs/eval-s18/served/25000000.json",
        "runs/eval-s18/served/25000100.json",
    ],
    "29000000-29000199 (session 20)": [
        "runs/eval-s20/final/29000000.json",
        "runs/eval-s20/final/29000100.json",
    ],
}
METHODS = [
    ("served", "refined"),
    ("refinement without the network", "icp_refined"),
    ("network alone", "model"),
    ("ICP from identity", "icp"),
]


def summary(pairs, key):
    r = [p[key]["error_r_deg"] for p in pairs]
    t = [p[key]["error_t"] for p in pairs]
    ok = sum(1 for a, b in zip(r, t) if a < 2 and b < 0.02)
    return f"{sum(r) / len(r):.2f} / {sum(t) / len(t):.4f}, {ok} of {len(pairs)}"


def main():
    pooled = []
    print("| split | " + " | ".join(m for m, _ in METHODS) + " |")
    print("|---" * (len(METHODS) + 1) + "|")
    for split, files in SPLITS.items():
        pairs = [p for f in files for p in json.load(open(f))["pairs"]]
        pooled += pairs
        print(f"| {split} | " + " | ".join(summary(pairs, k) for _, k in METHODS) + " |")
    print(f"| pooled | " + " | ".join(summary(pooled, k) for _, k in METHODS) + " |")


main()
