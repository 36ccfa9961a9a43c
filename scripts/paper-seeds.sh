#!/usr/bin/env bash
# The paper's Tables I-III over training and sampling seeds: every model of
# scripts/paper-table-{1,2,3}.sh trained once per training seed (`dmc train --seed R`, same data,
# data seed 0, same budget), in MODELS/seedR/ under the same file names (so `dmc bench --from`
# takes lines that differ only in their model's training seed and the sampling seed for one
# configuration: mean ± the 95% t interval over the training seeds), and each table's lines
# sampled once per sampling seed (`--seed S`), all appended to OUT/paper-table-N-seeds.jsonl.
# Models that exist are reused, so an interrupted run resumes where it stopped (its table
# file is rewritten). Tables 1p (Table I under the paper's protocol: each scene's reference mode
# only, SET=reference of scripts/paper-table-1.sh) and II reuse Table I's models.
#
# Alike training (ALIKE=1, the default): the conditional model trains with --balance-modes, as
# the coupled models do (its label-kept rows mode-balanced, its label-dropped rows from the data
# as it is; docs/method.md, "Balanced mode sampling"); ALIKE=0 trains it as the single-seed
# tables did.
#
# Usage: scripts/paper-seeds.sh [TABLES] [MODELS]
#        dmc bench --from docs/paper-table-1-seeds.jsonl [--matched-control]
# TABLES: a comma-separated subset of 1,1p,2,3 [default: 1,1p,2,3]; MODELS [default: docs/paper/seeds]
# holds drive/seedR/ and maze/seedR/. Knobs (environment): SEEDS (training seeds, "0 1 2"; at
# least two, three or more for the tables), SAMPLE_SEEDS (sampling seeds, "0"), OUT (docs),
# ALIKE (1), UNET (Table III's unet1d model: none unless given, e.g. UNET=16,32,64), and every knob of the table scripts (TRAIN_STEPS, TRAIN_N, SCENES, K, STEPS,
# HELD_OUT, HORIZON_PAPER, TRAIN_ARGS, DMC).
set -euo pipefail
here=$(dirname "$0")
tables=${1:-1,1p,2,3}
models=${2:-docs/paper/seeds}
out=${OUT:-docs}
seeds=${SEEDS:-0 1 2}
sample_seeds=${SAMPLE_SEEDS:-0}
read -r -a seed_list <<<"$seeds"
if [ "${#seed_list[@]}" -lt 2 ]; then
  echo "paper-seeds.sh: SEEDS needs at least two training seeds (an interval needs two), got '$seeds'" >&2
  exit 2
fi
for s in "${seed_list[@]}" $sample_seeds; do
  case $s in
    '' | *[!0-9]*)
      echo "paper-seeds.sh: seeds are non-negative integers, got '$s'" >&2
      exit 2
      ;;
  esac
done
IFS=, read -r -a table_list <<<"$tables"
for t in "${table_list[@]}"; do
  case $t in
    1 | 1p | 2 | 3) ;;
    *)
      echo "paper-seeds.sh: TABLES is a comma-separated subset of 1,1p,2,3, got '$tables'" >&2
      exit 2
      ;;
  esac
done
cond=
[ "${ALIKE:-1}" = 1 ] && cond=--balance-modes
mkdir -p "$out"
for t in "${table_list[@]}"; do
  task=drive script=$t set=
  [ "$t" = 3 ] && task=maze
  [ "$t" = 1p ] && script=1 set=reference
  file=$out/paper-table-$t-seeds.jsonl
  : >"$file"
  for r in "${seed_list[@]}"; do
    for s in $sample_seeds; do
      echo "paper-seeds.sh: table $t, training seed $r, sampling seed $s" >&2
      TRAIN_ARGS="${TRAIN_ARGS:-} --seed $r" COND_ARGS="$cond" EVAL_ARGS="${EVAL_ARGS:-} --seed $s" \
        SET=${set:-${SET:-}} UNET=${UNET-} "$here/paper-table-$script.sh" "$models/$task/seed$r" >>"$file"
    done
  done
  echo "paper-seeds.sh: $file ($(wc -l <"$file") lines)" >&2
done
