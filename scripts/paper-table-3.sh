#!/usr/bin/env bash
# The paper's Table III on the maze stand-in: one coupled model for the three layouts (k = 3,
# mode = maze) against one baseline per layout, each a unimodal model conditioned on start and
# goal (Diffuser's setting) trained on that layout's rows of the same data set with the same
# budget, all scored by the same executor and normalisation, per layout. Then the paper's own
# configuration (384-step plans, delta 30, sigma 1), coupled only; and the coupled model again on
# Diffuser's temporal U-Net (`--arch unet1d`, levels UNET, default 16,32,64: Diffuser's own
# 32,128,256 takes about 6 s a step on a 2-core machine, some 5 hours at this budget; UNET= skips
# it) at the same budget, beside the mlp's lines. Models that already exist in
# MODELS are reused. Sampling: DDPM over 100 trailing steps, 32 held-out scenes of each layout,
# 4 samples each, seed 0, CPU engine.
#
# Usage: scripts/paper-table-3.sh [MODELS] > docs/paper-table-3.jsonl
#        dmc bench --from docs/paper-table-3.jsonl
# MODELS defaults to docs/paper/maze. Knobs (environment): TRAIN_STEPS (3000: the maze recipe's
# budget until 2026-12-21, which docs/results/paper-tables.md's Table III was measured at), TRAIN_N (20000),
# HORIZON_PAPER (384; 0 skips the paper configuration), UNET (16,32,64), SCENES (32), K (4), STEPS (100),
# HELD_OUT (4000), TRAIN_ARGS (more `dmc train` flags), EVAL_ARGS (more `dmc eval` flags, e.g.
# `--seed 1`); DMC picks the binary. scripts/paper-seeds.sh runs it once per seed.
set -euo pipefail
dmc=${DMC:-target/release/dmc}
models=${1:-docs/paper/maze}
mkdir -p "$models"
h=${HORIZON_PAPER:-384}
DEFAULT_STEPS=3000
. "$(dirname "$0")/paper-common.sh"
# the maze recipe as it was when the stored table was made: the paper's shift, at delta 3
train() {
  local name=$1
  shift
  paper_train maze "$models" "$name" --shift-schedule eta "$@"
}
train maze-coupled --delta 3
for m in umaze medium large; do train "maze-$m" --objective unimodal --only-mode "$m"; done
[ "$h" = 0 ] || train "maze$h-coupled" --horizon "$h" --delta 30 --sigma 1
unet=${UNET-16,32,64}
[ -z "$unet" ] || train maze-unet-coupled --delta 3 --arch unet1d --block-channels "$unet"
ev() {
  "$dmc" eval --task maze --backend cpu --json --scenes "${SCENES:-32}" --per-mode "${K:-4}" \
    --steps "${STEPS:-100}" --held-out "${HELD_OUT:-4000}" ${EVAL_ARGS:-} "$@"
}
for m in umaze medium large; do
  ev --model "$models/maze-coupled.safetensors" --only-mode "$m"
  ev --model "$models/maze-$m.safetensors" --method unimodal --only-mode "$m"
done
if [ "$h" != 0 ]; then
  for m in umaze medium large; do ev --model "$models/maze$h-coupled.safetensors" --only-mode "$m"; done
fi
if [ -n "$unet" ]; then
  for m in umaze medium large; do ev --model "$models/maze-unet-coupled.safetensors" --only-mode "$m"; done
fi
