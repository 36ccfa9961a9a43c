#!/usr/bin/env bash
# The drive guidance sweep of README ("Table I"): coupled sampling of the coupled recipe model
# against classifier guidance (eta, the soft steering/speed surrogate) on a unimodal model and
# classifier-free guidance (lambda) on a conditional one. All DDPM over 100 trailing steps of
# T = 1000, 32 held-out scenes, 6 samples per feasible mode, seed 0, on the CPU engine.
# Usage: scripts/sweep-drive.sh COUPLED UNIMODAL CONDITIONAL > sweep.jsonl
# Models: dmc train --task drive [--objective unimodal|conditional] -o X.safetensors
set -euo pipefail
cpl=$1 uni=$2 cond=$3
dmc=${DMC:-target/release/dmc}
ev() { "$dmc" eval --task drive --backend cpu --scenes 32 --per-mode 6 --steps 100 --json "$@"; }
ev --model "$cpl" --method coupled
ev --model "$uni" --method unimodal
for eta in ${ETAS:-0.1 1 10 100 1000 10000}; do ev --model "$uni" --method cg --guidance-scale "$eta"; done
ev --model "$cond" --method conditional
for lambda in ${LAMBDAS:-0 1 2 4}; do ev --model "$cond" --method cfg --guidance-scale "$lambda"; done
