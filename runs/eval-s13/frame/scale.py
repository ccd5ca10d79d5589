#!/usr/bin/env python3
"""scale.py IN OUT FACTOR [DX DY DZ]: copy pair folders with every cloud scaled by FACTOR about the origin, then moved by D (the transform follows)"""
import os, sys, struct, ast
src, dst, f = sys.argv[1], sys.argv[2], float(sys.argv[3])
d3 = [float(x) for x in sys.argv[4:7]] if len(sys.argv) > 4 else [0.0, 0.0, 0.0]
def read(p):
    b = open(p, 'rb').read(); hl = struct.unpack('<H', b[8:10])[0]
    h = ast.literal_eval(b[10:10+hl].decode()); assert h['descr'] in ('<f4', '<f8'), h
    fmt = 'f' if h['descr'] == '<f4' else 'd'; n = (len(b) - 10 - hl) // struct.calcsize(fmt)
    return b[:10+hl], list(struct.unpack('<%d%s' % (n, fmt), b[10+hl:])), fmt
def write(p, head, vals, fmt): open(p, 'wb').write(head + struct.pack('<%d%s' % (len(vals), fmt), *vals))
for d in sorted(x for x in os.listdir(src) if os.path.isdir(f"{src}/{x}")):
    os.makedirs(f'{dst}/{d}', exist_ok=True)
    for c in ('src', 'tgt'):
        h, v, fm = read(f'{src}/{d}/{c}.npy'); write(f'{dst}/{d}/{c}.npy', h, [x * f + d3[i % 3] for i, x in enumerate(v)], fm)
    h, v, fm = read(f'{src}/{d}/transform.npy')
    for r in range(3): v[4*r+3] = v[4*r+3] * f + d3[r] - sum(v[4*r+k] * d3[k] for k in range(3))
    write(f'{dst}/{d}/transform.npy', h, v, fm)
