#!/usr/bin/env bash
# The toy2d guidance sweep of docs/results/guidance.md: coupled sampling (the embedded model)
# against classifier guidance (eta) on a unimodal model and classifier-free guidance (lambda) on a
# conditional one, all DDPM over T = 1000 steps, 1000 samples per mode, seed 0, CPU engine.
# Usage: scripts/sweep-toy2d.sh UNIMODAL.safetensors CONDITIONAL.safetensors > sweep.jsonl
# Models: dmc train --task toy2d --objective unimodal|conditional -o X.safetensors.
# The lines are `dmc eval --json` lines; `dmc bench --from sweep.jsonl` prints their table.
set -euo pipefail
dmc=${DMC:-target/release/dmc}
"$dmc" bench --task toy2d --unimodal "$1" --conditional "$2" --backend cpu --per-mode 1000 \
  --cg-scales 0.01,0.03,0.1,1,10,100 --cfg-scales 0,1,2,4 --json
