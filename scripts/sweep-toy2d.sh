#!/usr/bin/env bash
# The toy2d guidance sweep of README ("Guidance baselines"): coupled sampling against classifier
# guidance (eta) on a unimodal model and classifier-free guidance (lambda) on a conditional one,
# all DDPM over T = 1000 steps, 1000 samples per mode, seed 0, on the CPU engine.
# Usage: scripts/sweep-toy2d.sh UNIMODAL.safetensors CONDITIONAL.safetensors > sweep.jsonl
# (the coupled model is the embedded default). Models: dmc train --task toy2d --objective X.
set -euo pipefail
uni=$1 cond=$2
dmc=${DMC:-target/release/dmc}
ev() { "$dmc" eval --task toy2d --backend cpu --json "$@"; }
ev --method coupled
ev --model "$uni" --method unimodal
for eta in 0.01 0.03 0.1 1 10 100; do ev --model "$uni" --method cg --guidance-scale "$eta"; done
ev --model "$cond" --method conditional
for lambda in 0 1 2 4; do ev --model "$cond" --method cfg --guidance-scale "$lambda"; done
