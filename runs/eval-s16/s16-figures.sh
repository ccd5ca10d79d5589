#!/bin/sh
# The session-16 tables (README "Registration as served" step 9, pose/README "Session 16")
# from the committed reports. How the reports were made:
#   - the 60 protocol pairs that went to the second search in session 15's reports
#     (runs/eval-s15/served/*-early.json, refined_path "searched_again" there), each written
#     by `target/release/rcp-sim pose --split val --count 1 --seed S --out /tmp/s16gen/S` and
#     run as folders: `rcp-eval-pose DIR --iterations 7 --refine-plane --json diag/doubted-a.json`
#     (and -b), with commit e6d97e1 (far slides without the cost condition);
#   - diag/far12-guard.json: the 10 of them that reach the far slides and the fresh split's 2,
#     run the same way with commit 60eecf0 (the cost condition);
#   - served/21000000-far.json, 21000100-far.json: `rcp-eval-pose --sim val --count 100
#     --seed 21000000|21000100 --iterations 7 --refine-plane` with e6d97e1;
#     served/21000100-slidfar-head.json: session 15's code (b4e3617) on 21000114 and 21000127;
#   - served/s13view-guard.json: `rcp-eval-pose /tmp/s13view --iterations 7 --refine-plane`
#     with 60eecf0 (views from `rcp-sim pose --split val --count 30 --seed 3000000 --crop view`).
# In merge.py a later --new report overrides an earlier one, so far12-guard.json comes last.
# In reports made with e6d97e1, "slid_far" means the far slides ran, not that their answer was
# kept (60eecf0 splits that into "slid_far" and "still_doubted").
cd "$(dirname "$0")"
B=../eval-s15/served
NEW="diag/doubted-a.json diag/doubted-b.json diag/far12-guard.json"
for split in "3000000 5000000 7000000 9000000" "15000000 15000100" "17000000 17000100" \
    "1000000" "11000000" "19000000 19000100"; do
    base=""
    for s in $split; do base="$base $B/$s-early.json"; done
    echo "== $split"
    python3 merge.py --new $NEW --base $base | tail -n +1
done
echo "== fresh 21000000-21000199: e6d97e1 -> 60eecf0 (its two far-slide pairs run again)"
python3 merge.py --new diag/far12-guard.json --base served/21000000-far.json served/21000100-far.json
echo "== fresh 21000000-21000199: e6d97e1 -> session 15 (b4e3617 on the same two pairs)"
python3 merge.py --new served/21000100-slidfar-head.json --base served/21000000-far.json served/21000100-far.json
echo "== views: session 15 -> now"
python3 merge.py --new served/s13view-guard.json --base $B/s13view-early.json
