"""Replays the two-start gate (the network's answer and ICP's agree within 0.5 deg and 0.005,
both keep the cut) with one of two extra conditions, on pose_gate rows:
  --probe M: the answer of the third start (identity, centroids put together) either agrees
             with the network's or costs more than (1 + M) x the accepted answer's cost;
  --apart D: the two starts themselves lie at least D degrees apart.
python3 gate2.py FILE.tsv... [--probe M] [--apart D] [-v]"""
import csv, argparse
ap = argparse.ArgumentParser()
ap.add_argument('files', nargs='+')
ap.add_argument('--probe', type=float)
ap.add_argument('--apart', type=float)
ap.add_argument('-v', action='store_true')
a = ap.parse_args()
pairs = {}
for f in a.files:
    for row in csv.DictReader(open(f), delimiter='\t'):
        pairs.setdefault(row['pair'], {})[row['start']] = row
n = acc = ok_s = ok_g = 0
sr_sum = st_sum = gr_sum = gt_sum = 0.0
worse = []
F = float
for name, rows in sorted(pairs.items()):
    if len(rows) != 3:
        continue
    n += 1
    net, icp, cen = rows['network'], rows['icp'], rows['centroid']
    sr, st = F(net['served_r']), F(net['served_t'])
    gr, gt = sr, st
    agree = F(net['apart_r']) <= 0.5 and F(net['apart_t']) <= 0.005 \
        and F(net['cut']) <= 0.0015 and F(icp['cut']) <= 0.0015
    best = min((net, icp), key=lambda r: F(r['cost']))
    if agree and a.probe is not None:
        # centroid row's apart is to the network's answer (rows are cyclic: centroid -> network)
        probe_agrees = F(cen['apart_r']) <= 0.5 and F(cen['apart_t']) <= 0.005
        agree = probe_agrees or F(cen['cost']) > (1 + a.probe) * F(best['cost'])
    if agree and a.apart is not None:
        agree = F(net['starts_apart_r']) >= a.apart
    if agree:
        acc += 1
        gr, gt = F(best['r']), F(best['t'])
        if a.v or gr > sr + 0.3 or gt > st + 0.005:
            worse.append(f"  {name}: {sr:.2f}/{st:.4f} -> {gr:.2f}/{gt:.4f} cost {best['cost']} served {net['served_cost']} probe {cen['cost']} ({cen['r']} deg) starts apart {net['starts_apart_r']}")
    sr_sum += sr; st_sum += st; gr_sum += gr; gt_sum += gt
    ok_s += sr < 2 and st < 0.02; ok_g += gr < 2 and gt < 0.02
print(f"{n} pairs, {acc} accepted ({100*acc/max(n,1):.0f} %); served {sr_sum/n:.3f}/{st_sum/n:.4f} {ok_s} ok; gated {gr_sum/n:.3f}/{gt_sum/n:.4f} {ok_g} ok")
print('\n'.join(worse))
