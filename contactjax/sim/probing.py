"""Exact test motions at one grasp configuration, through MuJoCo C (the identification oracle).

The paper identifies the contacts from m test motions at one configuration (eq. 9: u constant).
:func:`probing_log` makes such a joint log for a hand model: the hand holds still at ``qpos``
while the object is moved with m random twists; every fingertip keeps its contact (rolling with
twist, rolling or sliding) at a given point of its tip, and the joint velocities that do so are
solved from MuJoCo C's Jacobians (``mj_jac``) - independent of the MJX path of
:mod:`contactjax.hands`, so the identification of such a log is an end-to-end test of both.

For finger i with own (not shared) independent dofs a and contact-motion basis G_i (the columns of
J_c,i of eq. 3 selected by the contact model's free set), the log satisfies

    J_i E (qdot_shared + a) = V_o - G_i w_i          (eq. 3 with V_f,i = J_i qdot)

for free w_i.  Shared dofs (a wrist) get a random common motion.  Where the fingers cannot
follow an arbitrary object twist (fewer dofs than constraints), V_o is drawn from the twists
they can follow (the intersection of the fingers' feasible sets).
"""

from __future__ import annotations

import numpy as np

from ..contact import get_model
from ..spatial import adjoint, hat, safe_norm

__all__ = [
    "ProbeSetup",
    "coupled_qpos_traced",
    "finger_dofs",
    "grasp_contacts",
    "planted_probing_logs",
    "tip_point_toward",
    "probing_log",
    "tip_contact_frames",
    "tip_jacobians",
    "traced_qvel",
    "twist_jacobian",
]


def twist_jacobian(model, data, point, body):
    """(6, nv) map qdot -> [v; w] (world origin convention) of ``body``, from mj_jac at ``point``."""
    import mujoco

    jacp = np.zeros((3, model.nv))
    jacr = np.zeros((3, model.nv))
    mujoco.mj_jac(model, data, jacp, jacr, np.asarray(point, float), int(body))
    p = np.asarray(point, float)
    # v_origin = v_p + p x w, in NumPy: this runs in Python loops over MuJoCo C (a jnp op here
    # would be one JAX dispatch per call, slower than the C call itself)
    return np.vstack([jacp + np.cross(p, jacr.T).T, jacr])


def tip_contact_frames(hand, data, points_local, project=True):
    """World contact frames (n, 4, 4) at tip-local points (geom frames), and (n, 3) local normals.
    With ``project=False`` the frames sit at the given points themselves (e.g. points that MuJoCo C
    found on a mesh's hull); their orientation is the surface's frame at the nearest surface point."""
    import jax.numpy as jnp

    frames, normals = [], []
    for i, (g, surf) in enumerate(zip(hand.tip_geoms, hand.surfaces)):
        s = jnp.asarray(points_local[i], float)
        p = surf.project(s)
        anchor = surf.anchor_from_point(p)
        pc, F = surf.chart_frame(anchor, jnp.zeros((2,), p.dtype))
        if not project:
            pc = s
        Tf = np.eye(4)
        Tf[:3, :3] = data.geom_xmat[g].reshape(3, 3)
        Tf[:3, 3] = data.geom_xpos[g]
        Tc = np.eye(4)
        Tc[:3, :3] = np.asarray(F)
        Tc[:3, 3] = np.asarray(pc)
        frames.append(Tf @ Tc)
        normals.append(np.asarray(F[:, 2]))
    return np.stack(frames), np.stack(normals)


def _null(A, tol=1e-10):
    """Orthonormal basis (columns) of the null space of A."""
    if A.shape[0] == 0:
        return np.eye(A.shape[1])
    U, S, Vt = np.linalg.svd(A)
    rank = int(np.sum(S > tol * max(1.0, S[0] if S.size else 1.0)))
    return Vt[rank:].T


