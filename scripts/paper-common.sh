# Shared by scripts/paper-table-*.sh (sourced): `paper_train TASK MODELS NAME [FLAGS...]` trains
# MODELS/NAME.safetensors with `dmc train --task TASK` at the table's budget unless it exists.
# Budget knobs: TRAIN_N (20000), TRAIN_STEPS (the caller's DEFAULT_STEPS), TRAIN_ARGS.
paper_train() {
  local task=$1 out=$2/$3.safetensors
  shift 3
  [ -f "$out" ] && return
  echo "training $out" >&2
  "$dmc" train --task "$task" -n "${TRAIN_N:-20000}" --steps "${TRAIN_STEPS:-$DEFAULT_STEPS}" "$@" \
    ${TRAIN_ARGS:-} -o "$out" >&2
}
