#!/bin/bash
# usage: evalsnap.sh STEP [extra eval args]; exports /tmp/s4snap/stepSTEP and evaluates on the selection split
s=$1; shift
mkdir -p /tmp/r/pose-snap$s
cp /tmp/s4snap/step$s.safetensors /tmp/r/pose-snap$s/checkpoint.safetensors
cd /work/main
runs/bin/rcp-train-pose --runs /tmp/r --name snap$s --export-weights /tmp/s4snap/w$s.safetensors >/dev/null 2>&1
RAYON_NUM_THREADS=1 CANDLE_NUM_THREADS=1 runs/bin/rcp-eval-pose --sim val --count 20 --seed 2000000 --weights /tmp/s4snap/w$s.safetensors --iterations 7 "$@" --json /tmp/s4snap/sel$s$(echo "$@" | tr -d ' -').json > /tmp/s4snap/sel$s$(echo "$@" | tr -d ' -').md 2>&1
echo "step $s $@"; grep -E "^\| RCP|^\| ICP" /tmp/s4snap/sel$s$(echo "$@" | tr -d ' -').md
