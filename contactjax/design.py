"""Optimal probing motions (the paper's "further work": object motions designed for detection).

Identification at one configuration (eq. 9) sees m test motions of the object.  We design them:

* **Parameters.**  x (m, 6) = [v_centre / ell, w] per motion (dimensionless, rad/s): the grasp
  centre moves with ell * x[:3] and the object turns with x[3:] (:func:`contactjax.sim.grasps.motion_twists`).
  The joint velocities follow from the hand's Jacobians at each grasp (every contact rolling
  with twist, :func:`contactjax.sim.probing.traced_qvel`).
* **Budget.**  Every motion set is scaled so that the RMS joint speed over its m samples and the
  chain joints equals ``joint_speed`` (rad/s): designed and random motions spend the same joint
  motion.  An optional per-joint bound ``max_joint_speed`` adds a smooth penalty.
* **Criterion.**  The Gauss-Newton information of the chart coordinates at the true contacts,
  I(x) = sum_k J_k^T J_k, J_k = d e_k / d delta (closed-form residual of eq. 7-9, rolling with
  twist, by forward-mode autodiff), per grasp of a distribution about the keyframe (joint and
  contact-point jitter).  Encoder noise on qdot enters e_k linearly through the same twists and
  its covariance does not depend on x, so I is the Fisher information up to a fixed weighting.
  ``"a"`` (A-optimal, default): mean over grasps of log trace(I^-1) - the linearised expected
  squared contact-point error (chart coordinates are metres on the tip).  ``"d"``: - mean
  log det(I) / 2n.
* **Optimiser.**  optax Adam on x, renormalised to unit RMS after every step (the criterion is
  scale-free), a few random restarts, the best kept.
* **Check.**  :func:`evaluate` runs a Monte-Carlo with encoder noise on held-out grasps: the same
  ``identify`` on designed and on random motions of the same budget (common noise draws).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .contact import get_model
from .residual import prepare, residual
from .sim.grasps import HandGrasp, contact_errors, hand_grasp, hand_measure, motion_twists, tilted_point
from .sim.probing import tip_jacobians, traced_qvel
from .solution import information_inverse as _spd_inverse

__all__ = [
    "DesignSpec",
    "information",
    "criterion",
    "criterion_functions",
    "design",
    "design_grasps",
    "evaluate",
    "keyframe_motion",
    "random_motions",
    "report_figure",
]


class DesignSpec(NamedTuple):
    """What to design for (numbers; the hand, its ProbeSetup and keyframe contacts s0 are passed
    beside it).  joint_speed: rad/s RMS budget.  max_joint_speed: rad/s per-joint bound (0: none).
    qpos_jitter: rad, point_jitter_deg: the grasp distribution about the keyframe."""

    m: int = 6
    joint_speed: float = 0.2
    max_joint_speed: float = 0.0
    qpos_jitter: float = 0.05
    point_jitter_deg: float = 15.0
    criterion: str = "a"


def _budget_qvel(hand, setup, g: HandGrasp, x, joint_speed, kin=None):
    """Joint velocities (m, nv) of motion x at grasp g, scaled to the RMS budget, and the scale.
    ``kin``: ``tip_jacobians(hand, g.q)`` when the caller has it."""
    Vo = motion_twists(x, g.centre, g.ell)
    qvel, _, _ = traced_qvel(hand, setup, g.q, g.s_true, Vo, kin=kin)
    ms = jnp.mean(qvel[:, setup.chain_dofs] ** 2)
    scale = joint_speed / jnp.sqrt(jnp.where(ms > 0, ms, 1.0))
    return qvel * scale, scale


def information(hand, setup, g: HandGrasp, x, joint_speed):
    """Gauss-Newton information I (2n, 2n) of the chart coordinates at grasp g's true contacts
    for motion x (m, 6) at the joint-speed budget, and the scaled joint velocities (m, nv).

    The tips hold still (one configuration, eq. 9), so their twists are J(q) qdot."""
    m, n = x.shape[0], hand.n
    kin = tip_jacobians(hand, g.q)  # (n, 4, 4), (n, 6, nv): once, for the joint velocities and the twists
    qvel, _ = _budget_qvel(hand, setup, g, x, joint_speed, kin=kin)
    twists = jnp.einsum("niv,mv->mni", kin[1], qvel)
    poses = jnp.broadcast_to(g.poses, (m, n, 4, 4))
    meas = prepare(poses, twists)
    anchors = tuple(t.anchor_from_point(g.s_true[i]) for i, t in enumerate(g.tips))
    model = get_model("rolling-twist")

    def e(delta):
        return residual(model, "closed", g.tips, anchors, delta, meas)[0].reshape(-1)

    Jd = jax.jacfwd(e)(jnp.zeros((n, 2), x.dtype)).reshape(-1, 2 * n)
    return Jd.T @ Jd, qvel


def criterion(hand, setup, grasps: HandGrasp, x, spec: DesignSpec):
    """The design criterion (a scalar to minimise) averaged over a batch of grasps (leading axis
    of every ``grasps`` leaf), with the joint-speed bound's penalty."""

    def one(g):
        I, qvel = information(hand, setup, g, x, spec.joint_speed)
        k = I.shape[0]
        if spec.criterion == "a":
            Iinv, _ = _spd_inverse(I, jnp.asarray(1e-300 if I.dtype == jnp.float64 else 1e-30, I.dtype))
            c = jnp.log(jnp.trace(Iinv))
        elif spec.criterion == "d":
            from .linalg import cholesky

            L, _ = cholesky(I, float(jnp.finfo(I.dtype).tiny))
            c = -2.0 * sum(jnp.log(L[j][j]) for j in range(k)) / k
        else:
            raise ValueError(f"criterion: {spec.criterion!r} (use 'a' or 'd')")
        pen = 0.0
        if spec.max_joint_speed > 0:
            pen = jnp.mean(jax.nn.relu(jnp.abs(qvel) / spec.max_joint_speed - 1.0) ** 2)
        return c, pen

    c, pen = jax.vmap(one)(grasps)
    return jnp.mean(c) + 10.0 * jnp.mean(pen)


