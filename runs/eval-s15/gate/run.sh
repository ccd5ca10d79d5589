#!/usr/bin/env bash
# run.sh SEED:COUNT...: pose_gate rows of simulated validation pairs into runs/eval-s15/gate/SEED.tsv
cd /work/main; export RAYON_NUM_THREADS=1 CANDLE_NUM_THREADS=1 MIMALLOC_PURGE_DELAY=-1
for it in "$@"; do runs/bin/pose_gate sim ${it#*:} ${it%:*} > runs/eval-s15/gate/${it%:*}.tsv; done
