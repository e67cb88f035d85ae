"""Command-line front end (thin: parse, call the library, write files).

``contactjax demo [--out DIR] [--grasps N]`` runs an identification example end to end on
exact and noisy synthetic grasps of a three-finger hand with spherical tips (the paper's setup),
prints a table and writes a figure of the error landscape L(u) (cf. the paper's fig. 7).
"""

from __future__ import annotations

import argparse
import os
import sys
import time


class CLIError(Exception):
    """A user error: printed as one line, exit status 2."""


def _progress(i, total, label, t0):
    width = 30
    done = int(width * i / total)
    sys.stdout.write(f"\r  {label} [{'#' * done}{'.' * (width - done)}] {i}/{total}  {time.time() - t0:5.1f} s")
    sys.stdout.flush()
    if i == total:
        sys.stdout.write("\n")


def cmd_demo(args):
    from .runtime import pin_to_one_core

    pin_to_one_core(0)  # the known XLA-CPU stall hazard on 2-core machines (DEVELOPMENT.md)
    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np

    import contactjax as cj
    from contactjax.runtime import chunked_vmap

    if args.grasps < 1:
        raise CLIError("--grasps must be a positive integer")
    os.makedirs(args.out, exist_ok=True)
    tips = [cj.Sphere.create(0.012) for _ in range(3)]
    m = 10
    print(f"contactjax demo: {args.grasps} random three-finger grasps (12 mm spherical tips, m = {m} samples,")
    print("rolling with twist), contact points identified from fingertip poses and twists alone, init=None.\n")
    rows = []
    ident = chunked_vmap(lambda p, v: cj.identify(tips, p, v), chunk=min(args.grasps, 128))
    levels = [("exact", 0.0), ("noise 0.1 %", 1e-3), ("noise 1 %", 1e-2)]
    t0 = time.time()
    for li, (label, sigma) in enumerate(levels):
        keys = jax.random.split(jax.random.PRNGKey(li), args.grasps)
        g = jax.vmap(lambda k, sigma=sigma: cj.synth.random_grasp(k, tips, m, twist_noise=sigma))(keys)
        sol = ident(g.poses, g.twists)
        err = np.linalg.norm(np.asarray(sol.point - g.true_point[:, 0]), axis=-1).ravel() * 1e3
        nerr = np.degrees(np.arccos(np.clip(np.sum(np.asarray(sol.normal) * np.asarray(g.true_normal[:, 0]), -1), -1, 1))).ravel()
        st = np.bincount(np.asarray(sol.status), minlength=len(cj.Status))
        rows.append((label, np.median(err), np.percentile(err, 95), np.median(nerr), st[cj.Status.CONVERGED] / args.grasps))
        _progress(li + 1, len(levels), "identifying", t0)
    el = time.time() - t0
    print(f"\n{'data':<14}{'median error':>14}{'95th pct':>12}{'normal err':>12}{'converged':>11}")
    for label, med, p95, nmed, conv in rows:
        print(f"{label:<14}{med:>11.2e} mm{p95:>9.2e} mm{nmed:>10.2e} deg{conv:>9.0%}")
    print(f"\n{3 * args.grasps} identifications in {el:.1f} s (including compilation).")
    print("noise: Gaussian on the fingertip twists, std relative to the motion (1 % = 0.01 rad/s on 1 rad/s).")

    # error landscape of finger 2 over its global parameters (others at the truth), cf. fig. 7
    from .residual import objective, prepare

    g = cj.synth.random_grasp(jax.random.PRNGKey(7), tips, m)
    meas = prepare(g.poses, g.twists)
    model = cj.get_model("rolling-twist")
    lon = jnp.linspace(-jnp.pi, jnp.pi, 121)
    lat = jnp.linspace(-jnp.pi / 2 + 1e-3, jnp.pi / 2 - 1e-3, 61)
    U = jnp.stack(jnp.meshgrid(lon, lat, indexing="xy"), -1)

    def L_at(u):
        anc = tuple(t.anchor_from_point(s) for t, s in zip(tips, g.true_point_local))
        anc = (anc[0], tips[1].point(u), anc[2])
        return objective(model, "closed", tips, anc, jnp.zeros((3, 2)), meas)

    Lg = np.asarray(jax.jit(jax.vmap(jax.vmap(L_at)))(U))
    path = os.path.join(args.out, "landscape.png")
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:  # pragma: no cover - matplotlib is a dependency of the plot extra
        print("matplotlib not installed: no figure written")
        return 0
    fig, ax = plt.subplots(figsize=(7, 3.6))
    im = ax.pcolormesh(np.degrees(lon), np.degrees(lat), np.log10(Lg + 1e-12), shading="auto", cmap="viridis")
    tu = np.degrees(np.asarray(g.true_u[1]))
    ax.plot(tu[0], tu[1], "r*", ms=14, label="true contact")
    ax.set_xlabel("longitude u1 of finger 2 [deg]")
    ax.set_ylabel("latitude u2 [deg]")
    ax.set_title("log10 L(u) over finger 2's tip (eq. 9), other fingers at the truth")
    ax.legend(loc="lower right")
    fig.colorbar(im, ax=ax)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    print(f"figure: {path}")
    return 0


def build_parser():
    p = argparse.ArgumentParser(prog="contactjax", description="contact point identification from joint data")
    sub = p.add_subparsers(dest="command", required=True)
    d = sub.add_parser("demo", help="identification example on synthetic grasps: table and figure")
    d.add_argument("--out", default="demo_out", help="folder for the figures (default: demo_out)")
    d.add_argument("--grasps", type=int, default=512, help="grasps per noise level (default: 512)")
    d.set_defaults(func=cmd_demo)
    return p



def main(argv=None):
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:  # argparse already printed its one-line usage error
        return int(e.code or 0)
    try:
        return args.func(args)
    except CLIError as e:
        print(f"contactjax {args.command}: error: {e}", file=sys.stderr)
        return 2
    except (ValueError, OSError) as e:
        print(f"contactjax {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
