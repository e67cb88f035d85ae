"""What every benchmark script shares: the common options, the process set-up (pinning, x64,
the header line) and the exact synthetic batch of the identification problem."""

from __future__ import annotations

import argparse
import platform
import time


def parser(**defaults) -> argparse.ArgumentParser:
    """An ArgumentParser with --json, --markdown and --no-pin (and the caller's own options)."""
    ap = argparse.ArgumentParser()
    ap.add_argument("--json", default=None, help="save raw numbers to this file")
    ap.add_argument(
        "--markdown",
        default=None,
        help="append the table (with command, machine, date) to this file, e.g. benchmarks/RESULTS.md",
    )
    ap.add_argument("--no-pin", action="store_true", help="do not pin to one core (GPU runs, or to compare)")
    return ap


def start(args, name: str, extra: str = ""):
    """Pin to one core unless --no-pin (the XLA-CPU stall hazard, DEVELOPMENT.md), enable x64,
    print the header line; returns (jax, device)."""
    if not args.no_pin:
        from contactjax.runtime import pin_to_one_core

        pin_to_one_core(0)
    import jax

    jax.config.update("jax_enable_x64", True)
    dev = jax.devices()[0]
    print(
        f"# contactjax {name}  jax {jax.__version__}{extra}  device {dev.platform}:{dev.device_kind}  "
        f"python {platform.python_version()}  {time.strftime('%Y-%m-%d %H:%M')}"
    )
    return jax, dev


def synth_batch(n: int, m: int, batch: int, seed: int = 0, radius: float = 0.012):
    """Exact rolling-with-twist grasps of n spherical tips, m samples: (distinct grasps (at most
    4096, a :class:`contactjax.synth.Grasp` batch), tile(x, B) repeating them to B)."""
    import jax
    import jax.numpy as jnp

    import contactjax as cj

    tips = [cj.Sphere.create(radius) for _ in range(n)]
    keys = jax.random.split(jax.random.PRNGKey(seed), min(batch, 4096))
    g = jax.jit(jax.vmap(lambda k: cj.synth.random_grasp(k, tips, m)))(keys)

    def tile(x, B):
        reps = -(-B // x.shape[0])
        return jnp.concatenate([x] * reps, 0)[:B] if B > x.shape[0] else x[:B]

    return g, tile


def save(args, dev, title: str, note: str, columns: list, cells: list, payload: dict) -> None:
    """Append a markdown table (title with date and device, the exact command, ``note``) to
    --markdown and dump ``payload`` (plus the device and jax version) to --json."""
    import json
    import sys

    import jax

    if args.markdown:
        lines = [
            "",
            f"### {title} run {time.strftime('%Y-%m-%d %H:%M')} on {dev.platform}:{dev.device_kind}, jax "
            f"{jax.__version__}",
            "",
            f"Command: `python {' '.join(sys.argv)}`{'; ' + note if note else ''}",
            "",
            "| " + " | ".join(columns) + " |",
            "|" + "|".join("---" if i == 0 else "---:" for i in range(len(columns))) + "|",
        ]
        lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in cells]
        with open(args.markdown, "a") as fh:
            fh.write("\n".join(lines) + "\n")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(dict(device=str(dev), jax=jax.__version__, **payload), fh, indent=1)


def dlr3_rolling(seconds: float, scene: str = "dlr3_sphere"):
    """The rolling-log benchmarks' set-up, after :func:`start`-style pinning and x64: the three-finger
    hand of assets/scenes/<scene>.xml (a 30 mm sphere; ``dlr3_ellipsoid``: an ellipsoid) and
    ``sim(motion) -> dict of NumPy arrays``, the exact kinematic simulator (jitted once) run for
    ``seconds`` from the scene's grasp keyframe."""
    import os

    import jax
    import jax.numpy as jnp
    import numpy as np

    from contactjax.hands import Hand
    from contactjax.sim.kinematic import RollingScene, simulate

    path = os.path.join(os.path.dirname(__file__), "..", "assets", "scenes", f"{scene}.xml")
    hand = Hand.from_mjcf(path, "f1_tip,f2_tip,f3_tip")
    scene = RollingScene.from_hand(hand)
    fn = jax.jit(lambda q, mo: simulate(scene, q, mo, seconds))
    q0 = jnp.asarray(hand.model.key_qpos[0])
    return hand, lambda motion: jax.tree_util.tree_map(np.asarray, fn(q0, motion))


def identify_batch(tips, poses, twists, init=None, **kw):
    """``contactjax.identify`` on a batch through the structure-of-arrays kernel (rolling with
    twist, closed form): what the benchmarks call "batch" (the removed ``identify_batch`` alias)."""
    import contactjax as cj

    return cj.identify(tips, poses, twists, contact="rolling-twist", init=init, method="closed", solver="batch", **kw)


def planted_theta(rng, n: int, k: int):
    """Issue 42's planted model error (4n + k,) in contactjax.model_error.KINDS order: every tip's
    size off by U(-0.5, 0.5) mm, every tip centre moved 0.5 mm in a random direction, every joint
    zero off by N(0, 0.5 deg); drawn from the NumPy generator ``rng`` in that order."""
    import numpy as np

    theta = np.zeros(4 * n + k)
    theta[:n] = rng.uniform(-0.5e-3, 0.5e-3, n)
    d = rng.normal(size=(n, 3))
    theta[n : 4 * n] = (0.5e-3 * d / np.linalg.norm(d, axis=1, keepdims=True)).ravel()
    theta[4 * n :] = np.radians(0.5) * rng.normal(size=k)
    return theta
