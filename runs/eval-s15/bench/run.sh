#!/usr/bin/env bash
# run.sh: criterion, one thread, the pose refinement's benches of the whole search and of the
# early answer (session 15), after wait-quiet; log here
cd /work/main
../shared/tools/wait-quiet 2>&1 | tail -1
date
RAYON_NUM_THREADS=1 cargo bench -p rcp-benches --bench refine -- 'plane-served/|plane-agreed' 2>&1 | tee runs/eval-s15/bench/criterion.log
date
