#!/usr/bin/env python3
"""usage: paired.py A.json B.json [...]: per-pair Error(R) of the model in each rcp-eval-pose
report (same pairs), with the paired difference to the first report (mean and its standard
error) and to ICP of the first report."""
import json, math, sys

def errs(path, who="model"):
    d = json.load(open(path))
    return [p["name"] for p in d["pairs"]], [p[who]["error_r_deg"] for p in d["pairs"]]

names0, base = errs(sys.argv[1])
_, icp = errs(sys.argv[1], "icp")
print(f"{len(base)} pairs; reference {sys.argv[1]}")
for path in sys.argv[1:]:
    names, e = errs(path)
    assert names == names0, f"{path}: other pairs"
    for label, ref in (("reference", base), ("ICP", icp)):
        d = [a - b for a, b in zip(e, ref)]
        m = sum(d) / len(d)
        sd = math.sqrt(sum((x - m) ** 2 for x in d) / (len(d) - 1))
        print(f"{path}: mean {sum(e)/len(e):.3f}; minus {label}: {m:+.3f} +- {sd/math.sqrt(len(d)):.3f} (SE)")
