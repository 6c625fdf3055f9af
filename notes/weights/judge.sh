#!/usr/bin/env bash
# Judge a finished training stage against the shipped weights (issue 3), ~1-2 min on 2 free cores:
#   bash notes/weights/judge.sh RUN STAGE VERSION "COMMAND"   e.g.
#   bash notes/weights/judge.sh /work/runs/stage10 10 0.9 "mafnet train --preset synthetic-cpu --init <v0.8> --seed 9 --lr 2e-4 --cpu-bf16 --steps 8000 --val-every 500"
# RUN may also be a checkpoint file (e.g. `mafnet average`'s output): judged as it is.
# Writes the candidate /tmp/judge/cand.pt and `mafnet eval` of candidate (with OpenCV) and shipped
# weights on the three sets the model card reports, plus the real scene --dense; compare
# /tmp/judge/cand/*/results.md with /tmp/judge/shipped/*/results.md. If better on the synthetic
# sets: .venv/bin/python notes/weights/ship.py RUN mafnet_ros/weights/mafnet.pt STAGE VERSION "COMMAND" /tmp/judge/cand
# then `bash notes/weights/regen_eval.sh VERSION` (notes/eval/*), the model card (README.md; the stage paragraph and old rows go to HISTORY.md), README "Accuracy today" and its
# confidence_threshold numbers (notes/diag/confidence.py: they depend on the weights).
set -eu
RUN=$1 STAGE=$2 VERSION=$3 COMMAND=$4
PY=.venv/bin/python
J=${JUDGE:-/tmp/judge}  # wiped first: JUDGE=/tmp/judge_b bash notes/weights/judge.sh ... keeps an earlier judging
rm -rf $J && mkdir -p $J
if [ -f "$RUN" ]; then cp "$RUN" $J/cand.pt; else $PY notes/weights/ship.py "$RUN" $J/cand.pt "$STAGE" "$VERSION" "$COMMAND"; fi
cp mafnet_ros/weights/mafnet.pt $J/shipped.pt
for n in synthetic-photo synthetic-layered real-motorcycle; do
  $PY -m mafnet_ros.cli eval --dataset $n --checkpoint $J/cand.pt --out $J/cand/$n
  $PY -m mafnet_ros.cli eval --dataset $n --checkpoint $J/shipped.pt --out $J/shipped/$n --baselines none
done
$PY -m mafnet_ros.cli eval --dataset real-motorcycle --checkpoint $J/cand.pt --dense --baselines none --out $J/cand/real-dense
$PY notes/weights/compare.py $J
# Where the real scene's error comes from (non-occluded / occluded / left border): 2026-12-21, stage 21's
# 1.98 vs v1.7's 1.66 px was all left-border guesses (13.65 vs 2.51 px there; non-occluded 1.066 vs 1.050).
$PY notes/diag/real.py $J/cand.pt $J/shipped.pt
echo "judged: $J/cand vs $J/shipped"
