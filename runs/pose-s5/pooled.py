#!/usr/bin/env python3
"""Pooled Error(R) over the selection split (20 pairs, seeds 2000000..) and the fresh split
(100 pairs, seeds 3000000..) for every weights label evaluated on both: the session-5
selection criterion (120 pairs; the reported 50 stay for confirmation). Prints a table, best first."""
import glob, json, os
here = os.path.dirname(os.path.abspath(__file__))
rows = []
for f in glob.glob(f"{here}/fresh100/*-val100-seed3000000-it7.json"):
    label = os.path.basename(f)[: -len("-val100-seed3000000-it7.json")]
    s = f"{here}/selection/{label}-sel20-it7.json"
    if not os.path.exists(s):
        continue
    a, b = json.load(open(s)), json.load(open(f))
    e = [p["model"]["error_r_deg"] for p in a["pairs"] + b["pairs"]]
    t = [p["model"]["error_t"] for p in a["pairs"] + b["pairs"]]
    rows.append((sum(e) / len(e), label, a["model"]["error_r_deg"], b["model"]["error_r_deg"], sum(t) / len(t), len(e)))
icp_a = json.load(open(f"{here}/selection/shipped-sel20-it7.json"))
icp_b = json.load(open(f"{here}/fresh100/shipped-val100-seed3000000-it7.json"))
e = [p["icp"]["error_r_deg"] for p in icp_a["pairs"] + icp_b["pairs"]]
t = [p["icp"]["error_t"] for p in icp_a["pairs"] + icp_b["pairs"]]
rows.append((sum(e) / len(e), "ICP (identity start)", icp_a["icp"]["error_r_deg"], icp_b["icp"]["error_r_deg"], sum(t) / len(t), len(e)))
print("| weights | Error(R) 120 pairs | selection 20 | fresh 100 | Error(t) 120 pairs |")
print("|---|---|---|---|---|")
for m, l, a, b, t, n in sorted(rows):
    print(f"| {l} | {m:.3f} | {a:.3f} | {b:.3f} | {t:.4f} |")
