#!/usr/bin/env bash
# The device check (docs/perf.md, "The device check"): dmc's GPU engine measured on a machine
# with a real GPU but no Rust toolchain and no Vulkan loader, in two halves.
#
#   scripts/device-check.sh prepare [--profile release|test] [--kit DIR]
#       Here (no GPU needed): build the release `dmc`, the test binary and the GPU bench,
#       fetch the Vulkan loader's Debian package (libvulkan1) and unpack it, and put it all,
#       stripped, in one folder (default target/device-kit, ignored by git) under 64 MiB.
#       `--profile test` packages the test-profile builds `cargo test` makes (CI: no extra
#       release build).
#
#   scripts/device-check.sh run [--kit DIR] [--out DIR] [--software]
#       There, in one call of at most 8 minutes: everything goes to $OUT (or --out). Sets up the
#       loader and the NVIDIA Vulkan driver's manifest, lists the adapters, tunes the tiles,
#       checks a PyTorch sampler against dmc on the same weights and noise, times dmc against
#       eager PyTorch on the same request (mlp toy and drive shapes, transformer with context;
#       f32 and f16), profiles one request per kernel, runs the GPU bench at batch 1k-64k and the
#       GPU tests (parity, gpu_cli) with DMC_REQUIRE_GPU=1, and writes summary.md. Every stage has its own
#       time limit and the whole run a budget (DMC_CHECK_BUDGET, default 450 s); a stage that
#       fails or times out is recorded in stages.tsv and the run goes on. `--software` uses the
#       software adapter (lavapipe) at tiny sizes: the run half's own test (tests/it/device_check.rs).
set -uo pipefail

root="$(cd "$(dirname "$0")/.." && pwd)"
cmd="${1:-}"
shift || true
kit="$root/target/device-kit"
profile=release
out="${OUT:-}"
software=0
while [ $# -gt 0 ]; do
  case "$1" in
    --kit) kit="$2"; shift 2 ;;
    --profile) profile="$2"; shift 2 ;;
    --out) out="$2"; shift 2 ;;
    --software) software=1; shift ;;
    -h|--help) sed -n '2,24p' "$0"; exit 0 ;;
    *) echo "error: unknown argument $1 (see --help)" >&2; exit 2 ;;
  esac
done

die() { echo "error: $*" >&2; exit 1; }

# ------------------------------------------------------------------------------------------
prepare() {
  command -v cargo >/dev/null || die "prepare needs cargo"
  command -v python3 >/dev/null || die "prepare needs python3 (to read cargo's JSON)"
  local cargo_flags=()
  case "$profile" in
    release) cargo_flags=(--release) ;;
    test) cargo_flags=() ;;
    *) die "--profile is release or test" ;;
  esac
  cd "$root"
  local tmp
  tmp="$(mktemp -d)"
  trap 'rm -rf "$tmp"' RETURN
  echo "prepare: building ($profile) the dmc binary, the test binary and the GPU bench" >&2
  # the integration test binary: its GPU modules run there, the parity suite (every kernel and
  # the engine against the CPU) and the command-line tests that run --backend gpu (golden holds
  # lavapipe's own bits, so it runs here only)
  cargo test "${cargo_flags[@]}" --no-run --test it --bench gpu \
    --message-format=json-render-diagnostics >"$tmp/build.json" || die "cargo build failed"
  if [ "$profile" = release ]; then
    cargo build --release --bin dmc --message-format=json-render-diagnostics >>"$tmp/build.json" \
      || die "cargo build of dmc failed"
  fi
  python3 - "$tmp/build.json" >"$tmp/exes.tsv" <<'EOF' || die "cannot read cargo's output"
import json, sys
seen = {}
for line in open(sys.argv[1]):
    try:
        m = json.loads(line)
    except ValueError:
        continue
    if m.get("reason") != "compiler-artifact" or not m.get("executable"):
        continue
    t = m["target"]
    kind = t["kind"][0]
    seen[(kind, t["name"])] = m["executable"]
