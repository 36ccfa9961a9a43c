#!/usr/bin/env bash
# The drive guidance sweep of docs/results/guidance.md: coupled sampling of the coupled recipe model
# against classifier guidance (eta, the soft steering/speed surrogate) on a unimodal model and
# classifier-free guidance (lambda) on a conditional one. All DDPM over 100 trailing steps of
# T = 1000, 32 held-out scenes, 6 samples per feasible mode, seed 0, CPU engine.
# Usage: scripts/sweep-drive.sh COUPLED UNIMODAL CONDITIONAL > sweep.jsonl
# Models: dmc train --task drive [--objective unimodal|conditional] -o X.safetensors (the recipe:
# the state loss for all three, balanced modes for the coupled objective only)
# The lines are `dmc eval --json` lines; `dmc bench --from sweep.jsonl` prints their table.
set -euo pipefail
dmc=${DMC:-target/release/dmc}
"$dmc" bench --task drive --coupled "$1" --unimodal "$2" --conditional "$3" --backend cpu \
  --scenes 32 --per-mode 6 --steps 100 --cg-scales 0.1,1,10,100,1000,10000 --cfg-scales 0,1,2,4 --json
