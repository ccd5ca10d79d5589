#!/usr/bin/env python3
"""pooled14.py TAG...: pooled served Error(R)/Error(t) over the selection splits (runs/eval-s14/sel), ok count, ms/pair, meshes line"""
import json, sys, glob, statistics as st, re
for tag in sys.argv[1:]:
    r=[];t=[];ms=[];n0=[]
    for s in [3000000,5000000,7000000,9000000]:
        try: d=json.load(open(f'/work/main/runs/eval-s14/sel/sel-{s}-{tag}.json'))
        except Exception: continue
        r+= [p['refined']['error_r_deg'] for p in d['pairs']]; t+=[p['refined']['error_t'] for p in d['pairs']]
        ms.append(d.get('mean_refined_ms',0)*len(d['pairs']))
    ok=sum(1 for a,b in zip(r,t) if a<2 and b<0.02)
    m=''
    for f in glob.glob(f'/work/main/runs/eval-s14/sel/meshes-*-{tag}.log'):
        L=[l for l in open(f) if l.startswith('served:')]
        if L: m+=" | meshes: "+re.sub(r'served: ','',L[0].strip())
    print(f"{tag:10s} n={len(r)} R {st.mean(r):.3f} t {st.mean(t):.4f} ok {ok} >5 {sum(a>5 for a in r)} ms/pair {sum(ms)/max(len(r),1):.0f}{m}")
