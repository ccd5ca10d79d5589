#!/bin/sh
# Session 20: rcpctl pose round trips on validation pair 9000004 sampled with 16384 points per
# shape (11469 per cloud; /tmp/s20d16384/000004 from cap.sh), one rcpd with one worker at a
# time, the default (subsets of 2048) and --pose-search-max-points 0, twice each; then the two
# pairs of every-dense.sh with the default cap. Run from the repository root.
P=/tmp/s20d16384/000004
for v in default 0; do
  S=s20rt-$v
  if [ $v = default ]; then X=""; else X="--pose-search-max-points 0"; fi
  runs/bin/rcpd-s20c --service $S --workers 1 $X > /tmp/$S.log 2>&1 &
  D=$!
  sleep 6
  echo "== rcpd $X"; grep -o "pose_refine=.*" /tmp/$S.log
  for i in 1 2; do
    target/release/rcpctl --service $S --timeout-ms 120000 pose $P/src.npy $P/tgt.npy --output /tmp/$S.npy | tail -1
  done
  python3 -c "
import numpy as np
a=np.load('/tmp/$S.npy'); t=np.load('$P/transform.npy'); d=a[:3,:3].T@t[:3,:3]
print('off the truth: %.3f deg, %.4f' % (np.degrees(np.arccos(np.clip((np.trace(d)-1)/2,-1,1))), np.linalg.norm(a[:3,3]-t[:3,3])))"
  kill $D; wait $D
done
echo "== rcp-eval-pose /tmp/s20big (seeds 31000000-31000001), the default cap"
RAYON_NUM_THREADS=1 CANDLE_NUM_THREADS=1 MIMALLOC_PURGE_DELAY=-1 runs/bin/rcp-eval-pose-s20c /tmp/s20big \
  --iterations 7 --refine-plane --json runs/eval-s20/cap/s31-cap.json 2>/dev/null | sed -n 5,8p