def probing_log(
    hand,
    qpos,
    points_local,
    m,
    *,
    contact="rolling-twist",
    seed=0,
    omega=0.5,
    speed=0.02,
    shared_scale=1.0,
    qpos_noise=0.0,
    qvel_noise=0.0,
    project=True,
):
    """m exact test motions of the object at the hand configuration ``qpos``.

    Args:
      hand: :class:`contactjax.hands.Hand`.
      qpos: (nq,) configuration (coupled joints are set from their drivers).
      points_local: (n, 3) contact points in each tip geom's frame (projected onto the tip's engine
        surface unless ``project`` is False: then used as given, e.g. MuJoCo C's points on a mesh's
        hull; the truth reported is then those points).
      m: number of samples.
      contact: contact model the fingers keep (name or free set, as in ``identify``).
      seed: NumPy seed.  omega: rad/s of the object's angular velocity.  speed: m/s of the
        velocity of the grasp centre.  shared_scale: rad/s of the shared dofs' common motion
        (0: a fixed wrist).
      qpos_noise, qvel_noise: std of Gaussian noise added to the logged qpos (rad or m) and qvel
        (rad/s or m/s); the ground truth is that of the noise-free motion.
    Returns:
      dict with ``qpos`` (m, nq), ``qvel`` (m, nv), ``time`` (m,), ``true_point`` (n, 3) world,
      ``true_point_local`` (n, 3), ``true_normal`` (n, 3) world, ``true_normal_local`` (n, 3),
      ``true_u`` (n, 2), ``object_twist`` (m, 6), and ``max_constraint_error`` (the largest
      |J_i qdot - V_o + G_i w_i| over samples and fingers, m/s; ~1e-15 when exact).
    """
    import jax.numpy as jnp
    import mujoco

    model = get_model(contact)
    mj = hand.model
    rng = np.random.default_rng(seed)
    q = hand.coupled_qpos(qpos)
    d = mujoco.MjData(mj)
    d.qpos[:] = q
    mujoco.mj_kinematics(mj, d)
    mujoco.mj_comPos(mj, d)
    Tc, normals_local = tip_contact_frames(hand, d, np.asarray(points_local, float), project)
    n = hand.n
    E, free = hand.coupling_matrix(q)  # qvel = E @ qvel[free]
    free_set = {int(f): k for k, f in enumerate(free)}
    owner = {}
    for i, dofs in enumerate(hand.tip_dofs):
        for j in dofs:
            owner.setdefault(j, set()).add(i)
    shared = [j for j in free if len(owner.get(int(j), ())) > 1]
    own = [[j for j in free if owner.get(int(j), set()) == {i}] for i in range(n)]

    J, G = [], []
    for i in range(n):
        J.append(twist_jacobian(mj, d, Tc[i, :3, 3], hand.tip_bodies[i]) @ E)  # (6, k_free)
        G.append(np.asarray(adjoint(jnp.asarray(Tc[i])))[:, list(model.free)])
    # feasible object twists: for each finger, the left null space of [J_own, G] constrains V_o
    rows = []
    for i in range(n):
        A = np.hstack([J[i][:, [free_set[int(j)] for j in own[i]]], G[i]])
        N = _null(A.T)  # (6, r): N^T A = 0
        rows.append(N.T)
    C = np.vstack(rows) if rows else np.zeros((0, 6))
    center = Tc[:, :3, 3].mean(0)
    qvel, Vos, worst = [], [], 0.0
    for _k in range(m):
        a_sh = np.zeros(len(free))
        for j in shared:
            a_sh[free_set[int(j)]] = shared_scale * rng.normal()
        Vsh = [J[i] @ a_sh for i in range(n)]  # each finger's twist from the shared motion
        # V_o with C (V_o - Vsh_i) = 0 for each finger's rows: C V_o = stacked (N_i^T Vsh_i)
        rhs = np.concatenate([rows[i] @ Vsh[i] for i in range(n)]) if C.shape[0] else np.zeros(0)
        w = omega * rng.normal(size=3)
        vc = speed * rng.normal(size=3)
        V_des = np.concatenate([vc + np.cross(center, w), w])  # velocity of the centre is vc
        if C.shape[0]:
            Vp = np.linalg.lstsq(C, rhs, rcond=None)[0]
            Z = _null(C)
            Vo = Vp + Z @ (Z.T @ (V_des - Vp))
        else:
            Vo = V_des
        a = a_sh.copy()
        for i in range(n):
            cols = [free_set[int(j)] for j in own[i]]
            A = np.hstack([J[i][:, cols], G[i]])
            # a random solution where the finger is redundant (least squares + null motion)
            x = np.linalg.lstsq(A, Vo - Vsh[i], rcond=None)[0]
            Zi = _null(A)
            if Zi.shape[1]:
                x = x + Zi @ (0.1 * omega * rng.normal(size=Zi.shape[1]))
            a[cols] = x[: len(cols)]
        qd = E @ a
        for i in range(n):
            Vf = twist_jacobian(mj, d, Tc[i, :3, 3], hand.tip_bodies[i]) @ qd
            rel = Vo - Vf
            wfit = np.linalg.lstsq(G[i], rel, rcond=None)[0]
            worst = max(worst, float(np.max(np.abs(G[i] @ wfit - rel))))
        qvel.append(qd)
        Vos.append(Vo)
    qvel = np.stack(qvel)
    qpos_log = np.repeat(q[None], m, 0)
    if qpos_noise:
        qpos_log = qpos_log + qpos_noise * rng.normal(size=qpos_log.shape)
    if qvel_noise:
        qvel = qvel + qvel_noise * rng.normal(size=qvel.shape)
    s_local = np.stack(
        [
            np.asarray(surf.project(jnp.asarray(points_local[i], float))) if project else np.asarray(points_local[i])
            for i, surf in enumerate(hand.surfaces)
        ]
    )
    u = np.stack([np.asarray(surf.to_u(jnp.asarray(s_local[i]))) for i, surf in enumerate(hand.surfaces)])
    return dict(
        qpos=qpos_log,
        qvel=qvel,
        time=np.arange(m) * 0.025,
        true_point=Tc[:, :3, 3].copy(),
        true_point_local=s_local,
        true_normal=Tc[:, :3, 2].copy(),
        true_normal_local=normals_local,
        true_u=u,
        object_twist=np.stack(Vos),
        max_constraint_error=worst,
    )


