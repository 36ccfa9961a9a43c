#!/usr/bin/env python3
"""Markdown table of a guidance sweep: `dmc eval --json` lines on stdin (scripts/sweep-*.sh)."""
import json
import sys

rows = [json.loads(line) for line in sys.stdin if line.strip()]
if not rows:
    sys.exit("no lines on stdin")
drive = rows[0]["metrics"]["task"] == "drive"
if drive:
    head = ["method", "scale", "ACC", "ACC[ST]", "ACC[SP]", "minADE (m)", "minFDE (m)",
            "collision", "off-road"]
else:
    head = ["method", "scale", "accuracy", "spurious", "energy"]
head += ["forward rows / traj", "backward rows / traj", "ms / traj"]
print("| " + " | ".join(head) + " |")
print("|" + "---|" * len(head))
for r in rows:
    o, m, n = r["options"], r["metrics"], r["network_evaluations"]
    k = m["samples"]
    scale = o["guidance_scale"] if o["method"] in ("cg", "cfg") else "-"
    if isinstance(scale, float) and scale.is_integer():
        scale = int(scale)
    cells = [o["method"], str(scale)]
    if drive:
        e = m["extra"]
        cells += [f"{m['accuracy']:.3f}", f"{e['acc_st']:.3f}", f"{e['acc_sp']:.3f}",
                  f"{e['min_ade']:.2f}", f"{e['min_fde']:.2f}",
                  f"{100 * e['collision_rate']:.1f}%", f"{100 * e['offroad_rate']:.1f}%"]
    else:
        cells += [f"{m['accuracy']:.3f}", f"{100 * m['spurious_rate']:.1f}%",
                  f"{m['energy_distance']:.4f}"]
    cells += [f"{n['forward_rows'] / k:g}", f"{n['backward_rows'] / k:g}",
              f"{1000 * r['seconds_per_trajectory']:.2f}"]
    print("| " + " | ".join(cells) + " |")
