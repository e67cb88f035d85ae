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
from .geometry import cast_surfaces, map_tips
from .linalg import small_spd_inverse
from .model_error import KINDS
from .residual import prepare, residual
from .sim.grasps import HandGrasp, contact_errors, hand_grasp, hand_measure, motion_twists, tilted_point
from .sim.probing import tip_jacobians, traced_qvel
from .solution import information_inverse as _spd_inverse

__all__ = [
    "CalibrationGrasp",
    "DesignSpec",
    "calibration_criterion",
    "calibration_grasp",
    "calibration_grasps",
    "calibration_information",
    "calibration_prior",
    "choose_calibration_grasps",
    "evaluate_calibration",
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
    qpos_jitter: rad, point_jitter_deg: the grasp distribution about the keyframe.

    target: ``"contacts"`` (each grasp's contact points: the criterion above) or
    ``"calibration"`` (the hand model's parameters from ``logs`` probing logs, one per grasp, each
    with the m motions: :func:`calibration_information`).  For calibration: ``params``, the kinds
    estimated (of :data:`contactjax.model_error.KINDS`); ``model_std`` (m, m, rad), their prior std
    (the criterion is A-optimal in prior-normalized coordinates with the prior included, so a
    direction that no motion informs costs every design the same); ``qvel_std`` (rad/s), the
    joint-velocity noise that whitens the residuals."""

    m: int = 6
    joint_speed: float = 0.2
    max_joint_speed: float = 0.0
    qpos_jitter: float = 0.05
    point_jitter_deg: float = 15.0
    criterion: str = "a"
    target: str = "contacts"
    logs: int = 8
    params: tuple = ("radius", "offset", "joint")
    model_std: tuple = (5e-4, 5e-4, 0.008726646259971648)
    qvel_std: float = 2e-3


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


# --- motions that calibrate the hand model ---------------------------------------------------------


def calibration_prior(hand, spec: DesignSpec):
    """(prior std (K,), estimated (K,) bool) of the hand model's parameters in
    :data:`contactjax.model_error.KINDS` order (n sizes, 3n offsets, k joint zeros), from the
    spec's ``model_std`` and ``params``; a ValueError naming the field otherwise."""
    params = tuple(spec.params)
    if not params or any(p not in KINDS for p in params):
        raise ValueError(f"params: expected some of {', '.join(KINDS)}, got {','.join(map(str, params))}")
    std = tuple(float(v) for v in spec.model_std)
    if len(std) != 3 or not all(np.isfinite(v) and v >= 0 for v in std):
        raise ValueError(f"model_std: expected three finite stds >= 0 (m, m, rad), got {spec.model_std}")
    for p, v in zip(KINDS, std):
        if p in params and not v > 0:
            raise ValueError(f"model_std: designing for {p} needs its prior std > 0")
    if not (np.isfinite(spec.qvel_std) and spec.qvel_std > 0):
        raise ValueError(f"qvel_std: expected a finite number > 0 rad/s, got {spec.qvel_std}")
    if int(spec.logs) < 1:
        raise ValueError(f"logs: expected at least one probing log, got {spec.logs}")
    n, k = hand.n, len(hand.offset_joints[1])
    counts = (n, 3 * n, k)
    prior = np.concatenate([np.full(c, v) for c, v in zip(counts, std)])
    free = np.concatenate([np.full(c, kind in params) for c, kind in zip(counts, KINDS)])
    return prior, free


class CalibrationGrasp(NamedTuple):
    """What calibration's criterion needs of one design grasp, none of it dependent on the motion
    (so the criterion and its gradient never run through MJX).

    At one configuration the probing residual of a sample is linear in its joint velocities, and
    the joint velocities are linear in the motion parameters x_k (6,) (before the budget's scale):
    each sample's Jacobians are D x_k and T x_k.

    g: the :class:`HandGrasp`.  A (nv, 6): joint velocities per unit x (the budget's scale aside).
    D (R, 2n, 6): d(whitened residual of one sample) / d(chart coordinates), per unit x.
    T (R, K, 6): the same per model parameter (KINDS order: sizes, centre offsets, joint zeros).
    """

    g: HandGrasp
    A: jax.Array
    D: jax.Array
    T: jax.Array


def calibration_grasp(hand, setup, g: HandGrasp, qvel_std) -> CalibrationGrasp:
    """:class:`CalibrationGrasp` of one design grasp (traced; vmap it over grasps).

    The residual is calibration's (:func:`contactjax.calibration.probing_residual`: each sample's
    rolling-with-twist residual of eq. 7, w eliminated by generalized least squares, whitened by
    ``qvel_std`` rad/s on every joint velocity), under the tips perturbed by theta
    (:func:`contactjax.model_error.perturb_tips`) and the joints' zeros moved by theta's offsets:
    the tips' poses and twist Jacobians at q + offsets, by MJX."""
    from .calibration import probing_residual, probing_whitening
    from .model_error import perturb_tips

    n = hand.n
    _, adr = hand.offset_joints
    adr = jnp.asarray(adr)
    k = adr.shape[0]
    K = 4 * n + k
    dtype = g.poses.dtype
    poses, J = tip_jacobians(hand, g.q)
    e = jnp.eye(6, dtype=dtype)

    def qvel_of(x):  # (6,) -> (nv,): linear (the contacts roll with the object)
        return traced_qvel(hand, setup, g.q, g.s_true, motion_twists(x[None], g.centre, g.ell), kin=(poses, J))[0][0]

    A = jax.vmap(qvel_of, out_axes=-1)(e)  # (nv, 6)

    def kin_at(dq):  # the tips at the joints' zeros moved by dq (k,)
        return tip_jacobians(hand, g.q.at[adr].add(dq))

    dP, dJ = jax.jacfwd(kin_at)(jnp.zeros((k,), dtype))  # (n, 4, 4, k), (n, 6, nv, k)
    anchors = tuple(t.anchor_from_point(g.s_true[i]) for i, t in enumerate(g.tips))
    S = qvel_std**2 * jnp.einsum("niv,njv->nij", J, J)
    V0 = jnp.einsum("niv,v->ni", J, A[:, 0] + A[:, 4])
    # the whitening holds the residual's covariance at the contacts (the twists enter e linearly:
    # it does not depend on the motion)
    ell, Linv = jax.lax.stop_gradient(probing_whitening(g.tips, poses[None], V0[None], S[None], anchors, 0.0))

    def r(delta, th, x):  # one sample's whitened residual (R,) at chart coordinates delta, model theta
        P = poses + jnp.einsum("nabj,j->nab", dP, th[4 * n :])
        Jt = J + jnp.einsum("nivj,j->niv", dJ, th[4 * n :])
        V = jnp.einsum("niv,v->ni", Jt, A @ x)
        return probing_residual(perturb_tips(g.tips, th), P[None], V[None], ell, Linv, anchors, delta.reshape(n, 2))

    z, th0 = jnp.zeros((2 * n,), dtype), jnp.zeros((K,), dtype)
    D = jax.vmap(lambda x: jax.jacfwd(r, 0)(z, th0, x), out_axes=-1)(e)  # (R, 2n, 6)
    T = jax.vmap(lambda x: jax.jacfwd(r, 1)(z, th0, x), out_axes=-1)(e)  # (R, K, 6)
    return CalibrationGrasp(g, A, D, T)


def calibration_grasps(hand, setup, grasps: HandGrasp, spec: DesignSpec) -> CalibrationGrasp:
    """:class:`CalibrationGrasp` of a batch of design grasps (one jitted program, cached per hand)."""
    key = ("calibration_grasps", id(hand), id(setup))
    if key not in _FUNCS:
        _FUNCS[key] = (jax.jit(jax.vmap(lambda g, s: calibration_grasp(hand, setup, g, s), (0, None))), hand, setup)
    return _FUNCS[key][0](grasps, jnp.asarray(spec.qvel_std, grasps.poses.dtype))


def calibration_information(hand, setup, cg: CalibrationGrasp, x, spec: DesignSpec):
    """Fisher information F (K, K) of the hand model's parameters from one probing log at grasp
    ``cg`` with the motions x (m, 6) at the joint-speed budget, the log's contacts marginalized;
    and the joint velocities (m, nv).

    With J_d, J_t the stacked samples' Jacobians in the contacts' chart coordinates and in theta
    (whitened: unit noise), F = J_t^T J_t - J_t^T J_d (J_d^T J_d)^-1 J_d^T J_t: the Schur
    complement that :func:`contactjax.calibration.calibrate_probing` accumulates over its logs."""
    chain = jnp.asarray(setup.chain_dofs)
    qv = x @ cg.A.T  # (m, nv) before the budget
    ms = jnp.mean(qv[:, chain] ** 2)
    scale = spec.joint_speed / jnp.sqrt(jnp.where(ms > 0, ms, 1.0))
    Jd = scale * jnp.einsum("rai,mi->mra", cg.D, x).reshape(-1, cg.D.shape[1])
    Jt = scale * jnp.einsum("rai,mi->mra", cg.T, x).reshape(-1, cg.T.shape[1])
    N = Jd.T @ Jd
    N = N + (jnp.finfo(x.dtype).eps * jnp.trace(N) + jnp.finfo(x.dtype).tiny) * jnp.eye(N.shape[0], dtype=x.dtype)
    B = Jd.T @ Jt
    # the unrolled inverse under the criterion's vmap over grasps (no LAPACK under vmap: the CPU stall hazard)
    F = Jt.T @ Jt - B.T @ (small_spd_inverse(N, jnp.finfo(x.dtype).eps)[0] @ B)
    return 0.5 * (F + F.T), qv * scale


def calibration_criterion(hand, setup, grasps: CalibrationGrasp, x, spec: DesignSpec):
    """log trace of the estimated parameters' posterior covariance in prior-normalized
    coordinates, (I + diag(s) F diag(s))^-1 with F ``spec.logs`` times the mean information of one
    log over the design grasps and s the prior std (the linearised expected sum of squared
    normalized errors, eq. 9's Cramér-Rao bound with the prior); and the joint-speed penalty."""
    prior, free = calibration_prior(hand, spec)
    idx = np.flatnonzero(free)
    F, qvel = jax.vmap(lambda c: calibration_information(hand, setup, c, x, spec))(grasps)
    s = jnp.asarray(prior[idx], x.dtype)
    Fz = spec.logs * s[:, None] * jnp.mean(F, 0)[np.ix_(idx, idx)] * s[None, :]
    M = jnp.eye(idx.size, dtype=x.dtype) + Fz
    c = jnp.log(jnp.trace(jnp.linalg.inv(M)))
    pen = 0.0
    if spec.max_joint_speed > 0:
        pen = jnp.mean(jax.nn.relu(jnp.abs(qvel) / spec.max_joint_speed - 1.0) ** 2)
    return c, pen


def criterion(hand, setup, grasps: HandGrasp, x, spec: DesignSpec):
    """The design criterion (a scalar to minimise) averaged over a batch of grasps (leading axis
    of every ``grasps`` leaf), with the joint-speed bound's penalty.  For ``spec.target ==
    "calibration"`` the grasps are :class:`CalibrationGrasp` and the criterion
    :func:`calibration_criterion`'s."""
    if spec.target == "calibration":
        c, pen = calibration_criterion(hand, setup, grasps, x, spec)
        return c + 10.0 * pen
    if spec.target != "contacts":
        raise ValueError(f"target: {spec.target!r} (use 'contacts' or 'calibration')")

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

    if spec.target == "calibration":
        calibration_prior(hand, spec)  # the spec's errors now, not after the grasps' compilation
    elif spec.target != "contacts":
        raise ValueError(f"target: {spec.target!r} (use 'contacts' or 'calibration')")
    dtype = jnp.result_type(float)
    key = jax.random.PRNGKey(seed)
    kg, kx = jax.random.split(key)
    G = design_grasps(hand, setup, s0, spec, kg, grasps)
    if spec.target == "calibration":  # what the criterion needs of each grasp, once (MJX-free after)
        G = calibration_grasps(hand, setup, G, spec)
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


def choose_calibration_grasps(
    hand, setup, s0, spec: DesignSpec, x, *, pool=128, rounds=2, max_iter=200, lr=0.05, seed=0, progress=None
):
    """The probing logs' grasps, chosen with the motion: ``spec.logs`` of ``pool`` candidates about
    the keyframe, for calibration (``spec.target == "calibration"``).

    Alternates ``rounds`` times: a greedy choice of the grasps (each step adds the candidate that
    lowers :func:`calibration_criterion` of the chosen set the most, their informations summed,
    at the current motion), then Adam on the motion for the chosen set (from the current one).

    Args:
      x: (m, 6) the starting motion (e.g. :func:`design`'s ``x``).  pool: candidate grasps.
    Returns:
      dict: ``grasps`` the chosen :class:`HandGrasp` (leading axis ``spec.logs``; ``tips`` dropped),
      ``index`` (logs,) into the pool, ``x`` (m, 6) the motion for them (unit RMS), ``criterion``
      (rounds,) after each round, ``criterion_pool`` the pool's mean criterion at the start motion.
    """
    import optax

    if spec.target != "calibration":
        raise ValueError(f"target: choosing grasps is for target='calibration', got {spec.target!r}")
    prior, free = calibration_prior(hand, spec)
    L = int(spec.logs)
    if int(pool) < L:
        raise ValueError(f"pool: expected at least spec.logs = {L} candidate grasps, got {pool}")
    dtype = jnp.result_type(float)
    G = design_grasps(hand, setup, s0, spec, jax.random.PRNGKey(seed + 31), int(pool))
    CG = calibration_grasps(hand, setup, G, spec)
    info = jax.jit(jax.vmap(lambda c, x: calibration_information(hand, setup, c, x, spec)[0], (0, None)))
    f, vg = criterion_functions(hand, setup, spec)
    idx_free = np.flatnonzero(free)
    sf = prior[idx_free]
    x = _unit(jnp.asarray(x, dtype))
    c_pool = float(f(x, CG))

    def trace_of(Fsum):  # the criterion of a set whose informations sum to Fsum (no penalty)
        M = np.eye(idx_free.size) + sf[:, None] * Fsum[np.ix_(idx_free, idx_free)] * sf[None, :]
        return float(np.trace(np.linalg.inv(M)))

    opt = optax.adam(lr)
    hist, chosen = [], []
    for r in range(int(rounds)):
        F = np.asarray(info(CG, x))  # (pool, K, K) at the current motion
        chosen, acc = [], np.zeros_like(F[0])
        for _ in range(L):
            rest = [i for i in range(F.shape[0]) if i not in chosen]
            best = min(rest, key=lambda i: trace_of(acc + F[i]))
            chosen.append(best)
            acc = acc + F[best]
        sub = jax.tree_util.tree_map(lambda a: a[np.asarray(chosen)], CG)  # logs x mean = the chosen sum
        st = opt.init(x)
        for i in range(int(max_iter)):
            _, gr = vg(x, sub)
            upd, st = opt.update(gr, st, x)
            x = _unit(optax.apply_updates(x, upd))
            if progress is not None:
                progress(r * max_iter + i + 1, rounds * max_iter)
        hist.append(float(f(x, sub)))
    grasps = jax.tree_util.tree_map(lambda a: a[np.asarray(chosen)], G._replace(tips=()))
    return dict(
        grasps=grasps, index=np.asarray(chosen), x=np.asarray(x), criterion=np.asarray(hist), criterion_pool=c_pool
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


def _cdf_panel(ax, errs: dict, unit: str, what: str, ylabel: str):
    """Empirical CDFs of each arm's errors (log x axis), the medians in the legend."""
    colours = {"designed": "C0", "random": "C3", "random_translation": "C1"}
    for name, e in errs.items():
        e = np.sort(np.ravel(e))
        ax.plot(e, np.linspace(0, 1, e.size), color=colours[name], label=f"{name}: median {np.median(e):.3f}{unit}")
    ax.set_xscale("log")
    ax.set_xlabel(f"{what}\n(held-out, same noise and budget)")
    ax.set_ylabel(ylabel)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)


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
    axes[0].set_ylabel(
        ("log trace(posterior cov / prior)" if str(out.get("target", "contacts")) == "calibration" else
         "mean log trace(I^-1)") + "\n(random motions: dotted)"
    )  # fmt: skip
    axes[0].legend(fontsize=8)
    x = np.asarray(out["motion"])
    im = axes[1].imshow(x.T, cmap="RdBu_r", vmin=-np.abs(x).max(), vmax=np.abs(x).max(), aspect="auto")
    axes[1].set_yticks(range(6), ["v_x/l", "v_y/l", "v_z/l", "w_x", "w_y", "w_z"])
    axes[1].set_xlabel("motion k")
    axes[1].set_title("designed motion (unit RMS; scaled to the budget per grasp)", fontsize=9)
    fig.colorbar(im, ax=axes[1])
    if has_eval and "eval_prior" in out:  # calibration: each estimated parameter's error over its prior std
        free, prior = np.asarray(out["eval_free"]), np.asarray(out["eval_prior"])
        errs = {a: (np.asarray(out[f"eval_err_{a}"]) / prior)[:, free] for a in ("designed", "random")}
        _cdf_panel(axes[2], errs, "", "|calibrated - true parameter| / prior std", "fraction of parameters")
    elif has_eval:
        arms = ("designed", "random", "random_translation")
        errs = {a: np.asarray(out[f"eval_err_{a}"]) * 1e3 for a in arms if f"eval_err_{a}" in out}
        _cdf_panel(axes[2], errs, " mm", "contact-point error [mm]", "fraction of contacts")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def evaluate_calibration(
    hand,
    setup,
    s0,
    spec: DesignSpec,
    x,
    *,
    trials=8,
    grasps=None,
    qpos_noise=0.0,
    qvel_noise=None,
    seed=1,
    max_iter=40,
    progress=None,
):
    """Monte-Carlo check of a motion designed for calibration against random motions of the same
    budget: self-calibration from probing logs (:func:`contactjax.calibration.calibrate_probing`).

    Each trial draws a true hand (every estimated parameter from its prior, ``spec.model_std``),
    ``spec.logs`` held-out grasps about the keyframe (drawn like the design grasps; their contacts
    on the true tips) and one probing log per grasp made by the true hand: the designed motion
    ``x`` at every grasp, or a fresh random motion per grasp, both at the joint-speed budget, with
    the same encoder noise draws (``qpos_noise`` rad on the chain joints, ``qvel_noise`` rad/s,
    default ``spec.qvel_std``).  The calibration is given the nominal hand, the logged angles
    (true angle - offset), the stated noise, and each log's start at the nominal tips' points
    nearest the true contacts (the same for both arms: the check is of the information, not of
    the global search).  ``grasps``: the designed arm's ``spec.logs`` grasps (a batched
    :class:`HandGrasp`, e.g. :func:`choose_calibration_grasps`'); default, the random arm's.

    Returns dict: per arm (``designed``, ``random``) ``err_<arm>`` (trials, K) |estimate - truth|
    (m, m, rad), ``std_<arm>`` (trials, K) the reported std, ``estimated_<arm>`` (trials, K) bool
    (asked for and identified), ``status_<arm>`` (trials,); and ``prior`` (K,), ``free`` (K,),
    ``theta`` (trials, K) the planted errors.
    """
    from .calibration import calibrate_probing
    from .logs import START_QVEL_STD
    from .model_error import perturb_tips
    from .smoother import twist_covariance

    dtype = jnp.result_type(float)
    n, L = hand.n, spec.logs
    _, adr = hand.offset_joints
    prior, free = calibration_prior(hand, spec)
    K = prior.size
    qvel_noise = spec.qvel_std if qvel_noise is None else float(qvel_noise)
    xd = jnp.asarray(x, dtype)
    kinematics = hand.kinematics()
    joints_on = "joint" in spec.params and len(adr) > 0
    m_par = K if joints_on else 4 * n
    chosen = None
    if grasps is not None:
        chosen = jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype), grasps._replace(tips=()))
        if chosen.q.shape != (L, hand.nq):
            raise ValueError(f"grasps: expected spec.logs = {L} grasps of q ({hand.nq},), got {chosen.q.shape}")

    @jax.jit
    def logs(key, theta, chosen):
        """Logged qpos (2, L, m, nq), qvel (2, L, m, nv) and starts (2, L, n, 2) of both arms."""
        true_tips = perturb_tips(cast_surfaces(hand.surfaces, dtype), theta[: 4 * n])

        def one(k, gc):
            ks = jax.random.split(k, 4)
            gr = hand_grasp(
                hand, setup, s0, ks[0], jnp.asarray(spec.qpos_jitter, dtype), jnp.asarray(spec.point_jitter_deg, dtype)
            )
            gd = (
                gr
                if gc is None
                else gr._replace(q=gc.q, s_true=gc.s_true, poses=gc.poses, centre=gc.centre, ell=gc.ell)
            )
            xr = random_motions(ks[1], spec.m, dtype)

            def arm(g, xm):  # the true hand executes the motion; the encoders log it (same noise draws)
                s_true = map_tips(lambda t, s: t.project(s), true_tips, g.s_true)  # on the true tips
                gt = g._replace(s_true=s_true, tips=true_tips)
                start = map_tips(lambda t, s: t.to_u(t.project(s)), g.tips, s_true)
                qvel, _ = _budget_qvel(hand, setup, gt, xm, spec.joint_speed)
                kq, kv = jax.random.split(ks[2])
                q = jnp.broadcast_to(g.q, (spec.m, hand.nq)).at[:, jnp.asarray(adr)].add(-theta[4 * n :])
                dq = qpos_noise * jax.random.normal(kq, (spec.m, len(setup.chain_qpos)), dtype)
                q = q.at[:, jnp.asarray(setup.chain_qpos)].add(dq)
                return q, qvel + qvel_noise * jax.random.normal(kv, qvel.shape, dtype), start

            return tuple(jnp.stack(a) for a in zip(arm(gd, xd), arm(gr, xr)))

        Q, W, U = jax.vmap(one)(jax.random.split(key, L), chosen)
        return jnp.swapaxes(Q, 0, 1), jnp.swapaxes(W, 0, 1), jnp.swapaxes(U, 0, 1)

    @jax.jit
    def measured(Q, W):  # (L, m, ...) -> the logs' poses, twists and twist covariances
        P, V = jax.vmap(kinematics)(Q, W)
        tc = jax.vmap(lambda q: twist_covariance(hand, q, max(qvel_noise, 1e-6)))(Q)
        return P, V, tc

    levels = [max(qvel_noise, 1e-6)] if qvel_noise >= START_QVEL_STD else [START_QVEL_STD, max(qvel_noise, 1e-6)]
    rng = np.random.default_rng(seed)
    arms = ("designed", "random")
    out = {f"{k}_{a}": [] for k in ("err", "std", "estimated", "status") for a in arms}
    out["theta"] = []
    for t in range(trials):
        theta = np.where(free, prior * rng.normal(size=K), 0.0)
        out["theta"].append(theta)
        Q, W, U = logs(jax.random.PRNGKey(seed * 7919 + t), jnp.asarray(theta, dtype), chosen)
        for a, name in enumerate(arms):
            P, V, tc = measured(Q[a], W[a])
            u0, th0 = U[a], None
            for level in levels:
                cal = calibrate_probing(
                    hand.surfaces,
                    P,
                    V,
                    init=u0,
                    prior_std=prior[:m_par],
                    free=free[:m_par],
                    twist_cov=tc * (level / max(qvel_noise, 1e-6)) ** 2,
                    joints=(kinematics, Q[a], W[a], adr) if joints_on else None,
                    theta0=th0,
                    max_iter=max_iter,
                )
                u0, th0 = cal.logs.u, cal.theta
            th = np.zeros(K)
            th[:m_par] = np.asarray(cal.theta)
            sd = prior.copy()
            sd[:m_par] = np.asarray(cal.std)
            est = np.zeros(K, bool)
            est[:m_par] = np.asarray(cal.estimated)
            out[f"err_{name}"].append(np.abs(th - theta))
            out[f"std_{name}"].append(sd)
            out[f"estimated_{name}"].append(est)
            out[f"status_{name}"].append(int(cal.status))
        if progress is not None:
            progress(t + 1, trials)
    res = {k: np.asarray(v) for k, v in out.items()}
    res.update(prior=prior, free=free)
    return res
