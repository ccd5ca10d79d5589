#!/usr/bin/env python3
"""moves.py NEW.json:BASE.json ...: the largest changes of the pairs answered early (Error(R)
deg, Error(t)), and whether any pair not answered early changed at all"""
import json, sys
worst_r = worst_t = (0, '')
changed_searched = 0
for arg in sys.argv[1:]:
    n, b = (json.load(open(x)) for x in arg.split(':'))
    for p, q in zip(n['pairs'], b['pairs']):
        a, c = p['refined'], q['refined']
        dr, dt = a['error_r_deg'] - c['error_r_deg'], a['error_t'] - c['error_t']
        if p['refined_path'] == 'agreed':
            worst_r = max(worst_r, (dr, p['name']))
            worst_t = max(worst_t, (dt, p['name']))
        elif abs(dr) > 1e-9 or abs(dt) > 1e-9:
            changed_searched += 1
print(f"largest worsening, answered early: Error(R) +{worst_r[0]:.3f} ({worst_r[1]}), Error(t) +{worst_t[0]:.4f} ({worst_t[1]})")
print(f"pairs not answered early whose errors changed: {changed_searched}")
