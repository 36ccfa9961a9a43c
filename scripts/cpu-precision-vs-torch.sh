#!/usr/bin/env bash
# Reduced precision (docs/method.md, "Reduced precision"): dmc's CPU engine in f32, bf16 and f16
# against eager PyTorch on the CPU in f32 and under torch.autocast("cpu", dtype=torch.bfloat16),
# on the same weights, in one run, on this machine. Prints a markdown table (trajectory-steps per
# second and the ratios of the goals in docs/perf.md, "Reduced precision on the CPU engine") and
# leaves every run's JSON line in OUT/runs.jsonl. The torch columns need `import torch`;
# without it they read "no torch".
#
#   scripts/cpu-precision-vs-torch.sh [--dmc target/release/dmc] [-n 4096] [--steps 20]
#       [--threads T] [--models "toy drive-mlp drive-tf"] [--out DIR]
set -euo pipefail

root="$(cd "$(dirname "$0")/.." && pwd)"
dmc="$root/target/release/dmc"
n=4096
steps=20
threads="$(nproc)"
models="toy drive-mlp drive-tf"
out=""
while [ $# -gt 0 ]; do
  case "$1" in
    --dmc) dmc="$2"; shift 2 ;;
    -n) n="$2"; shift 2 ;;
    --steps) steps="$2"; shift 2 ;;
    --threads) threads="$2"; shift 2 ;;
    --models) models="$2"; shift 2 ;;
    --out) out="$2"; shift 2 ;;
    -h|--help) sed -n 2,9p "$0"; exit 0 ;;
    *) echo "error: unknown argument $1 (see --help)" >&2; exit 2 ;;
  esac
done
[ -x "$dmc" ] || { echo "error: no dmc binary at $dmc (cargo build --release, or --dmc PATH)" >&2; exit 1; }
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT
out="${out:-$work/results}"
mkdir -p "$out"
runs="$out/runs.jsonl"
: >"$runs"

python3 - "$work/scenes.safetensors" "$root/scripts" <<'EOF'
import sys
sys.path.insert(0, sys.argv[2])
import numpy as np
import torch_sampler as t
r = np.random.default_rng(7)
mask = (np.arange(32) < 26).astype(np.uint8)[None]
t.write_safetensors(sys.argv[1], {"ctx": r.standard_normal((1, 32, 8)).astype(np.float32), "ctx_mask": mask})
EOF
has_torch=0
python3 -c "import torch" 2>/dev/null && has_torch=1
req=(--mode 0 --sampler ddpm --spacing trailing --seed 1 -n "$n" --steps "$steps")
for m in $models; do
  case "$m" in
    toy) "$dmc" init --arch mlp --dim 2 --hidden 128 --blocks 3 --modes 4 --delta 3 -o "$work/$m.safetensors" ;;
    drive-mlp) "$dmc" init --arch mlp --dim 160 --hidden 512 --blocks 4 --ratio 2 --modes 9 --delta 5 --embedding spread -o "$work/$m.safetensors" ;;
    drive-tf) "$dmc" init --arch transformer --dim 160 --tokens 20 --width 128 --heads 4 --layers 4 --ctx-dim 8 --ctx-layers 2 --modes 9 --delta 5 --embedding spread -o "$work/$m.safetensors" ;;
    *) echo "error: unknown model $m" >&2; exit 2 ;;
  esac >/dev/null 2>&1
  ctx=()
  [ "$m" = drive-tf ] && ctx=(--context "$work/scenes.safetensors")
  for p in f32 bf16 f16; do
    "$dmc" sample --model "$work/$m.safetensors" --backend cpu --threads "$threads" --precision "$p" "${req[@]}" \
      "${ctx[@]}" --no-resume --json -q -o "$work/out.safetensors" |
      python3 -c "import json,sys; d=json.loads(sys.stdin.read()); d.update(model='$m', run='dmc $p'); print(json.dumps(d))" >>"$runs"
    rm -f "$work/out.safetensors"
  done
  if [ "$has_torch" = 1 ]; then
    for ac in "" bf16; do
      python3 "$root/scripts/torch_sampler.py" --model "$work/$m.safetensors" --device cpu --dtype f32 \
        ${ac:+--autocast "$ac"} --threads "$threads" "${req[@]}" "${ctx[@]}" --json |
        python3 -c "import json,sys; d=json.loads(sys.stdin.read()); d.update(model='$m', run='torch ${ac:-f32}'); print(json.dumps(d))" >>"$runs"
    done
  fi
done

python3 - "$runs" "$n" "$steps" "$threads" <<'EOF'
import json, platform, sys
rows = [json.loads(l) for l in open(sys.argv[1])]
cpu = next((l.split(":", 1)[1].strip() for l in open("/proc/cpuinfo") if l.startswith("model name")), platform.processor())
print(f"CPU: {cpu}; batch {sys.argv[2]}, {sys.argv[3]} DDPM steps, {sys.argv[4]} threads; trajectory-steps / s")
print()
print("| model | dmc f32 | dmc bf16 | dmc f16 | torch f32 | torch bf16 autocast | dmc bf16 / dmc f32 | dmc bf16 / torch bf16 |")
print("|---|---|---|---|---|---|---|---|")
for m in dict.fromkeys(r["model"] for r in rows):
    rate = {r["run"]: r["trajectory_steps_per_second"] for r in rows if r["model"] == m}
    kern = {r["run"]: r.get("cpu_kernel") for r in rows if r["model"] == m}
    f = lambda k: f"{rate[k]:.4g}" + (f" ({kern[k].split()[-1]})" if kern.get(k) else "") if k in rate else "no torch"
    ratio = lambda a, b: f"{rate[a] / rate[b]:.2f}x" if a in rate and b in rate else "-"
    print(f"| {m} | {f('dmc f32')} | {f('dmc bf16')} | {f('dmc f16')} | {f('torch f32')} | {f('torch bf16')} | "
          f"{ratio('dmc bf16', 'dmc f32')} | {ratio('dmc bf16', 'torch bf16')} |")
EOF
