#!/usr/bin/env python3
"""The device check's summary: reads what `scripts/device-check.sh run` wrote to its output
folder and prints summary.md (card, driver, GEMM rate against the card's nominal peak, dmc
against eager PyTorch on the same request, f16 against f32, the goals of docs/perf.md, "The device
check", met or not, the agreement check, the profile, the tests and every stage's exit status). Standard library only.
"""

import glob
import json
import os
import re
import sys

# Vendor datasheet peaks (TFLOP/s, dense): FP32 on the CUDA cores, FP16 on the tensor cores.
# dmc's f16 path stores weights in f16 and accumulates in f32 on the CUDA cores, so its ceiling
# is the FP32 number; the FP16 tensor figure is what cuBLAS/PyTorch f16 can reach.
PEAKS = [
    ("H100 PCIe", 51.2, 756.0),
    ("H100 NVL", 60.0, 835.0),
    ("H100", 66.9, 989.4),  # SXM5 (H100 80GB HBM3)
    ("H200", 66.9, 989.4),
    ("A100", 19.5, 312.0),
    ("L40S", 91.6, 362.0),
]

GOAL_BATCH = 16384


def last_json(path):
    try:
        lines = open(path, errors="replace").read().splitlines()
    except OSError:
        return None
    for line in reversed(lines):
        line = line.strip()
        if line.startswith("{") and line.endswith("}"):
            try:
                return json.loads(line)
            except ValueError:
                continue
    return None


def jsonl(path):
    out = []
    try:
        for line in open(path):
            line = line.strip()
            if line:
                try:
                    out.append(json.loads(line))
                except ValueError:
                    pass
    except OSError:
        pass
    return out


def read(path, default=""):
    try:
        return open(path, errors="replace").read()
    except OSError:
        return default


