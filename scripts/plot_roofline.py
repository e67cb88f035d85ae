"""Figure: identify's rates beside the two floors of the same machine (issue 22's roofline).

    python scripts/plot_roofline.py [--out assets/figures/roofline.png] [JSON ...]

Reads bench_fused JSON files (default: benchmarks/cpu_fused.json and
benchmarks/gpu_fused_h100.json, from ``bench_fused.py --json``).  One group of bars per machine
and dtype, log scale, grasps per second: the read floor (a program that only reads the loop's
inputs once), the flop floor (the peak arithmetic rate over the loop's flops per grasp: the
device's data sheet on a GPU, a large matrix product's measured rate on a CPU), the LM loop
alone (XLA, and the fused kernel where it ran) and a whole identify.  The lower floor binds; each
rate's fraction of it is printed beside its bar.  A file without the peak (written before
bench_fused stored it) takes the data sheet's of the card its device kind or file name names
(``bench_fused.PEAKS``), or shows no flop floor.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "benchmarks"))
from bench_fused import PEAKS  # noqa: E402


def groups(path):
    """[(label, {bar: rate})] for every (dtype, batch) of one bench_fused JSON file."""
    with open(path) as f:
        doc = json.load(f)
    dev = str(doc.get("device", "?"))
    name = os.path.basename(path).replace(".json", "")
    where = (doc.get("device_kind") or name).lower()
    sheet = next((v for k, v in PEAKS.items() if k.lower() in where), {})
    out = {}
    for r in doc["rows"]:
        key = (r["dtype"], r["batch"])
        g = out.setdefault(key, {})
        if r["kernel"] == "roofline":
            g["read floor"] = r["read_rate"]
            peak = r.get("peak_flops") or sheet.get(r["dtype"])
            steps = r.get("steps") or g.get("_steps")
            if r.get("flop_per_lin") and peak and steps:
                g["flop floor"] = peak / (r["flop_per_lin"] * steps)
        else:
            kern = "fused kernel" if r["kernel"] == "pallas" else r["kernel"].upper()
            g[f"loop, {kern}"] = r["loop_rate"]
            if r.get("identify_rate") is not None and math.isfinite(r["identify_rate"]):
                g[f"identify, {kern} loop"] = r["identify_rate"]
            g["_steps"] = r["steps"]
    host = "GPU" if "cuda" in dev or "gpu" in dev else "CPU, one core"
    return [
        (f"{name} ({host})\n{dt}, batch {b:,}", {k: v for k, v in g.items() if not k.startswith("_")})
        for (dt, b), g in out.items()
    ]


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("json", nargs="*", default=["benchmarks/cpu_fused.json", "benchmarks/gpu_fused_h100.json"])
    ap.add_argument("--out", default=os.path.join("assets", "figures", "roofline.png"))
    a = ap.parse_args()
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    gs = [g for p in a.json for g in groups(p)]
    if not gs:
        raise SystemExit("plot_roofline: no rows in the given JSON files")
    colors = {"read floor": "0.75", "flop floor": "0.45"}
    height = 1.0 + sum(0.3 * len(g) + 0.55 for _, g in gs)
    fig, axes = plt.subplots(len(gs), 1, figsize=(8, height))
    axes = [axes] if len(gs) == 1 else list(axes)
    for ax, (label, bars) in zip(axes, gs):
        names = list(bars)
        vals = [bars[k] for k in names]
        cols = [colors.get(k, "tab:blue" if k.startswith("loop") else "tab:orange") for k in names]
        y = range(len(names))
        ax.barh(y, vals, color=cols)
        ax.set_yticks(list(y), names)
        ax.invert_yaxis()
        ax.set_xscale("log")
        ax.set_title(label, fontsize=9, loc="left")
        floors = [bars[k] for k in ("read floor", "flop floor") if k in bars]
        bind = min(floors) if floors else None
        for yi, (k, v) in enumerate(zip(names, vals)):
            txt = f"{v:.3g} /s"
            if bind and "floor" not in k:
                txt += f"  ({100 * v / bind:.1f} % of the binding floor)"
            ax.text(v, yi, " " + txt, va="center", fontsize=7)
        ax.set_xlim(min(vals) / 3, max(vals) * 30)
    axes[-1].set_xlabel("grasps per second (log scale)")
    fig.suptitle("identify and its LM loop against the read and flop floors of the same machine", fontsize=10)
    fig.tight_layout()
    os.makedirs(os.path.dirname(a.out) or ".", exist_ok=True)
    fig.savefig(a.out, dpi=130)
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