def keyframe_motion(hand, setup, s0, x, joint_speed):
    """A designed motion x (m, 6) at the keyframe itself, scaled to the budget: dict of
    ``object_twist`` (m, 6) world-origin twists, ``qvel`` (m, nv) rad/s, ``qpos`` (nq,),
    ``grasp_centre`` (3,) m and ``grasp_size`` () m (the l of x's [v_centre / l, w])."""
    dtype = jnp.result_type(float)

    @jax.jit  # one program: op by op, the MJX kinematics dispatched hundreds of tiny compilations
    def at_keyframe(x):
        zero = jnp.zeros((), dtype)
        g0 = hand_grasp(hand, setup, s0, jax.random.PRNGKey(0), zero, zero)  # no jitter: the keyframe
        qvel, scale = _budget_qvel(hand, setup, g0, x, joint_speed)
        Vo = motion_twists(x, g0.centre, g0.ell) * scale  # qvel is linear in the object twist
        return dict(object_twist=Vo, qvel=qvel, qpos=g0.q, grasp_centre=g0.centre, grasp_size=g0.ell)

    return {k: np.asarray(v) for k, v in at_keyframe(jnp.asarray(x, dtype)).items()}


_FUNCS: dict = {}


def criterion_functions(hand, setup, spec: DesignSpec):
    """Jitted ``(f(x, G), value_and_grad(f)(x, G))`` of :func:`criterion` (the grasps are an
    argument, not a baked-in constant, so one compiled program serves every grasp sample and the
    persistent compilation cache can reuse it across processes)."""
    key = (id(hand), id(setup), spec)
    if key not in _FUNCS:

        def fn(x, G):
            return criterion(hand, setup, G, x, spec)

        _FUNCS[key] = (jax.jit(fn), jax.jit(jax.value_and_grad(fn)), hand, setup)  # keep hand/setup alive (ids)
    return _FUNCS[key][:2]