def main(out):
    p = lambda *a: os.path.join(out, *a)
    lines = ["# dmc device check", ""]
    status = read(p("STATUS")).strip()
    if status:
        lines += ["Notes from the run:", ""] + [f"- {s}" for s in status.splitlines()] + [""]
    devices = []
    try:
        devices = json.load(open(p("devices.json")))
    except (OSError, ValueError):
        pass
    smi = read(p("nvidia-smi.txt"))
    m = re.search(r"Driver Version:\s*([\d.]+)", smi)
    card = None
    lines += ["## Machine", ""]
    for d in devices:
        lines.append(f"- adapter: **{d['name']}** ({d['device_type']}, {d['backend']}; driver {d['driver']} {d['driver_info']})")
        if d.get("is_real_gpu") and card is None:
            card = d["name"]
    if m:
        lines.append(f"- NVIDIA driver (nvidia-smi): {m.group(1)}")
    g = re.search(r"\|\s+\d+\s+(NVIDIA [^|]*?)\s{2,}", smi)
    if g:
        lines.append(f"- nvidia-smi card: {g.group(1).strip()}")
        card = card or g.group(1).strip()
    for l in read(p("machine.txt")).splitlines():
        if l.startswith(("torch", "glibc", "python", "PRETTY", "commit", "built")):
            lines.append(f"- {l}")
    lines.append("")
    peak = next(((n, f32, f16) for n, f32, f16 in PEAKS if card and n.lower() in card.lower()), None)

    # GEMM and the model lines of the bench
    bench = jsonl(p("bench.jsonl"))
    gp = next((b for b in bench if b.get("kind") == "gemm_peak"), None)
    goals = []
    lines += ["## GEMM (dmc's kernel, tuned tiles)", ""]
    if gp:
        f32 = gp["f32_gflops"]
        f16 = gp.get("f16_gflops")
        lines.append(f"- {gp['n']}^3 f32: **{f32:.4g} GFLOP/s**" + (f", f16 weights: **{f16:.4g} GFLOP/s** ({f16 / f32:.2f}x)" if f16 else ""))
        if peak:
            frac = f32 / (peak[1] * 1e3)
            lines.append(f"- nominal {peak[0]} FP32 peak {peak[1]} TFLOP/s: **{100 * frac:.1f}%** of it" + (f"; f16 {100 * f16 / (peak[2] * 1e3):.1f}% of the FP16 tensor-core peak ({peak[2]} TFLOP/s)" if f16 else ""))
            goals.append(("GEMM >= 40% of f32 peak", frac >= 0.40, f"{100 * frac:.1f}%"))
        else:
            goals.append(("GEMM >= 40% of f32 peak", None, "the card's nominal peak is not in the table"))
        fixed = next((b for b in jsonl(p("bench-fixed.jsonl")) if b.get("kind") == "gemm_peak"), None)
        if fixed:
            lines.append(f"- with the fixed tiles (--no-tune): f32 {fixed['f32_gflops']:.4g} GFLOP/s" + (f", f16 {fixed['f16_gflops']:.4g}" if fixed.get("f16_gflops") else ""))
    else:
        lines.append("- not measured (no bench output)")
        goals.append(("GEMM >= 40% of f32 peak", None, "unmeasured"))
    lines.append("")
    models = [b for b in bench if b.get("kind") == "model"]
    if models:
        lines += ["## GPU bench (random weights, DDPM, in-process, one warm run each)", "",
                  "| config | precision | batch | steps | trajectory-steps/s | GFLOP/s | of f32 GEMM rate |", "|---|---|---|---|---|---|---|"]
        for b in models:
            lines.append(f"| {b['config']} | {b['precision']} | {b['batch']} | {b['steps']} | {b['trajectory_steps_per_second']:.4g} | {b['gflops']:.1f} | {100 * b['of_f32_gemm_peak']:.0f}% |")
        lines.append("")
        ratios = []
        for b in models:
            if b["precision"] == "f16" and b["batch"] >= GOAL_BATCH:
                f = next((c for c in models if c["config"] == b["config"] and c["batch"] == b["batch"] and c["precision"] == "f32"), None)
                if f:
                    ratios.append((b["config"], b["batch"], b["trajectory_steps_per_second"] / f["trajectory_steps_per_second"]))
        if ratios:
            worst = min(r[2] for r in ratios)
            goals.append(("f16 >= 1.8x f32 (bench, batch >= 16k)", worst >= 1.8, ", ".join(f"{c} {n}: {r:.2f}x" for c, n, r in ratios)))
    if not any(g[0].startswith("f16") for g in goals):
        goals.append(("f16 >= 1.8x f32 (bench, batch >= 16k)", None, "unmeasured"))

    # dmc against PyTorch on the same request
    rows = []
    for f in sorted(glob.glob(p("torch-*.log"))):
        tag = os.path.basename(f)[len("torch-") : -len(".log")]
        t = last_json(f)
        d = last_json(p(f"dmc-{tag}.log"))
        mm = re.match(r"(.+)-(\d+)-(f32|f16)$", tag)
        if not mm:
            continue
        rows.append((mm.group(1), int(mm.group(2)), mm.group(3), d, t))
    lines += ["## dmc against eager PyTorch: the same model file and request", ""]
    if rows:
        lines += ["| model | batch | precision | dmc traj-steps/s (`dmc sample` wall) | PyTorch traj-steps/s (warm) | dmc / PyTorch |", "|---|---|---|---|---|---|"]
        for model, n, prec, d, t in rows:
            ds = d.get("trajectory_steps_per_second") if d else None
            ts = t.get("trajectory_steps_per_second") if t else None
            r = ds / ts if ds and ts else None
            lines.append(f"| {model} | {n} | {prec} | {ds and f'{ds:.4g}' or '-'} | {ts and f'{ts:.4g}' or '-'} ({t and t.get('backend')} {t and t.get('device')}) | {r and f'{r:.2f}x' or '-'} |")
            if model in ("drive-mlp", "drive-tf") and n >= GOAL_BATCH and prec == "f32":
                real = t is not None and t.get("backend") == "torch" and str(t.get("device", "")).startswith("cuda")
                goal = f"{model} batch {n} >= 1.0x PyTorch CUDA eager"
                if r and real:
                    goals.append((goal, r >= 1.0, f"{r:.2f}x"))
                elif r:
                    goals.append((goal, None, f"{r:.2f}x against {t.get('backend')} on {t.get('device')}, not CUDA"))
                else:
                    goals.append((goal, None, "unmeasured"))
        lines.append("")
        lines.append("dmc's rate is its `--json` `trajectory_steps_per_second` (the sampling loop of one process, pipeline compilation and output included); PyTorch's is one warm run after an untimed 2-step run, CUDA synchronised, TF32 off.")
        lines.append("")
    else:
        lines += ["- not measured", ""]
    for name in ("drive-mlp", "drive-tf"):
        if not any(g[0].startswith(name) for g in goals):
            goals.append((f"{name} batch >= 16k >= 1.0x PyTorch CUDA eager", None, "unmeasured"))

    agree = []
    for f in sorted(glob.glob(p("agree-*.log"))):
        if f.endswith("-dmc.log"):
            continue
        j = last_json(f)
        if j and "rel_err_vs_compare" in j:
            agree.append(f"{os.path.basename(f)[6:-4]}: {j['rel_err_vs_compare']:.2e}")
    lines += ["## Agreement: the PyTorch sampler with dmc's Philox noise against dmc on the GPU", ""]
    lines += [f"- max|torch - dmc| / max|dmc|, {a}" for a in agree] or ["- not measured"]
    lines.append("")

    lines += ["## Goals (H100 class)", "", "| goal | status | measured |", "|---|---|---|"]
    for name, ok, what in goals:
        st = "unmeasured" if ok is None else ("met" if ok else "**not met**")
        lines.append(f"| {name} | {st} | {what} |")
    lines.append("")

    prof = sorted(glob.glob(p("profile-*.log")))
    if prof:
        text = read(prof[0]).strip().splitlines()
        lines += [f"## Per-kernel device time ({os.path.basename(prof[0])[8:-4]})", "", "```"] + text[-40:] + ["```", ""]
    tune = []
    try:
        for d in json.load(open(p("tune.json"))):
            for t in d["tiles"]:
                tune.append(f"{d['name']}: {t['class']} -> {'x'.join(map(str, t['tile']))} ({t['ms']:.3f} ms)" if t.get("ms") else f"{d['name']}: {t['class']} -> {t['tile']}")
    except (OSError, ValueError, KeyError, TypeError):
        pass
    if tune:
        lines += ["## Tuned tiles", ""] + [f"- {t}" for t in tune] + [""]
    tests = []
    for f in sorted(glob.glob(p("tests-*.log"))):
        res = [l for l in read(f).splitlines() if l.startswith("test result") or "FAILED" in l or "panicked" in l]
        tests.append(f"- {os.path.basename(f)[6:-4]}: " + ("; ".join(res[-3:]) if res else "no result line"))
    if tests:
        lines += ["## GPU tests (DMC_REQUIRE_GPU=1)", ""] + tests + [""]
    st = read(p("stages.tsv")).strip().splitlines()
    if st:
        lines += ["## Stages", "", "| stage | exit | seconds | limit |", "|---|---|---|---|"]
        lines += ["| " + " | ".join(l.split("\t")) + " |" for l in st[1:]]
        lines.append("")
    print("\n".join(lines))
    summary = {"card": card, "goals": [{"goal": n, "met": ok, "measured": w} for n, ok, w in goals], "agreement": agree}
    with open(p("summary.json"), "w") as f:
        json.dump(summary, f, indent=1)
    return 0


if __name__ == "__main__":
    if len(sys.argv) != 2:
        print("usage: device_check_report.py OUT_DIR", file=sys.stderr)
        sys.exit(2)
    sys.exit(main(sys.argv[1]))
