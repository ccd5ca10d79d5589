#!/bin/sh
# Session 20: what the served refinement did before the search cap, on the two pairs that
# showed it (validation seeds 31000000-31000001 sampled with 16384 points per shape, 11469
# per cloud: `rcp-sim pose --split val --count 2 --seed 31000000 --points 16384 --out
# /tmp/s20big`), every point searched (`--search-max-points 0`, the code path of every
# earlier session), under perf. Run from the repository root.
O=runs/eval-s20/cap
RAYON_NUM_THREADS=1 CANDLE_NUM_THREADS=1 MIMALLOC_PURGE_DELAY=-1 perf record -F 100 -g -o /tmp/s20perf-every.data \
  runs/bin/rcp-eval-pose-s20b /tmp/s20big --iterations 7 --refine-plane --search-max-points 0 \
  --json $O/s31-every.json > $O/s31-every.md 2> $O/s31-every.err
perf report -i /tmp/s20perf-every.data --no-children --sort symbol -g none 2>/dev/null \
  | grep -v "^#" | grep "%" | head -15 > $O/s31-every-perf.txt
