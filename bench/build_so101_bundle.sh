#!/usr/bin/env bash
# Rebuild the shipped SO-101 bundle from nothing, with the project's own commands and fixed seeds:
# demonstrations (the base policy in the simulator, labelled from its state) -> the step-aware verifier
# (the shipped Cup cross-encoder fine-tuned on steps and on steps after their history) -> `forewarn
# bundle build` (world model, narrator with its readout, the progress table) -> that verifier in it ->
# the offline in-context evaluation. On the 2-core CPU: recording about 18 minutes, the build about 40
# minutes; the shipped verifier ran these settings on two threads after the build, 24 minutes with one
# resumption (step 300 of 500 kept). A rerun resumes or skips what is done (checkpoints in runs/).
set -euo pipefail
cd "$(dirname "$0")/.."
export MUJOCO_GL=${MUJOCO_GL:-egl} LP_NUM_THREADS=1
fw() { .venv/bin/forewarn "$@"; }

[ -f data/so101/labels.csv ] || .venv/bin/python -m examples.so101.record --out data/so101 --episodes 120 --seed 0
[ -f runs/so101_verifier/report.json ] ||
  fw train-task-verifier --out runs/so101_verifier --init bundles/cup/verifier_cross_encoder --steps 500 \
    --minutes 36 --lr 5e-5 --groups 4 --judge-items 8 --requirement-items 2 --context-items 16 \
    --focus block sponge "toy car" --focus-rate 0.5 --val-every 100 --threads 1 &
fw bundle build --data data/so101 --labels data/so101/labels.csv --out runs/so101_bundle --work runs/so101 \
  --preset small --wm-minutes 25 --narrator-minutes 15 --threads 1 --verifier-from bundles/cup
wait
fw bundle set-verifier --bundle runs/so101_bundle --verifier runs/so101_verifier/verifier --out bundles/so101
cp runs/so101/report.json bench/results/so101_build.json
.venv/bin/python -m bench.so101_context --bundle bundles/so101 --data runs/so101/data.hdf5 --name so101
