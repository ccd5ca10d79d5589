#!/bin/bash
# usage: sweep.sh RUN... (e.g. s5 s5b)
# Evaluates every snapshot runs/pose-RUN/snapshots/step-N.safetensors (EMA weights) not yet
# evaluated on the selection split (evalsel.sh, label RUN-ema-stepN) and rewrites sweep-table.md
# from all reports in this folder.
here=$(cd "$(dirname "$0")" && pwd)
cd /work/main
for run in "$@"; do
  for w in runs/pose-$run/snapshots/step-*.safetensors; do
    [ -e "$w" ] || continue
    s=$(basename "$w" .safetensors); s=${s#step-}
    [ -e "$here/$run-ema-step$s-sel20-it7.md" ] || nice -n 2 "$here/evalsel.sh" "$run-ema-step$s" "$w"
  done
done
{
  echo "| weights | Error(R) deg | Error(t) | median Error(R) | median Error(t) | MAE(R) deg |"
  echo "|---|---|---|---|---|---|"
  for f in $(ls "$here"/*-sel20-it7.md | sort -V); do
    l=$(basename "$f" -sel20-it7.md)
    grep -E '^\| RCP pose \|' "$f" | awk -F'|' -v l="$l" '{printf "| %s | %s | %s | %s | %s | %s |\n", l, $5, $6, $7, $8, $3}'
  done
  grep -E '^\| ICP' "$here/shipped-sel20-it7.md" | awk -F'|' '{printf "| ICP (same run) | %s | %s | %s | %s | %s |\n", $5, $6, $7, $8, $3}'
} > "$here/sweep-table.md"
cat "$here/sweep-table.md"
