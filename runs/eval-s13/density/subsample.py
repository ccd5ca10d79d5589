#!/usr/bin/env python3
"""subsample.py IN OUT N: copy pair folders with each cloud cut to N random rows (seeded)"""
import os, sys, struct, random
src, dst, n = sys.argv[1], sys.argv[2], int(sys.argv[3])
for d in sorted(x for x in os.listdir(src) if os.path.isdir(f"{src}/{x}")):
    os.makedirs(f'{dst}/{d}', exist_ok=True)
    for c in ('src', 'tgt'):
        b = open(f'{src}/{d}/{c}.npy', 'rb').read(); hl = struct.unpack('<H', b[8:10])[0]
        rows = (len(b) - 10 - hl) // 12; body = b[10+hl:]
        keep = sorted(random.Random(f'{d}{c}').sample(range(rows), min(n, rows)))
        head = b[10:10+hl].decode().replace(f'({rows},', f'({len(keep)},')
        head = head.rstrip('\n').rstrip() ; pad = (64 - (10 + len(head) + 1) % 64) % 64
        head = head + ' ' * pad + '\n'
        out = b[:8] + struct.pack('<H', len(head)) + head.encode() + b''.join(body[12*i:12*i+12] for i in keep)
        open(f'{dst}/{d}/{c}.npy', 'wb').write(out)
    open(f'{dst}/{d}/transform.npy', 'wb').write(open(f'{src}/{d}/transform.npy', 'rb').read())