def grasp_contacts(hand, qpos, object_geom="object"):
    """Contact points (n, 3) in each tip geom's frame where the tips touch ``object_geom`` at
    ``qpos`` (the nearest points of ``mj_geomDistance``), and the distances (n,)."""
    import mujoco

    mj = hand.model
    d = mujoco.MjData(mj)
    d.qpos[:] = qpos
    mujoco.mj_kinematics(mj, d)
    obj = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_GEOM, object_geom)
    if obj < 0:
        raise ValueError(f"object_geom: no geom named {object_geom!r}")
    pts, dist = [], []
    for g in hand.tip_geoms:
        ft = np.zeros(6)
        dist.append(mujoco.mj_geomDistance(mj, d, int(g), obj, 1.0, ft))
        R = d.geom_xmat[g].reshape(3, 3)
        pts.append(R.T @ (ft[:3] - d.geom_xpos[g]))
    return np.stack(pts), np.asarray(dist)


def tip_point_toward(hand, qpos, tip: int, direction, object_geom="object", distance=0.05):
    """MuJoCo C's nearest point of fingertip ``tip`` (index into ``hand.tip_geoms``) to the object
    geom, with the object's free body moved to ``distance`` (m) along ``direction`` (3,) (tip geom
    frame) from the tip's origin: (3,) in the tip geom's frame (``mj_geomDistance``).  For a mesh tip
    this is a point on MuJoCo's hull found without the engine's surface code (the tests' oracle).
    ValueError naming ``object_geom`` if there is no such geom on a free body."""
    import mujoco

    mj = hand.model
    obj = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_GEOM, object_geom)
    body = int(mj.geom_bodyid[obj]) if obj >= 0 else -1
    if (
        body < 0
        or mj.body_jntnum[body] != 1
        or int(mj.jnt_type[mj.body_jntadr[body]]) != int(mujoco.mjtJoint.mjJNT_FREE)
    ):
        raise ValueError(f"object_geom: no geom named {object_geom!r} on a free body")
    adr = int(mj.jnt_qposadr[mj.body_jntadr[body]])
    g = int(hand.tip_geoms[tip])
    d = mujoco.MjData(mj)
    d.qpos[:] = qpos
    mujoco.mj_kinematics(mj, d)
    R, x = d.geom_xmat[g].reshape(3, 3).copy(), d.geom_xpos[g].copy()
    d.qpos[adr : adr + 3] = x + R @ (distance * np.asarray(direction, float) / np.linalg.norm(direction))
    mujoco.mj_kinematics(mj, d)
    ft = np.zeros(6)
    mujoco.mj_geomDistance(mj, d, g, obj, 1.0, ft)
    return R.T @ (ft[:3] - x)


# ------------------------------------------------------------------------------------------------
# Traced probing (JAX): the same test motions, differentiable and vmappable, for studies and the
# design of probing motions.  Restricted to rolling with twist (the fingers of a hand with >= 3
# own dofs can follow any object twist: 3 equations per finger) and linear joint couplings.


