#!/bin/bash
# usage: sweep100.sh RUN...: eval100.sh on every snapshot runs/pose-RUN/snapshots/step-N.safetensors
# not yet evaluated (label RUN-ema-stepN), then a table of all reports here, best first.
here=$(cd "$(dirname "$0")" && pwd)
cd /work/main
for run in "$@"; do
  for w in runs/pose-$run/snapshots/step-*.safetensors; do
    [ -e "$w" ] || continue
    s=$(basename "$w" .safetensors); s=${s#step-}
    [ -e "$here/$run-ema-step$s-val100-seed3000000-it7.md" ] || nice -n 2 "$here/eval100.sh" "$run-ema-step$s" "$w"
  done
done
{
  echo "| weights | Error(R) deg | Error(t) | median Error(R) | median Error(t) | MAE(R) deg |"
  echo "|---|---|---|---|---|---|"
  for f in "$here"/*-val100-seed3000000-it7.md; do
    l=$(basename "$f" -val100-seed3000000-it7.md)
    grep -E '^\| RCP pose \|' "$f" | awk -F'|' -v l="$l" '{printf "| %s | %s | %s | %s | %s | %s |\n", l, $5, $6, $7, $8, $3}'
  done | sort -t'|' -k3 -g
  grep -E '^\| ICP' "$here/shipped-val100-seed3000000-it7.md" | awk -F'|' '{printf "| ICP (same run) | %s | %s | %s | %s | %s |\n", $5, $6, $7, $8, $3}'
} > "$here/sweep100-table.md"
cat "$here/sweep100-table.md"
