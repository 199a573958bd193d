#!/usr/bin/env bash
# Rebuild the shipped default bundles from nothing, with the project's own commands and fixed seeds:
# verifiers -> sim dataset -> `forewarn bundle build` (world model, small preset; narrator; the verifiers) ->
# evaluation tables.
# On the 2-core CPU this takes about an hour per task; pass TASKS="cup" to build one. Run nothing else
# meanwhile: two torch processes on two cores slow each other down several times.
set -euo pipefail
cd "$(dirname "$0")/.."
TASKS=${TASKS:-"cup fork"}
SEED=${SEED:-0}
export MUJOCO_GL=${MUJOCO_GL:-egl}
fw() { .venv/bin/forewarn "$@"; }
# the classifier baseline learns the training description's labels only
training_spec() { case "$1" in cup) echo cup_serve ;; fork) echo fork_sanitation ;; esac; }

# the verifier is task-agnostic: one adapter, trained on the procedural corpus, serves every bundle
[ -f runs/verifier/verifier_adapter/forewarn_verifier.json ] ||
  fw train-verifier --out runs/verifier --minutes 25 --threads 2 --seed "$SEED"
# the shipped verifier: a cross-encoder trained on contrasting tasks, so that the task decides its answer
[ -f runs/cross_encoder/report.json ] ||
  fw train-task-verifier --out runs/cross_encoder --steps 3500 --minutes 72 --lr 1e-4 --groups 8 --judge-items 8 \
    --judge-from 600 --val-every 200 --threads 1 --focus cup teacup fork spoon saucepan pitcher "frying pan" knife \
    --focus-rate 0.5 \
    --seed "$SEED"

for task in $TASKS; do
  [ -f "data/$task.hdf5" ] || fw sim generate --task "$task" --episodes 350 --seed "$SEED" --out "data/$task.hdf5"
  steps=700; [ "$task" = fork ] && steps=500
  # world model -> narrator (the LoRA verifier's prompts) -> the cross-encoder; a rerun skips what is done
  fw bundle build --data "data/$task.hdf5" --out "bundles/$task" --work "runs/$task" --preset small \
    --wm-steps "$steps" --narrator-minutes 12 --val-every 16 --threads 2 --seed "$SEED" \
    --verifier-from runs/verifier/verifier_adapter runs/cross_encoder/verifier
  fw eval sensitivity --bundle "bundles/$task" --data "data/$task.hdf5" --json "bench/results/sensitivity_$task.json"
  fw sim train-classifier --data "data/$task.hdf5" --world-model "runs/$task/world_model" \
    --spec "$(training_spec "$task")" --out "runs/$task/classifier" --epochs 40
  .venv/bin/python -m bench.paper_tables --task "$task" --bundle "bundles/$task" \
    --classifier "runs/$task/classifier" --trials 20 --seed "$SEED"
done

# the narration table: three narrator seeds on Cup (seed 0 is the shipped bundle), 6 epochs each
for s in 1 2; do
  fw train-narrator --data data/cup.hdf5 --world-model runs/cup/world_model --seed "$s" \
    --verifier runs/verifier/verifier_adapter --epochs 6 --minutes 30 --threads 1 --val-every 16 \
    --out "runs/cup/narrator-s$s"
done
fw eval narration --bundle bundles/cup runs/cup/narrator-s1 runs/cup/narrator-s2 --data data/cup.hdf5 \
  --json bench/results/narration_cup.json
fw eval narration --bundle bundles/fork --data data/fork.hdf5 --json bench/results/narration_fork.json
