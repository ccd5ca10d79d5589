#!/bin/sh
# The session-17 tables (README "Registration as served" step 10, pose/README "Session 17")
# from the committed reports. The feature search runs only where every earlier search left
# the answer over the cut doubt ("still_doubted" in session 16's reports), so only those pairs
# can change. How the reports were made (commit of session 17, `rcp-eval-pose ... --refine-plane
# --iterations 7`, one thread each):
#   - diag/seven.json: the 7 protocol pairs still doubted in session 16's reports (15000128,
#     17000006, 17000084, 17000121, 17000191, 21000127, 7000005), each written by
#     `target/release/rcp-sim pose --split val --count 1 --seed S --out /tmp/s17gen/S` and
#     run as one folder of links (`rcp-eval-pose DIR ...`);
#   - served/s13view.json: the 30 depth-camera views (`rcp-sim pose --split val --count 30
#     --seed 3000000 --crop view`), run whole;
#   - served/23000000.json, 23000100.json: the new fresh split, `--sim val --count 100 --seed
#     23000000|23000100`, run whole after the choice.
# Each split prints twice: session 15's reports with session 16's pairs merged ("after" =
# session 16), then with this session's pairs merged too ("after" = now). merge.py: a later
# --new report overrides an earlier one.
cd "$(dirname "$0")"
B=../eval-s15/served
S16="../eval-s16/diag/doubted-a.json ../eval-s16/diag/doubted-b.json ../eval-s16/diag/far12-guard.json"
M=../eval-s16/merge.py
for split in "3000000 5000000 7000000 9000000" "15000000 15000100" "17000000 17000100" \
    "1000000" "11000000" "19000000 19000100"; do
    base=""
    for s in $split; do base="$base $B/$s-early.json"; done
    echo "== $split: session 16"
    python3 $M --new $S16 --base $base | grep pooled
    echo "== $split: now"
    python3 $M --new $S16 diag/seven.json --base $base
done
echo "== fresh 21000000-21000199: session 16 -> now"
python3 $M --new ../eval-s16/diag/far12-guard.json diag/seven.json --base \
    ../eval-s16/served/21000000-far.json ../eval-s16/served/21000100-far.json
echo "== views: session 16 -> now"
python3 $M --new served/s13view.json --base ../eval-s16/served/s13view-guard.json
echo "== fresh 23000000-23000199 (new; whole)"
python3 $M --new served/23000000.json --base served/23000000.json served/23000100.json | grep pooled
