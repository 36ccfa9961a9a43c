#!/usr/bin/env bash
# The paper's Table I on the drive stand-in: the prior ablation (coupled models at delta 0.5, 1,
# 2, 4 and the empirical-means prior "EM", at the recipe's sigma 0.5, and at delta 2 and 4 with
# the paper's sigma 1) against classifier guidance (the paper's eta 1, 10, 100, and 300, 1000)
# on a unimodal model and classifier-free guidance (the paper's lambda 0.9, 1, 1.05, 1.1, and
# 0.5, 0.7, 0.8) on a conditional one. The scales beyond the paper's widen the sweeps so that
# the matched control (`dmc bench --matched-control`) has a baseline point on each side of the
# coupled models' accuracy. Every model trains on one data set (drive, data seed 0) with one
# seed and one budget; models that already exist in MODELS are reused. Sampling: DDPM over 100
# trailing steps of T = 1000, 32 held-out scenes, 6 samples of every mode a scene admits, seed 0,
# CPU engine. With SET=reference (the paper's protocol, `scripts/paper-seeds.sh` table 1p): the
# first 96 held-out scenes (SCENES), each asked for its reference mode only, so that minADE and
# minFDE against the logged future score what the paper's do, averaged across modes.
#
# Usage: scripts/paper-table-1.sh [MODELS] > docs/paper-table-1.jsonl
#        dmc bench --from docs/paper-table-1.jsonl
# MODELS defaults to docs/paper/drive. Budget knobs (environment): TRAIN_STEPS (2000), TRAIN_N
# (20000), SCENES (32; 96 with SET=reference), K (6), STEPS (100), HELD_OUT (4000), SET
# (held-out, controllability or reference), TRAIN_ARGS (more `dmc train` flags),
# COND_ARGS (more flags for the conditional model only), EVAL_ARGS (more `dmc bench` flags, e.g.
# `--seed 1`); DMC picks the binary. scripts/paper-seeds.sh runs it once per seed.
set -euo pipefail
dmc=${DMC:-target/release/dmc}
models=${1:-docs/paper/drive}
mkdir -p "$models"
DEFAULT_STEPS=2000
scenes=32
[ "${SET:-}" = reference ] && scenes=96
. "$(dirname "$0")/paper-common.sh"
# The drive recipe at the table's budget: lr 2e-3, the state loss, and balanced modes for the
# coupled models (the conditional one with COND_ARGS=--balance-modes, as scripts/paper-seeds.sh
# trains it).
train() { paper_train drive "$models" "$@"; }
train drive-d0.5 --delta 0.5
train drive-d1 --delta 1
train drive-d2 --delta 2
train drive-d4 --delta 4
train drive-em --prior empirical
train drive-d2-s1 --delta 2 --sigma 1
train drive-d4-s1 --delta 4 --sigma 1
train drive-uni --objective unimodal
train drive-cond --objective conditional ${COND_ARGS:-}
"$dmc" bench --task drive --backend cpu --json \
  --coupled "$models"/drive-d0.5.safetensors "$models"/drive-d1.safetensors \
  "$models"/drive-d2.safetensors "$models"/drive-d4.safetensors "$models"/drive-em.safetensors \
  "$models"/drive-d2-s1.safetensors "$models"/drive-d4-s1.safetensors \
  --unimodal "$models"/drive-uni.safetensors --conditional "$models"/drive-cond.safetensors \
  --cg-scales 1,10,100,300,1000 --cfg-scales 0.5,0.7,0.8,0.9,1,1.05,1.1 --set "${SET:-held-out}" \
  --scenes "${SCENES:-$scenes}" --per-mode "${K:-6}" --steps "${STEPS:-100}" --held-out "${HELD_OUT:-4000}" \
  ${EVAL_ARGS:-}