def finger_dofs(hand, qpos, what="MODEL"):
    """The coupling velocity map and each finger's own independent dofs (NumPy, static).

    Returns (E (nv, k), free (k,), own): qvel = E @ qvel[free] (constant: linear couplings only,
    else ValueError prefixed by ``what``); own[i] = the columns of E that only finger i moves
    (shared dofs, e.g. a wrist, belong to no finger)."""
    for c in hand.couplings:
        if any(abs(x) > 0 for x in c.coef[2:]):
            raise ValueError(f"{what}: coupling {c.name!r} is non-linear; only linear joint couplings are supported")
    E, free = hand.coupling_matrix(qpos)
    owner = {}
    for i, dofs in enumerate(hand.tip_dofs):
        for j in dofs:
            owner.setdefault(j, set()).add(i)
    own = tuple(tuple(k for k, f in enumerate(free) if owner.get(int(f), set()) == {i}) for i in range(hand.n))
    return E, free, own


class ProbeSetup:
    """Static data of a hand for :func:`traced_qvel` (NumPy; built once per hand).

    q (nq,) the configuration (couplings applied).  E (nv, k), free (k,), own: from
    :func:`finger_dofs`.  chain_dofs (p,) dof indices of the hinge/slide joints of the tip chains
    and chain_qpos (p,) their qpos indices (encoder noise goes there).  free_qpos qpos indices of
    the independent chain dofs (configuration jitter).
    """

    def __init__(self, hand, qpos):
        mj = hand.model
        q = hand.coupled_qpos(qpos)
        E, free, own = finger_dofs(hand, q)
        for i, cols in enumerate(own):
            if len(cols) < 3:
                raise ValueError(
                    f"tips: finger {hand.tip_names[i]!r} has {len(cols)} own dofs; following an object twist with "
                    f"rolling contact needs >= 3"
                )
        dof_qpos = np.asarray([mj.jnt_qposadr[mj.dof_jntid[d]] for d in range(mj.nv)])
        chain = sorted({int(d) for dofs in hand.tip_dofs for d in dofs if int(mj.jnt_type[mj.dof_jntid[d]]) in (2, 3)})
        self.q = q
        self.E = E
        self.free = free
        self.own = own
        self.chain_dofs = np.asarray(chain, int)
        self.chain_qpos = dof_qpos[chain]
        self.free_qpos = np.asarray([dof_qpos[f] for f in free if int(f) in chain], int)


def tip_jacobians(hand, q):
    """Tip poses (n, 4, 4) at q (nq,) and their twist Jacobians J (n, 6, nv), V_f,i = J_i qdot
    (eq. 3's J_f(theta); MJX, world-origin convention)."""
    import jax
    import jax.numpy as jnp

    zeros = jnp.zeros((hand.nv,), q.dtype)
    poses, _ = hand.tip_kinematics(q, zeros)
    J = jax.jacfwd(lambda qd: hand.tip_kinematics(q, qd)[1])(zeros)
    return poses, J


def coupled_qpos_traced(hand, q):
    """:meth:`Hand.coupled_qpos` for a traced q (nq,)."""

    for _ in range(len(hand.couplings) + 1):
        for c in hand.couplings:
            x = q[c.ind_qpos] - c.ref[1]
            q = q.at[c.dep_qpos].set(c.ref[0] + sum(c.coef[k] * x**k for k in range(5)))
    return q


def traced_qvel(hand, setup, q, s_local, Vo, kin=None):
    """Joint velocities that move every tip with the object, keeping rolling-with-twist contact.

    Each finger's contact material point (tip-local ``s_local[i]``) moves like the object point
    it touches: J_p,i(q) E_i a_i = v_o + w_o x p_i (3 equations, eq. 3 with the angular
    components free); a_i is the minimum-norm solution (exact for >= 3 own dofs at a regular
    configuration).  Shared dofs are held still.

    Args:
      hand: :class:`contactjax.hands.Hand`.  setup: :class:`ProbeSetup`.
      q: (nq,) configuration (couplings satisfied).  s_local: (n, 3) tip-local contact points.
      Vo: (m, 6) object twists [v; w] (world origin convention).
      kin: optional ``tip_jacobians(hand, q)`` already computed by the caller.
    Returns:
      qvel (m, nv), poses (n, 4, 4) of the tips at q, and err (m,): the largest contact-point
      velocity mismatch |J_p,i qdot - v_o(p_i)| (m/s), ~1e-16 where the fingers can follow.
    """
    import jax
    import jax.numpy as jnp

    from ..linalg import spd_solve

    dtype = Vo.dtype
    poses, J = tip_jacobians(hand, q) if kin is None else kin
    E = jnp.asarray(setup.E, dtype)
    a = jnp.zeros((Vo.shape[0], E.shape[1]), dtype)
    rows = []
    for i, cols in enumerate(setup.own):
        p = poses[i, :3, :3] @ s_local[i] + poses[i, :3, 3]
        Jp = J[i, :3] - hat(p) @ J[i, 3:]  # (3, nv): velocity of the tip point p per qdot
        b = Vo[:, :3] - jnp.cross(p, Vo[:, 3:])  # (m, 3): v_o + w_o x p
        rows.append((Jp, b))
        A = Jp @ E[:, list(cols)]  # (3, k_i)
        y, _ = jax.vmap(lambda bk, G=A @ A.T: spd_solve(G, bk, 1e-12))(b)
        a = a.at[:, list(cols)].set(y @ A)
    qvel = a @ E.T
    err = jnp.max(jnp.stack([safe_norm(qvel @ Jp.T - b) for Jp, b in rows]), 0)
    return qvel, poses, err


