#!/usr/bin/env bash
# s13-scale.sh K SEED:COUNT...: the refinement run on clouds scaled by K (temporary build rcp-eval-pose-s13scale)
cd /work/main; export RAYON_NUM_THREADS=1 CANDLE_NUM_THREADS=1 MIMALLOC_PURGE_DELAY=-1 RCP_EXP_SCALE=$1; shift
for sc in "$@"; do set -- ${sc/:/ }
  runs/bin/rcp-eval-pose-s13scale --sim val --count $2 --seed $1 --iterations 7 --refine-plane --json /tmp/scale/$1-k$RCP_EXP_SCALE.json > /tmp/scale/$1-k$RCP_EXP_SCALE.md 2>&1
done
