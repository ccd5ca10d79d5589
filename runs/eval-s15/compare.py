#!/usr/bin/env python3
"""compare.py NEW.json:BASE.json ...: pooled served Error(R) / Error(t), pairs under 2 deg and
0.02, over 5 deg, pairs the two starts' agreement answered; and every pair that moved by more
than 0.3 deg or 0.005 between the base report and the new one"""
import json, sys, statistics as st
new_r, new_t, base_r, base_t, agreed, moved = [], [], [], [], 0, []
for arg in sys.argv[1:]:
    n_path, b_path = arg.split(':')
    n, b = json.load(open(n_path)), json.load(open(b_path))
    for p, q in zip(n['pairs'], b['pairs']):
        assert p['name'] == q['name']
        a, c = p['refined'], q['refined']
        new_r.append(a['error_r_deg']); new_t.append(a['error_t'])
        base_r.append(c['error_r_deg']); base_t.append(c['error_t'])
        agreed += p.get('refined_path') == 'agreed'
        if abs(a['error_r_deg'] - c['error_r_deg']) > 0.3 or abs(a['error_t'] - c['error_t']) > 0.005:
            moved.append(f"  {p['name']} {p.get('refined_path')}: {c['error_r_deg']:.2f} / {c['error_t']:.4f} -> {a['error_r_deg']:.2f} / {a['error_t']:.4f}")
def line(name, r, t):
    ok = sum(x < 2 and y < 0.02 for x, y in zip(r, t))
    return f"{name}: {st.mean(r):.3f} deg / {st.mean(t):.4f}, {ok} of {len(r)} ok, {sum(x > 5 for x in r)} over 5 deg"
print(line('base', base_r, base_t))
print(line('new ', new_r, new_t) + f", {agreed} answered by agreement ({100*agreed/len(new_r):.0f} %)")
print('\n'.join(moved))
