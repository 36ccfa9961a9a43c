#!/usr/bin/env bash
# The paper's Table II on the drive stand-in: Table I's models and methods on the controllability
# set, the held-out junction scenes whose reference future is one mode while others are feasible;
# every feasible off-reference mode of a scene is requested, K = 8 samples each (minADE/minFDE
# against the reference future mean little here; the paper reports collision, off-road and ACC).
# Models are scripts/paper-table-1.sh's (trained by it when missing, same knobs).
#
# Usage: scripts/paper-table-2.sh [MODELS] > docs/paper-table-2.jsonl
#        dmc bench --from docs/paper-table-2.jsonl
# Knobs as paper-table-1.sh; K defaults to 8 and SCENES (controllability scenes) to 32.
set -euo pipefail
here=$(dirname "$0")
SET=controllability K=${K:-8} "$here/paper-table-1.sh" "$@"