def design_grasps(hand, setup, s0, spec: DesignSpec, key, grasps: int) -> HandGrasp:
    """``grasps`` random grasps about the keyframe (a batched :class:`HandGrasp`)."""
    dtype = jnp.result_type(float)
    draw = jax.jit(jax.vmap(lambda k, a, b: hand_grasp(hand, setup, s0, k, a, b), in_axes=(0, None, None)))
    return draw(
        jax.random.split(key, grasps), jnp.asarray(spec.qpos_jitter, dtype), jnp.asarray(spec.point_jitter_deg, dtype)
    )


def random_motions(key, m, dtype=None):
    """Random motion parameters (m, 6): isotropic N(0, I) in [v_centre / ell, w] (the baseline
    the designed motions are compared with; the budget scaling happens later)."""
    return jax.random.normal(key, (m, 6), dtype or jnp.result_type(float))


def _unit(x):
    return x / jnp.sqrt(jnp.mean(x * x))


def design(hand, setup, s0, spec: DesignSpec, *, grasps=32, max_iter=300, restarts=4, lr=0.05, seed=0, progress=None):
    """Optimise probing motions for a hand at a keyframe grasp.

    Args:
      hand, setup, s0: from :func:`contactjax.sim.grasps.load_hand_grasp`.  spec: :class:`DesignSpec`.
      grasps: design grasps drawn about the keyframe (the criterion's average).  max_iter: Adam steps
        per restart.  restarts: random initial motions; the best final criterion is kept.
    Returns:
      dict: ``x`` (m, 6) best motion (unit RMS), ``history`` (restarts, max_iter + 1) criterion,
      ``x0`` (m, 6) that restart's initial (random) motion, ``criterion_random`` the criterion of
      ``restarts`` random motions (for reference).
    """
    import optax

    dtype = jnp.result_type(float)
    key = jax.random.PRNGKey(seed)
    kg, kx = jax.random.split(key)
    G = design_grasps(hand, setup, s0, spec, kg, grasps)
    f, vg = criterion_functions(hand, setup, spec)
    opt = optax.adam(lr)

    def step(x, s, G):  # the jitted value_and_grad does the work; Adam's update on (m, 6) is tiny
        v, gr = vg(x, G)
        upd, s = opt.update(gr, s, x)
        return _unit(optax.apply_updates(x, upd)), s, v

    best, hist, starts, crand = None, [], [], []
    for r in range(restarts):
        x = _unit(random_motions(jax.random.fold_in(kx, r), spec.m, dtype))
        crand.append(float(f(x, G)))
        starts.append(np.asarray(x))
        s = opt.init(x)
        h = []
        for i in range(max_iter):
            x, s, v = step(x, s, G)
            h.append(float(v))
            if progress is not None:
                progress(r * max_iter + i + 1, restarts * max_iter)
        h.append(float(f(x, G)))
        hist.append(h)
        if best is None or h[-1] < best[1]:
            best = (np.asarray(x), h[-1], r)
    return dict(
        x=best[0],
        history=np.asarray(hist),
        x0=starts[best[2]],
        criterion_random=np.asarray(crand),
        best_restart=best[2],
    )


ARMS = ("designed", "random", "random_translation")


