#!/usr/bin/env python3
"""Served figures of whole splits with some pairs evaluated again.

The far-slide search runs only after both searches' answers broke the cut, so every other
pair is answered as before. This replaces, in each base report (a whole split), the pairs
that a new report also holds, and prints Error(R) / Error(t), pairs under 2 deg and 0.02,
before and after, and every pair that moved.

python3 merge.py --new NEW.json... --base BASE.json...
"""
import argparse
import json


def summary(pairs):
    r = [p["error_r_deg"] for p in pairs]
    t = [p["error_t"] for p in pairs]
    ok = sum(1 for p in pairs if p["error_r_deg"] < 2 and p["error_t"] < 0.02)
    return f"{sum(r) / len(r):.2f} / {sum(t) / len(t):.4f}, {ok} of {len(pairs)}"


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--new", nargs="+", required=True)
    ap.add_argument("--base", nargs="+", required=True)
    a = ap.parse_args()
    new = {}
    for f in a.new:
        for p in json.load(open(f))["pairs"]:
            new[p["name"].removeprefix("sim-")] = p
    pooled_old, pooled_new = [], []
    for f in a.base:
        old = [(p["name"].removeprefix("sim-"), p) for p in json.load(open(f))["pairs"]]
        before = [p["refined"] for _, p in old]
        after = [new[n]["refined"] if n in new else p["refined"] for n, p in old]
        moved = [
            f"{n} {p['refined']['error_r_deg']:.2f}/{p['refined']['error_t']:.3f} -> "
            f"{new[n]['refined']['error_r_deg']:.2f}/{new[n]['refined']['error_t']:.3f} ({new[n]['refined_path']})"
            for n, p in old
            if n in new and new[n]["refined"] != p["refined"]
        ]
        print(f"{f}: {summary(before)}  ->  {summary(after)}")
        for m in moved:
            print("   ", m)
        pooled_old += before
        pooled_new += after
    print(f"pooled: {summary(pooled_old)}  ->  {summary(pooled_new)}")


main()
