"""Study throughput: the same cells with the study's two solvers, measured in one run.

    python benchmarks/bench_study.py [--config assets/studies/dlr3_noise_m.toml] [--ms 6,24]
        [--grasps 2048] [--solvers batch,vmap] [--json F] [--markdown F] [--no-pin]

For each m (a static factor: one compiled program per solver and m) two cells of the config's
first factor are run through the study runner: the first cell's time includes compilation, the
second's is the steady-state cell time (grasps/s of the whole pipeline: draw the grasp -> make its
measurements -> identify -> errors).  "x vmap" is each row's grasps/s over solver "vmap"'s at the
same m; "median mm" (contact-point error) shows that both solvers find the same answers.
"""

from __future__ import annotations

import dataclasses
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _common  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def main():
    ap = _common.parser()
    ap.add_argument("--config", default=os.path.join(ROOT, "assets", "studies", "dlr3_noise_m.toml"))
    ap.add_argument("--ms", default="6,24", help="values of the factor m to run")
    ap.add_argument("--grasps", type=int, default=2048, help="grasps per cell")
    ap.add_argument("--chunk", type=int, default=None, help="grasps per device per step (default: the config's)")
    ap.add_argument("--solvers", default="batch,vmap")
    args = ap.parse_args()
    jax, dev = _common.start(args, "bench_study")
    from contactjax import study

    base = study.load_config(args.config)
    rows, raw = [], []
    for m in [int(x) for x in args.ms.split(",")]:
        rate = {}
        for solver in args.solvers.split(","):
            factors = {k: v for k, v in base.factors.items() if k != "m"}
            first = next(iter(factors)) if factors else None
            cfg = dataclasses.replace(
                base,
                grasps=args.grasps,
                chunk=args.chunk or base.chunk,
                solver=solver,
                base={**base.base, "m": m},
                factors={first: factors[first][:2]} if first else {},
            )
            runner = study.Runner(cfg)
            cells = study.cells(cfg)
            times, res = [], []
            for cell in cells[:2]:
                t0 = time.perf_counter()
                r = runner.run_cell(cell)
                times.append(time.perf_counter() - t0)
                res.append(study.summarize(r, cfg.success_mm))
            steady = times[-1]
            rate[solver] = args.grasps / steady
            med = res[-1]["point_err_median_mm"]
            raw.append(
                dict(
                    m=m,
                    solver=solver,
                    first_s=times[0],
                    cell_s=steady,
                    grasps_per_s=rate[solver],
                    median_mm=med,
                    converged=res[-1]["converged_rate"],
                )
            )
            rows.append(
                [
                    solver,
                    m,
                    f"{times[0]:.1f}",
                    f"{steady:.2f}",
                    f"{rate[solver]:,.0f}",
                    None,
                    f"{med:.4f}",
                    f"{res[-1]['converged_rate']:.3f}",
                ]
            )
            print(
                f"m={m:3d} {solver:6s} first cell {times[0]:7.1f} s  cell {steady:7.2f} s  {rate[solver]:9,.0f} "
                f"grasps/s  "
                f"median {med:.4f} mm  converged {res[-1]['converged_rate']:.3f}",
                flush=True,
            )
        for row in rows[-len(rate) :]:
            row[5] = f"{rate[row[0]] / rate['vmap']:.2f}" if "vmap" in rate else "-"
    cols = ["solver", "m", "first cell s (compile)", "cell s", "grasps/s", "x vmap", "median mm", "converged"]
    print("| " + " | ".join(cols) + " |")
    for row in rows:
        print("| " + " | ".join(str(c) for c in row) + " |")
    _common.save(
        args,
        dev,
        "bench_study: study cells by solver",
        f"config {os.path.relpath(args.config, ROOT)}, {args.grasps} grasps per cell",
        cols,
        rows,
        dict(rows=raw),
    )


if __name__ == "__main__":
    main()