def planted_probing_logs(
    hand,
    theta,
    count,
    m,
    *,
    seed=0,
    qpos_jitter=0.05,
    point_jitter_deg=40.0,
    qpos_noise=0.0,
    qvel_noise=0.0,
    omega=0.5,
    speed=0.02,
):
    """Probing logs made by the true hand of a model that is off by ``theta``: the truth of a
    self-calibration study (:func:`contactjax.calibration.calibrate_probing`).

    The true tips are the model's perturbed by theta (:func:`contactjax.model_error.perturb_tips`:
    n sizes, 3n centre offsets), the true joint angles the logged ones plus theta's joint offsets
    (:attr:`contactjax.hands.Hand.offset_joints`).  Each of ``count`` grasps jitters the keyframe's
    independent chain joints by ``qpos_jitter`` (rad, Gaussian) and moves every contact of the
    keyframe (:func:`grasp_contacts`) up to ``point_jitter_deg`` over its true tip; then ``m``
    exact test motions (:func:`probing_log`, NumPy seed ``seed + i``) and encoder noise on the
    logged angles and velocities.

    Args:
      hand: the model (:class:`contactjax.hands.Hand`, keyframe 0 a grasp).  theta: (4n + k,) in
        :data:`contactjax.model_error.KINDS` order (m, m, rad).
    Returns:
      list of ``count`` dicts: ``qpos`` (m, nq) the logged angles, ``qvel`` (m, nv), ``time``,
      ``true_point_local`` (n, 3) on the true tips, ``true_point`` (n, 3) world, ``true_u``.
    """
    import dataclasses

    import jax
    import jax.numpy as jnp

    from ..model_error import perturb_tips
    from .grasps import tilted_point

    n = hand.n
    _, adr = hand.offset_joints
    theta = np.asarray(theta, float)
    if theta.shape != (4 * n + len(adr),):
        raise ValueError(f"theta: expected {4 * n + len(adr)} parameters, got shape {theta.shape}")
    true_tips = perturb_tips(hand.surfaces, jnp.asarray(theta[: 4 * n]))
    truth = dataclasses.replace(hand, surfaces=true_tips, _mjx={})
    q_off = np.zeros(hand.nq)
    q_off[adr] = theta[4 * n :]
    q0 = hand.coupled_qpos(hand.model.key_qpos[0])
    s0, _ = grasp_contacts(hand, q0)
    setup = ProbeSetup(hand, q0)
    rng = np.random.default_rng(seed)
    out = []
    for i in range(count):
        q = q0.copy()
        q[setup.free_qpos] += qpos_jitter * rng.normal(size=len(setup.free_qpos))
        key = jax.random.PRNGKey(seed * 1000 + i)
        tilt = np.radians(point_jitter_deg) * np.sqrt(rng.uniform(size=n))
        keys = jax.random.split(key, n)
        pts = np.stack(
            [np.asarray(tilted_point(t, jnp.asarray(s0[j]), float(tilt[j]), keys[j])) for j, t in enumerate(true_tips)]
        )
        log = probing_log(
            truth, q, pts, m, seed=seed + i, omega=omega, speed=speed, qpos_noise=qpos_noise, qvel_noise=qvel_noise
        )
        log["qpos"] = log["qpos"] - q_off  # logged = true - offset
        log.pop("max_constraint_error")
        out.append(log)
    return out
