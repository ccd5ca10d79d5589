"""Replays gate rules on pose_gate rows: a pair is accepted early when two of the given
starts' answers agree (within --deg and --dist) and both keep the cut (cut cost <= --cut);
the accepted answer is the lower-cost one of the agreeing two. Prints what the accepted
answers score against the served pose and the truth.
python3 gate.py FILE.tsv... [--starts network,icp] [--deg D] [--dist X] [--cut C] [-v]"""
import csv, argparse, itertools
ap = argparse.ArgumentParser()
ap.add_argument('files', nargs='+')
ap.add_argument('--starts', default='network,icp')
ap.add_argument('--deg', type=float, default=0.5)
ap.add_argument('--dist', type=float, default=0.005)
ap.add_argument('--cut', type=float, default=0.0015)
ap.add_argument('-v', action='store_true')
a = ap.parse_args()
starts = a.starts.split(',')
pairs = {}
for f in a.files:
    for row in csv.DictReader(open(f), delimiter='\t'):
        pairs.setdefault(row['pair'], {})[row['start']] = row
order = ['network', 'icp', 'centroid']
def apart(rows, x, y):
    # each row holds its distance to the next start's answer (the last to the first's)
    i, j = order.index(x), order.index(y)
    if (i + 1) % 3 == j:
        r = rows[x]
    else:
        r = rows[y]
    return float(r['apart_r']), float(r['apart_t'])
n = acc = 0
tot = dict(sr=0., st=0., gr=0., gt=0., oks=0, okg=0, mss=0., msg=0.)
worse = []
for name, rows in pairs.items():
    if len(rows) != 3:
        continue
    n += 1
    s = rows['network']
    sr, st = float(s['served_r']), float(s['served_t'])
    gate_ms = sum(float(rows[x]['ms']) for x in starts) + (float(s['net_ms']) if 'network' in starts else 0)
    chosen = None
    for x, y in itertools.combinations(starts, 2):
        dr, dt = apart(rows, x, y)
        if dr <= a.deg and dt <= a.dist and all(float(rows[z]['cut']) <= a.cut for z in (x, y)):
            best = min((rows[x], rows[y]), key=lambda r: float(r['cost']))
            if chosen is None or float(best['cost']) < float(chosen['cost']):
                chosen = best
    gr, gt = sr, st
    ms = float(s['served_ms']) + gate_ms - (float(s['net_ms']) if 'network' in starts else 0)
    if chosen is not None:
        acc += 1
        gr, gt = float(chosen['r']), float(chosen['t'])
        ms = gate_ms
        if a.v or gr > sr + 0.3 or gt > st + 0.005:
            worse.append((name, sr, st, gr, gt, chosen['start'], chosen['cost'], s['served_cost']))
    tot['sr'] += sr; tot['st'] += st; tot['gr'] += gr; tot['gt'] += gt
    tot['oks'] += sr < 2 and st < 0.02
    tot['okg'] += gr < 2 and gt < 0.02
    tot['mss'] += float(s['served_ms']); tot['msg'] += ms
print(f"starts {a.starts}: {n} pairs, {acc} accepted early ({100*acc/max(n,1):.0f} %)")
print(f"  served: {tot['sr']/n:.3f} deg / {tot['st']/n:.4f}, {tot['oks']} ok, {tot['mss']/n:.0f} ms")
print(f"  gated : {tot['gr']/n:.3f} deg / {tot['gt']/n:.4f}, {tot['okg']} ok, {tot['msg']/n:.0f} ms (sum of parts)")
for w in worse:
    print("   ", "accepted, worse:" if not a.v else "", *w)