def evaluate(
    hand,
    setup,
    s0,
    spec: DesignSpec,
    x,
    *,
    grasps=1024,
    qpos_noise=5e-5,
    qvel_noise=3e-3,
    init_error_deg=10.0,
    seed=1,
    chunk=512,
    max_iter=20,
):
    """Monte-Carlo check of a designed motion against random motions of the same budget.

    For each held-out grasp (seed ``seed``, drawn like the design grasps) and the same encoder
    noise draws: identify from the designed motion ``x`` and from a fresh random motion, both at
    the joint-speed budget; started ``init_error_deg`` off the truth.  A third arm,
    ``random_translation``, keeps only the random motion's centre velocity (the object does not
    turn): a stronger baseline for hands whose designed motions are mostly translations.

    Returns dict of per-grasp arrays for each arm in :data:`ARMS`: ``err_<arm>`` (grasps, n) in
    m, ``status_<arm>`` (grasps,), ``max_qvel_<arm>`` (grasps,) rad/s.
    """
    from .runtime import chunked_vmap
    from .solve import identify

    dtype = jnp.result_type(float)
    xd = jnp.asarray(x, dtype)

    def trial(key):
        ks = jax.random.split(key, 5)
        g = hand_grasp(
            hand, setup, s0, ks[0], jnp.asarray(spec.qpos_jitter, dtype), jnp.asarray(spec.point_jitter_deg, dtype)
        )
        ang = jnp.deg2rad(jnp.asarray(init_error_deg, dtype))
        kk = jax.random.split(ks[3], hand.n)
        init = jnp.stack([t.to_u(tilted_point(t, g.s_true[i], ang, kk[i])) for i, t in enumerate(g.tips)])
        xr = random_motions(ks[1], spec.m, dtype)
        arms = jnp.stack([xd, xr, xr.at[:, 3:].set(0.0)])  # designed, random, random translations

        def arm(xm):  # the same grasp and noise draws for every arm
            qvel, _ = _budget_qvel(hand, setup, g, xm, spec.joint_speed)
            poses, twists, _ = hand_measure(
                hand, setup, g, jnp.zeros((spec.m, 6), dtype), ks[2], qpos_noise, qvel_noise, qvel=qvel
            )
            sol = identify(g.tips, poses, twists, contact="rolling-twist", init=init, max_iter=max_iter)
            pe, _ = contact_errors(g.tips, sol, g.s_true)
            return pe, sol.status, jnp.max(jnp.abs(qvel))

        pe, st, mq = jax.vmap(arm)(arms)
        out = {}
        for i, name in enumerate(ARMS):
            out[f"err_{name}"], out[f"status_{name}"], out[f"max_qvel_{name}"] = pe[i], st[i], mq[i]
        return out

    keys = jax.random.split(jax.random.PRNGKey(seed + 1000), grasps)
    run = chunked_vmap(trial, chunk=min(chunk, grasps))
    return {k: np.asarray(v) for k, v in run(keys).items()}


def report_figure(out: dict, path: str, title: str = "") -> str:
    """PNG: criterion per Adam step (every restart), the designed motion's parameters, and the
    Monte-Carlo error distributions of designed vs random motions (when ``out`` has them)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    has_eval = "eval_err_designed" in out
    fig, axes = plt.subplots(1, 3 if has_eval else 2, figsize=(15 if has_eval else 10, 4))
    for r, h in enumerate(np.atleast_2d(out["history"])):
        axes[0].plot(h, label=f"restart {r}")
    for c in np.atleast_1d(out["criterion_random"]):
        axes[0].axhline(c, color="gray", ls=":", lw=0.8)
    axes[0].set_xlabel("Adam step")
    axes[0].set_ylabel("mean log trace(I^-1)  (random motions: dotted)")
    axes[0].legend(fontsize=8)
    x = np.asarray(out["motion"])
    im = axes[1].imshow(x.T, cmap="RdBu_r", vmin=-np.abs(x).max(), vmax=np.abs(x).max(), aspect="auto")
    axes[1].set_yticks(range(6), ["v_x/l", "v_y/l", "v_z/l", "w_x", "w_y", "w_z"])
    axes[1].set_xlabel("motion k")
    axes[1].set_title("designed motion (unit RMS; scaled to the budget per grasp)", fontsize=9)
    fig.colorbar(im, ax=axes[1])
    if has_eval:
        for name, col in (("designed", "C0"), ("random", "C3"), ("random_translation", "C1")):
            if f"eval_err_{name}" not in out:
                continue
            e = np.sort(np.asarray(out[f"eval_err_{name}"]).ravel() * 1e3)
            axes[2].plot(e, np.linspace(0, 1, e.size), color=col, label=f"{name}: median {np.median(e):.3f} mm")
        axes[2].set_xscale("log")
        axes[2].set_xlabel("contact-point error [mm] (held-out grasps, same noise and budget)")
        axes[2].set_ylabel("fraction of contacts")
        axes[2].legend(fontsize=8)
        axes[2].grid(alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
