#!/usr/bin/env bash
# s15-eval.sh TAG EARLY STRIDE ITEM...: rcp-eval-pose --refine-plane --early-accept EARLY
# --search-stride STRIDE (7 iterations) into runs/eval-s15/served; ITEM is SEED:COUNT (simulated
# validation pairs), a folder of pair folders, or meshes:SEED (pose_meshes /work/meshes 40 SEED 7
# STRIDE EARLY); BIN and MESHBIN name other binaries in runs/bin
cd /work/main; export RAYON_NUM_THREADS=1 CANDLE_NUM_THREADS=1 MIMALLOC_PURGE_DELAY=-1
T=$1; E=$2; S=$3; shift 3; O=runs/eval-s15/served
for it in "$@"; do
  if [[ $it == meshes:* ]]; then runs/bin/${MESHBIN:-pose_meshes-s15p} /work/meshes 40 ${it#meshes:} 7 $S $E > $O/meshes-${it#meshes:}-$T.log 2>&1
  elif [[ -d $it ]]; then n=$(basename $it); runs/bin/${BIN:-rcp-eval-pose-s15p} $it --iterations 7 --refine-plane --early-accept $E --search-stride $S --json $O/$n-$T.json > $O/$n-$T.md 2> $O/$n-$T.err
  else set -- ${it/:/ }; runs/bin/${BIN:-rcp-eval-pose-s15p} --sim val --count $2 --seed $1 --iterations 7 --refine-plane --early-accept $E --search-stride $S --json $O/$1-$T.json > $O/$1-$T.md 2> $O/$1-$T.err; fi
done
