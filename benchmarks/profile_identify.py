"""Where identify's time goes on the CPU: the closed-form residual (primal), one linearization,
10 LM iterations and the full identify, each vmapped over 4096 grasps (n = 3, m = 10, float32,
one pinned core); plus the residual and linearization with the batch axis last.

    python benchmarks/profile_identify.py
"""

import os
import time

import jax
import jax.numpy as jnp

import contactjax as cj
from contactjax import residual as R
from contactjax import solve as S

N, M, B = 3, 10, 4096
MODEL = cj.get_model("rolling-twist")


def bench(name, f, *args):
    jax.block_until_ready(f(*args))
    t = time.perf_counter()
    for _ in range(3):
        jax.block_until_ready(f(*args))
    print(f"{name:<24}{3 * B / (time.perf_counter() - t):>10.0f} grasps/s", flush=True)


def main():
    os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    jax.config.update("jax_enable_x64", True)
    tips64 = [cj.Sphere.create(0.012) for _ in range(N)]
    g = jax.jit(jax.vmap(lambda k: cj.synth.random_grasp(k, tips64, M)))(jax.random.split(jax.random.PRNGKey(0), B))
    dt = jnp.float32
    tips = tuple(cj.Sphere(jnp.asarray(0.012, dt), jnp.zeros(3, dt)) for _ in range(N))
    P, V, U = (x.astype(dt) for x in (g.poses, g.twists, g.true_u + 0.1))

    def setup(p, v, u):
        return R.prepare(p, v), tuple(t.anchor_from_u(u[i]) for i, t in enumerate(tips))

    def res(p, v, u):
        meas, anc = setup(p, v, u)
        return R.objective(MODEL, "closed", tips, anc, jnp.zeros((N, 2), dt), meas)

    def lin(p, v, u):
        meas, anc = setup(p, v, u)
        return S._linearize(MODEL, "closed", tips, meas)(anc).A

    def lm(p, v, u):
        meas, anc = setup(p, v, u)
        return S._lm(cj.lm.LMConfig(10, 3e-6, 1e-7), MODEL, "closed", tips, meas, anc).lin.cost

    bench("residual x1", jax.jit(jax.vmap(res)), P, V, U)
    bench("linearized x1", jax.jit(jax.vmap(lin)), P, V, U)
    bench("lm 10 it", jax.jit(jax.vmap(lm)), P, V, U)
    bench("identify", jax.jit(jax.vmap(lambda p, v, u: cj.identify(tips, p, v, init=u, max_iter=10))), P, V, U)
    Pt, Vt, Ut = (jnp.moveaxis(x, 0, -1) for x in (P, V, U))
    bench("residual batch-last", jax.jit(jax.vmap(res, in_axes=-1)), Pt, Vt, Ut)
    bench("linearized batch-last", jax.jit(jax.vmap(lin, in_axes=-1, out_axes=-1)), Pt, Vt, Ut)


if __name__ == "__main__":
    main()
