#!/usr/bin/env bash
# s14-final.sh TAG STRIDE ITEM...: rcp-eval-pose --refine-plane --search-stride STRIDE (7 iterations)
# into runs/eval-s14/final; ITEM is SEED:COUNT (simulated validation pairs), a folder of pair
# folders, or meshes:SEED (pose_meshes /work/meshes 40 SEED 7 STRIDE)
cd /work/main; export RAYON_NUM_THREADS=1 CANDLE_NUM_THREADS=1 MIMALLOC_PURGE_DELAY=-1
T=$1; S=$2; shift 2; O=runs/eval-s14/final
for it in "$@"; do
  if [[ $it == meshes:* ]]; then runs/bin/pose_meshes-s14b /work/meshes 40 ${it#meshes:} 7 $S > $O/meshes-${it#meshes:}-$T.log 2>&1
  elif [[ -d $it ]]; then n=$(basename $it); runs/bin/rcp-eval-pose-s14b $it --iterations 7 --refine-plane --search-stride $S --json $O/$n-$T.json > $O/$n-$T.md 2> $O/$n-$T.err
  else set -- ${it/:/ }; runs/bin/rcp-eval-pose-s14b --sim val --count $2 --seed $1 --iterations 7 --refine-plane --search-stride $S --json $O/$1-$T.json > $O/$1-$T.md 2> $O/$1-$T.err; fi
done
