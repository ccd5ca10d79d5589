#!/bin/sh
# Session 20: one last look, chosen before it ran, at a split nothing has seen
# (seeds 29000000-29000199) and at real meshes with a new seed (2000): the served default
# (--refine-plane), the network alone and ICP in the same report. Two halves in parallel,
# one thread each. Run from the repository root.
E="env RAYON_NUM_THREADS=1 CANDLE_NUM_THREADS=1 MIMALLOC_PURGE_DELAY=-1"
O=runs/eval-s20/final
for s in 29000000 29000100; do
  $E runs/bin/rcp-eval-pose-s20 --sim val --count 100 --seed $s --iterations 7 --refine-plane \
    --json $O/$s.json > $O/$s.md 2> $O/$s.err &
done
wait
$E runs/bin/pose_meshes-s20 /work/meshes 40 2000 7 > $O/meshes-2000.log 2>&1