for (kind, name), exe in sorted(seen.items()):
    print(f"{kind}\t{name}\t{exe}")
EOF
  local dmc_exe
  dmc_exe="$(awk -F'\t' '$1=="bin" && $2=="dmc" {print $3}' "$tmp/exes.tsv")"
  if [ -z "$dmc_exe" ]; then
    # `cargo test --no-run` builds the binary the command-line tests run without listing it
    dmc_exe="$root/target/$([ "$profile" = release ] && echo release || echo debug)/dmc"
  fi
  [ -x "$dmc_exe" ] || die "no dmc binary at $dmc_exe"
  rm -rf "$kit"
  mkdir -p "$kit/bin" "$kit/tests" "$kit/vulkan" "$kit/glibc"
  local s=strip
  command -v strip >/dev/null || s=""
  put() { if [ -n "$s" ]; then strip -o "$2" "$1" || cp "$1" "$2"; else cp "$1" "$2"; fi; }
  put "$dmc_exe" "$kit/bin/dmc"
  while IFS=$'\t' read -r kind name exe; do
    case "$kind" in
      test) put "$exe" "$kit/tests/$name" ;;
      bench) put "$exe" "$kit/bin/gpu-bench" ;;
    esac
  done <"$tmp/exes.tsv"
  [ -x "$kit/bin/gpu-bench" ] || die "the GPU bench was not built"
  [ -x "$kit/tests/it" ] || die "the integration tests (tests/it) were not built"
  # the Vulkan loader (the GPU machine has the NVIDIA driver but no libvulkan.so.1)
  echo "prepare: fetching the Vulkan loader (apt-get download libvulkan1)" >&2
  if ! (cd "$tmp" && apt-get download libvulkan1 >/dev/null 2>&1); then
    if [ "$(id -u)" = 0 ]; then apt-get update -qq >/dev/null 2>&1 || true; fi
    (cd "$tmp" && apt-get download libvulkan1 >/dev/null) || die "apt-get download libvulkan1 failed"
  fi
  dpkg-deb -x "$tmp"/libvulkan1_*.deb "$kit/vulkan" || die "dpkg-deb -x failed"
  ls "$kit"/vulkan/usr/lib/*/libvulkan.so.1 >/dev/null 2>&1 || die "the loader package has no libvulkan.so.1"
  rm -rf "$kit/vulkan/usr/share"
  # a device call carries plain files only: links become copies
  local l
  while IFS= read -r l; do
    cp --remove-destination "$(readlink -f "$l")" "$l" || die "cannot copy the link $l"
  done < <(find "$kit" -type l)
  # this machine's C runtime, for a GPU machine whose glibc is older than the binaries need
  local lib
  for lib in ld-linux-x86-64.so.2 libc.so.6 libm.so.6 libgcc_s.so.1; do
    local p
    p="$(ldconfig -p 2>/dev/null | awk -v l="$lib" '$1==l && /x86-64/ {print $NF; exit}')"
    [ -n "$p" ] && cp -L "$p" "$kit/glibc/$lib"
  done
  {
    echo "dmc device kit"
    echo "built: $(date -u +%Y-%m-%dT%H:%M:%SZ) profile $profile"
    echo "commit: $(git -C "$root" rev-parse HEAD 2>/dev/null || echo unknown)$(git -C "$root" diff --quiet 2>/dev/null || echo ' (with uncommitted changes)')"
    echo "glibc here: $(ldd --version 2>/dev/null | head -1)"
    echo "newest glibc symbol the binaries need: $(objdump -T "$kit/bin/dmc" 2>/dev/null | grep -o 'GLIBC_[0-9.]*' | sort -uV | tail -1)"
    echo "loader: $(dpkg-deb -f "$tmp"/libvulkan1_*.deb Package Version | tr '\n' ' ')"
    echo "files:"
    (cd "$kit" && find . -type f | sort | xargs du -b)
  } >"$kit/MANIFEST"
  local bytes
  bytes="$(du -sb "$kit" | cut -f1)"
  echo "prepare: $kit holds $((bytes / 1048576)) MiB" >&2
  if [ "$bytes" -gt $((64 * 1048576)) ]; then
    die "the kit is $bytes bytes, over the 64 MiB a device call may carry"
  fi
  echo "$kit"
}

# ------------------------------------------------------------------------------------------
run_half() {
  [ -x "$kit/bin/dmc" ] || die "no kit at $kit (run: scripts/device-check.sh prepare)"
  [ -n "$out" ] || out="$root/target/device-check-out"
  mkdir -p "$out" || die "cannot create $out"
  out="$(cd "$out" && pwd)"
  kit="$(cd "$kit" && pwd)"
  local t0 budget work status
  t0=$(date +%s)
  budget="${DMC_CHECK_BUDGET:-450}"
  work="$(mktemp -d)"
  status="$out/STATUS"
  : >"$status"
  printf 'stage\trc\tseconds\tlimit\n' >"$out/stages.tsv"
  note() { echo "$*" | tee -a "$status" >&2; }
  left() { echo $((budget - ($(date +%s) - t0))); }
  # stage NAME LIMIT CMD...: run with a time limit (never past the budget, 20 s kept for the
  # report); output to $out/NAME.log; the result in stages.tsv
  stage() {
    local name="$1" limit="$2"
    shift 2
    local l
    l=$(left)
    l=$((l - 20))
    [ "$limit" -lt "$l" ] && l="$limit"
    if [ "$l" -lt 3 ]; then
      printf '%s\tskipped\t0\t%s\n' "$name" "$limit" >>"$out/stages.tsv"
      note "stage $name skipped: the budget of ${budget}s is spent"
      return 1
    fi
    local s rc
    s=$(date +%s)
    timeout -k 5 "$l" "$@" >"$out/$name.log" 2>&1
    rc=$?
    printf '%s\t%s\t%s\t%s\n' "$name" "$rc" "$(($(date +%s) - s))" "$l" >>"$out/stages.tsv"
    [ "$rc" = 124 ] && note "stage $name timed out after ${l}s"
    [ "$rc" != 0 ] && [ "$rc" != 124 ] && note "stage $name failed (exit $rc; $name.log)"
    return "$rc"
  }

  # ---- the machine
  {
    echo "date: $(date -u +%Y-%m-%dT%H:%M:%SZ)"
    echo "host: $(uname -a)"
    grep PRETTY_NAME /etc/os-release 2>/dev/null
    echo "glibc: $(ldd --version 2>/dev/null | head -1)"
    echo "cpus: $(nproc)"
    echo "python: $(python3 --version 2>&1)"
    python3 -c "import torch; print('torch', torch.__version__, 'cuda', torch.version.cuda, 'available', torch.cuda.is_available())" 2>&1
    echo "kit:"
    sed -n '1,6p' "$kit/MANIFEST" 2>/dev/null
  } >"$out/machine.txt" 2>&1
  timeout 20 nvidia-smi >"$out/nvidia-smi.txt" 2>&1 || echo "nvidia-smi: not available" >>"$out/nvidia-smi.txt"

  # ---- binaries: natively, else through the kit's C runtime
  local bindir="$work/bin"
  mkdir -p "$bindir"
  local wrap=0
  if ! "$kit/bin/dmc" --version >/dev/null 2>&1; then
    if [ -x "$kit/glibc/ld-linux-x86-64.so.2" ] \
      && "$kit/glibc/ld-linux-x86-64.so.2" --library-path "$kit/glibc" "$kit/bin/dmc" --version >/dev/null 2>&1; then
      wrap=1
      note "the kit's binaries need a newer glibc than this machine's: running them with the kit's C runtime"
    else
      note "the kit's dmc does not run here: $("$kit/bin/dmc" --version 2>&1 | head -2)"
    fi
  fi
  local b
  for b in "$kit"/bin/* "$kit"/tests/*; do
    [ -f "$b" ] || continue
    if [ "$wrap" = 1 ]; then
      printf '#!/bin/sh\nexec "%s" --library-path "%s:${LD_LIBRARY_PATH:-}" "%s" "$@"\n' \
        "$kit/glibc/ld-linux-x86-64.so.2" "$kit/glibc" "$b" >"$bindir/$(basename "$b")"
      chmod +x "$bindir/$(basename "$b")"
    else
      ln -sf "$b" "$bindir/$(basename "$b")"
    fi
  done
  local dmc="${DMC_CHECK_DMC:-$bindir/dmc}"
  export DMC_BIN="$dmc"

  # ---- the Vulkan loader and the driver's manifest
  local loader
  loader="$(dirname "$(ls "$kit"/vulkan/usr/lib/*/libvulkan.so.1 2>/dev/null | head -1)")"
  if [ "$software" = 0 ] || ! ldconfig -p 2>/dev/null | grep -q libvulkan.so.1; then
    export LD_LIBRARY_PATH="$loader${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
  fi
  export XDG_CACHE_HOME="$out/cache"
  local icd=""
  if [ "$software" = 1 ]; then
    icd="$(ls /usr/share/vulkan/icd.d/lvp_icd*.json 2>/dev/null | head -1)"
    [ -n "$icd" ] || note "no lavapipe manifest (install mesa-vulkan-drivers)"
  elif [ -n "${VK_ICD_FILENAMES:-}" ]; then
    icd="$VK_ICD_FILENAMES"
  else
    local f
    for f in /usr/share/vulkan/icd.d/nvidia_icd*.json /etc/vulkan/icd.d/nvidia_icd*.json \
      /usr/local/share/vulkan/icd.d/nvidia_icd*.json /usr/share/vulkan/icd.d/*nvidia*.json; do
      [ -f "$f" ] && { icd="$f"; break; }
    done
    if [ -z "$icd" ]; then
      local lib=""
      lib="$(ldconfig -p 2>/dev/null | awk '$1=="libGLX_nvidia.so.0" {print $NF; exit}')"
      for f in /usr/lib/x86_64-linux-gnu /usr/lib64 /usr/local/nvidia/lib64 /usr/local/nvidia/lib /usr/lib/nvidia; do
        [ -z "$lib" ] && [ -e "$f/libGLX_nvidia.so.0" ] && lib="$f/libGLX_nvidia.so.0"
      done
      if [ -n "$lib" ]; then
        icd="$out/nvidia_icd.json"
        printf '{"file_format_version": "1.0.0", "ICD": {"library_path": "%s", "api_version": "1.3.0"}}\n' "$lib" >"$icd"
        note "no NVIDIA Vulkan manifest installed: wrote $icd pointing at $lib"
      else
        note "NO NVIDIA VULKAN DRIVER: neither a manifest (nvidia_icd.json) nor libGLX_nvidia.so.0 is on this machine; the container probably lacks the driver's graphics libraries (NVIDIA_DRIVER_CAPABILITIES without 'graphics'). dmc cannot reach the GPU; the PyTorch half still runs."
      fi
    fi
  fi
  [ -n "$icd" ] && export VK_ICD_FILENAMES="$icd"
  {
    echo "LD_LIBRARY_PATH=${LD_LIBRARY_PATH:-}"
    echo "VK_ICD_FILENAMES=${VK_ICD_FILENAMES:-}"
    echo "XDG_CACHE_HOME=$XDG_CACHE_HOME"
    echo "DMC_BIN=$DMC_BIN"
    [ -n "$icd" ] && [ -f "${icd%%:*}" ] && { echo "manifest:"; cat "${icd%%:*}"; }
  } >"$out/vulkan-setup.txt"

  # ---- sizes
  local steps=20 batches="16384 65536" models="toy drive-mlp drive-tf" bench_batches="1024,4096,16384,65536"
  local bench_configs="" tests_filter="" device=cuda small=64 prof_batch=16384
  if [ "$software" = 1 ]; then
    steps=2 batches="8" models="${DMC_CHECK_MODELS:-drive-tf}" bench_batches="8" bench_configs="mlp_d2"
    tests_filter="${DMC_CHECK_TEST_FILTER:-tiles::every_attention}" device=cpu small=8 prof_batch=8
  fi
  local torch_backend=torch
  if ! python3 -c "import torch" >/dev/null 2>&1; then
    torch_backend=numpy
    note "PyTorch is not importable here: the sampler runs in numpy (timings are not PyTorch's)"
  elif [ "$device" = cuda ] && ! python3 -c "import torch, sys; sys.exit(0 if torch.cuda.is_available() else 1)" 2>/dev/null; then
    device=cpu
    note "PyTorch sees no CUDA device: the PyTorch half runs on the CPU"
  fi

  # ---- adapters and tiles
  local gpu_ok=0
  if stage devices 60 "$dmc" devices --json; then
    cp "$out/devices.log" "$out/devices.json"
    if python3 - "$out/devices.json" "$software" <<'EOF'; then gpu_ok=1; fi
import json, sys
devs = json.load(open(sys.argv[1]))
software = sys.argv[2] == "1"
ok = [d for d in devs if d["is_real_gpu"] or software]
for d in devs:
    print(f"adapter: {d['name']} ({d['device_type']}, {d['backend']}; driver {d['driver']} {d['driver_info']})", file=sys.stderr)
sys.exit(0 if ok else 1)
EOF
  fi
  if [ "$gpu_ok" = 1 ]; then
    note "adapter found: $(python3 -c "import json,sys; d=json.load(open(sys.argv[1])); print('; '.join(a['name'] for a in d))" "$out/devices.json")"
  else
    note "NO GPU ADAPTER through Vulkan: dmc's GPU half is skipped (see vulkan-setup.txt, devices.log)"
  fi
  local adapter_args=(--backend gpu)
  if [ "$gpu_ok" = 1 ]; then
    stage tune 90 "$dmc" devices --tune --json && cp "$out/tune.log" "$out/tune.json"
  fi

  # ---- the models and the scene (random weights: the cost does not depend on the values)
  local m
  for m in $models; do
    case "$m" in
      toy) "$dmc" init --arch mlp --dim 2 --hidden 128 --blocks 3 --modes 4 --delta 3 -o "$work/toy.safetensors" ;;
      drive-mlp) "$dmc" init --arch mlp --dim 160 --hidden 512 --blocks 4 --ratio 2 --modes 9 --delta 5 --embedding spread -o "$work/drive-mlp.safetensors" ;;
      drive-tf) "$dmc" init --arch transformer --dim 160 --tokens 20 --width 128 --heads 4 --layers 4 --ctx-dim 8 --ctx-layers 2 --modes 9 --delta 5 --embedding spread -o "$work/drive-tf.safetensors" ;;
      *) note "unknown model $m"; continue ;;
    esac
  done >"$out/init.log" 2>&1
  python3 - "$work/scenes.safetensors" "$root/scripts" <<'EOF' >>"$out/init.log" 2>&1
import sys
sys.path.insert(0, sys.argv[2])
import numpy as np
import torch_sampler as t
r = np.random.default_rng(7)
mask = (np.arange(32) < 26).astype(np.uint8)[None]
t.write_safetensors(sys.argv[1], {"ctx": r.standard_normal((1, 32, 8)).astype(np.float32), "ctx_mask": mask})
EOF
  ctx_of() { [ "$1" = drive-tf ] && echo "--context $work/scenes.safetensors"; }
  local sampler="$root/scripts/torch_sampler.py"
  local req="--mode 0 --sampler ddpm --spacing trailing --seed 1"

  # ---- agreement: the PyTorch sampler with dmc's Philox noise against dmc on the GPU
  if [ "$gpu_ok" = 1 ]; then
    for m in $models; do
      # shellcheck disable=SC2046
      stage "agree-$m-dmc" 60 "$dmc" sample --model "$work/$m.safetensors" "${adapter_args[@]}" $req \
        -n "$small" --steps "$steps" $(ctx_of "$m") --no-resume -q -o "$work/agree-$m.safetensors" || continue
      # shellcheck disable=SC2046
      stage "agree-$m" 90 python3 "$sampler" --model "$work/$m.safetensors" --backend "$torch_backend" \
        --device "$device" --noise philox $req -n "$small" --steps "$steps" $(ctx_of "$m") \
        --compare "$work/agree-$m.safetensors" --json --no-warmup
    done
  fi

  # ---- the same request on dmc and on eager PyTorch, timed in this run
  local n prec
  for m in $models; do
    for n in $batches; do
      for prec in f32 f16; do
        [ "$prec" = f16 ] && [ "$n" != "${batches##* }" ] && continue
        if [ "$gpu_ok" = 1 ]; then
          # shellcheck disable=SC2046
          stage "dmc-$m-$n-$prec" 120 "$dmc" sample --model "$work/$m.safetensors" "${adapter_args[@]}" \
            --precision "$prec" $req -n "$n" --steps "$steps" $(ctx_of "$m") --no-resume --json -q \
            -o "$work/out.safetensors"
          rm -f "$work/out.safetensors"
        fi
        local tdt="$prec"
        [ "$torch_backend" = numpy ] && [ "$prec" = f16 ] && continue
        # shellcheck disable=SC2046
        stage "torch-$m-$n-$prec" 120 python3 "$sampler" --model "$work/$m.safetensors" --backend "$torch_backend" \
          --device "$device" --dtype "$tdt" $req -n "$n" --steps "$steps" $(ctx_of "$m") --json
      done
    done
  done

  # ---- per-kernel device times of one request
  if [ "$gpu_ok" = 1 ]; then
    local pm="${models##* }"
    # shellcheck disable=SC2046
    stage "profile-$pm" 90 "$dmc" sample --model "$work/$pm.safetensors" "${adapter_args[@]}" $req \
      -n "$prof_batch" --steps "$steps" $(ctx_of "$pm") --profile --no-resume -o "$work/prof.safetensors"
  fi

  # ---- the GPU bench: f32 and f16 at batch 1k-64k (tuned), and the fixed tiles beside it
  if [ "$gpu_ok" = 1 ]; then
    stage bench 150 env DMC_BENCH_JSON="$out/bench.jsonl" DMC_BENCH_BATCHES="$bench_batches" \
      DMC_BENCH_STEPS="$steps" DMC_BENCH_CONFIGS="$bench_configs" "$bindir/gpu-bench" --bench none
    if [ "$software" = 0 ]; then
      stage bench-fixed 60 env DMC_BENCH_JSON="$out/bench-fixed.jsonl" DMC_BENCH_BATCHES=16384 \
        DMC_BENCH_STEPS="$steps" DMC_BENCH_NO_TUNE=1 DMC_BENCH_CONFIGS=d160 "$bindir/gpu-bench" --bench none
    fi
  fi

  # ---- the GPU tests on this adapter: the modules parity and gpu_cli of the test binary (with
  # --software only the tests at the path tests_filter within each)
  if [ "$gpu_ok" = 1 ] && [ ! -e "$bindir/it" ]; then
    note "the kit has no test binary (tests/it): no GPU tests run; prepare the kit again"
  elif [ "$gpu_ok" = 1 ]; then
    local mod
    for mod in parity gpu_cli; do
      stage "tests-$mod" 150 env DMC_REQUIRE_GPU=1 "$bindir/it" "$mod::$tests_filter"
    done
  fi

  # ---- the summary
  stage report 20 python3 "$root/scripts/device_check_report.py" "$out" && cp "$out/report.log" "$out/summary.md"
  note "device check done in $(($(date +%s) - t0)) s; summary: $out/summary.md"
  rm -rf "$work"
  return 0
}

case "$cmd" in
  prepare) prepare ;;
  run) run_half ;;
  *) echo "usage: scripts/device-check.sh prepare|run [options] (see --help)" >&2; exit 2 ;;
esac
