#!/usr/bin/env python3
"""cutrules.py NAME:PAIRDIR ...: served Error(R)/Error(t) under acceptance rules for the second search,
from /tmp/cut/NAME.log (CUTLOG lines of rcp-eval-pose-s13log) and /tmp/cut/NAME.json"""
import json, sys, struct, math, os
def npy(p):
    b = open(p, 'rb').read(); hl = struct.unpack('<H', b[8:10])[0]; n = (len(b) - 10 - hl) // 8
    return struct.unpack('<%dd' % n, b[10+hl:])
def mat(v): return [[v[4*r+c] for c in range(4)] for r in range(4)]
def errs(m, g):
    R = [[m[r][c] for c in range(3)] for r in range(3)]; G = [[g[r][c] for c in range(3)] for r in range(3)]
    tr = sum(G[k][i]*R[k][i] for i in range(3) for k in range(3))  # trace(G^T R)
    ang = math.degrees(math.acos(max(-1, min(1, (tr - 1) / 2))))
    d = [m[r][3] - g[r][3] for r in range(3)]
    t = math.sqrt(sum(sum(G[k][i]*d[k] for k in range(3))**2 for i in range(3)))
    return ang, t
rules = ['shipped', 'never', 'strict', 'half']
tot = {r: [] for r in rules}
for arg in sys.argv[1:]:
    name, pdir = arg.split(':')
    lines = [l.split() for l in open(f'/tmp/cut/{name}.log') if l.startswith('CUTLOG')]
    rep = json.load(open(f'/tmp/cut/{name}.json'))['pairs']
    assert len(lines) == 2 * len(rep), (len(lines), len(rep))
    dirs = sorted(x for x in os.listdir(pdir) if os.path.isdir(f'{pdir}/{x}'))
    res = {r: [] for r in rules}; nd = 0
    for i, p in enumerate(rep):
        L = lines[2*i]; served = (p['refined']['error_r_deg'], p['refined']['error_t'])
        if L[1] == 'none':
            for r in rules: res[r].append(served)
            continue
        nd += 1
        c1, c2 = float(L[2]), float(L[3])
        a = [float(x) for x in L[4].split(',')]; b = [float(x) for x in L[5].split(',')]
        A = [a[0:4], a[4:8], a[8:12], [0, 0, 0, 1]]; B = [b[0:4], b[4:8], b[8:12], [0, 0, 0, 1]]
        g = mat(npy(f'{pdir}/{dirs[i]}/transform.npy'))
        ea, eb = errs(A, g), errs(B, g)
        assert abs(eb[0] - served[0]) < 1e-3, (eb, served)
        pick = {'shipped': eb, 'never': ea, 'strict': eb if c2 <= 0.0015 else ea, 'half': eb if c2 <= max(0.0015, 0.5 * c1) else ea}
        for r in rules: res[r].append(pick[r])
        print(f'  {name} {dirs[i]} cut {c1:.4f} -> {c2:.4f}  first {ea[0]:6.2f} {ea[1]:.4f}  second {eb[0]:6.2f} {eb[1]:.4f}')
    print(name, 'doubted', nd, 'of', len(rep))
    for r in rules:
        e = res[r]; tot[r] += e
        print(f'   {r:8s} R {sum(x[0] for x in e)/len(e):.3f} t {sum(x[1] for x in e)/len(e):.4f} ok {sum(1 for x in e if x[0] < 2 and x[1] < 0.02)}')
print('pooled')
for r in rules:
    e = tot[r]; print(f'   {r:8s} n {len(e)} R {sum(x[0] for x in e)/len(e):.3f} t {sum(x[1] for x in e)/len(e):.4f} ok {sum(1 for x in e if x[0] < 2 and x[1] < 0.02)}')
