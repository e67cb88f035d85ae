"""Exact kinematic rolling-with-twist simulator: object moved along a prescribed twist, fingers
follow so that every contact rolls (and twists) without slipping.

State of one grasp: the scene's qpos (hand joints; the object's free-joint slots are written at
logging) and the object frame (R_o, p_o) = the object geom's world pose.  At every instant:

1. contact geometry by closest points (exact for convex tips and objects): a spherical tip
   against any object with ``closest`` (sphere, ellipsoid, capsule), any tip against a
   spherical object, or an ellipsoid tip against an ellipsoid object (common normal by Newton on
   the separating-axis gap, :func:`common_normal`);  gap g_i (positive = separated), tip outward normal n_i,
   contact point c_i;
2. finger velocities from the rolling-with-twist constraint (the material points of object and
   tip at c_i have equal velocity, eq. 3 with free angular components), plus a constraint
   stabilization toward zero gap:

       J_i E a  -  [hat(c_i); I] w_i  =  V_o + [n_i g_i / tau; 0]

   solved for the finger's own independent dofs a (least norm where the finger is redundant) and
   w_i (the relative angular velocity, free);  shared dofs (a wrist) stay still;
3. RK4 over (qpos, R_o, p_o) with the rotation re-orthonormalized after each step.

Because step 2 holds exactly at each logged state, every logged (qpos, qvel) satisfies the
rolling constraint at the logged contact points to rounding; contacts move on both surfaces as the
object rolls (Montana's contact kinematics are integrated implicitly through the geometry).

Motions: :class:`Motion` is a sum of windowed sinusoids of the object's twist (velocity of the
object centre and angular velocity, world); :func:`paper_motion` is the paper's section-5
scenario (four 7.5 s segments, one sine period of 1/7.5 Hz each, different amplitude and
direction), :func:`rich_motion` one whose twist components vary at different frequencies.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..geometry import Ellipsoid, Sphere
from ..linalg import spd_solve
from ..spatial import cross, hat, matvec, pose, safe_normalize, tangent_basis

__all__ = [
    "Motion",
    "paper_motion",
    "rich_motion",
    "random_motion",
    "RollingScene",
    "simulate",
    "support_point",
    "common_normal",
]


class Motion(NamedTuple):
    """Object twist V(t) = gain * sum_s [t0_s <= tau < t1_s] amp_s sin(2 pi freq_s (tau - t0_s) + phase_s)
    at tau = offset + scale * t (``reversed`` plays a motion backwards).

    amp: (S, 6) [velocity of the object centre (m/s); angular velocity (rad/s)], world.
    freq: (S,) Hz.  phase: (S, 6) rad.  t0, t1: (S,) s.  gain, scale, offset: () scalars.
    """

    amp: jax.Array
    freq: jax.Array
    phase: jax.Array
    t0: jax.Array
    t1: jax.Array
    gain: jax.Array = 1.0
    scale: jax.Array = 1.0
    offset: jax.Array = 0.0

    def __call__(self, t):
        tau = self.offset + self.scale * t
        on = (tau >= self.t0) & (tau < self.t1)
        arg = 2.0 * jnp.pi * self.freq[:, None] * (tau - self.t0[:, None]) + self.phase
        return self.gain * jnp.sum(jnp.where(on[:, None], self.amp * jnp.sin(arg), 0.0), 0)

    def reversed(self, duration):
        """The motion played backwards over [0, duration]: V'(t) = -V(duration - t)."""
        return self._replace(
            gain=-self.gain * jnp.ones(()),
            scale=-self.scale * jnp.ones(()),
            offset=self.offset + self.scale * duration * jnp.ones(()),
        )

    def canonical(self):
        """All fields as arrays (one pytree structure for jit caches)."""
        return Motion(*[jnp.asarray(x, float) for x in self])


def paper_motion(directions=None, amplitudes=(0.002, 0.003, 0.004, 0.0025), segment=7.5, omega_ratio=20.0, seed=0):
    """The paper's section-5 motion: 4 segments of ``segment`` s, each one period of a sine of
    frequency 1/segment along one fixed twist direction (unit 6-vectors ``directions``, default
    random with the angular part ``omega_ratio`` rad per metre of the linear part), amplitude
    ``amplitudes`` (m/s of the centre; angular scaled alike)."""
    rng = np.random.default_rng(seed)
    S = len(amplitudes)
    if directions is None:
        d = rng.normal(size=(S, 6))
        d[:, :3] /= np.linalg.norm(d[:, :3], axis=1, keepdims=True)
        d[:, 3:] /= np.linalg.norm(d[:, 3:], axis=1, keepdims=True)
        d[:, 3:] *= omega_ratio * rng.uniform(0.5, 1.0, size=(S, 1))
    else:
        d = np.asarray(directions, float)
    amp = np.asarray(amplitudes, float)[:, None] * d
    t0 = np.arange(S) * segment
    return Motion(
        jnp.asarray(amp), jnp.full((S,), 1.0 / segment), jnp.zeros((S, 6)), jnp.asarray(t0), jnp.asarray(t0 + segment)
    ).canonical()


def rich_motion(seconds, speed=0.01, omega=0.1, seed=0):
    """Every twist component a sine of its own frequency (0.2-1 Hz) and phase over the whole run:
    the probing motion that carries information about all contact parameters."""
    rng = np.random.default_rng(seed)
    freq = rng.uniform(0.2, 1.0, size=6)
    amp = np.diag(np.concatenate([np.full(3, speed), np.full(3, omega)]))
    phase = np.tile(rng.uniform(0, 2 * np.pi, size=(6, 1)), (1, 6))
    return Motion(
        jnp.asarray(amp),
        jnp.asarray(freq),
        jnp.asarray(phase),
        jnp.full((6,), -1.0),
        jnp.full((6,), float(seconds) + 1.0),
    ).canonical()


MOTIONS = ("rich", "paper")


def random_motion(key, kind: str, seconds: float, speed, omega):
    """A random probing motion, traced (vmap over ``key``; ``speed`` m/s and ``omega`` rad/s may be
    traced, ``kind`` and ``seconds`` are static).

    * ``"rich"``: :func:`rich_motion` with random frequencies (0.2-1 Hz) and phases: every twist
      component its own sine over the whole run, amplitudes ``speed`` (centre velocity) and
      ``omega`` (angular velocity).
    * ``"paper"``: :func:`paper_motion`'s shape: four segments of ``seconds / 4``, each one sine
      period along one random twist direction, linear part ``speed`` and angular part ``omega``
      times a random factor in [0.5, 1] per segment.
    """
    dtype = jnp.result_type(speed, omega, float)
    speed, omega = jnp.asarray(speed, dtype), jnp.asarray(omega, dtype)
    if kind == "rich":
        kf, kp = jax.random.split(key)
        freq = jax.random.uniform(kf, (6,), dtype, 0.2, 1.0)
        phase = jnp.tile(jax.random.uniform(kp, (6, 1), dtype, 0.0, 2 * jnp.pi), (1, 6))
        amp = jnp.diag(jnp.concatenate([jnp.full((3,), speed), jnp.full((3,), omega)]))
        t0, t1 = jnp.full((6,), -1.0, dtype), jnp.full((6,), float(seconds) + 1.0, dtype)
        return Motion(amp, freq, phase, t0, t1, *(jnp.asarray(x, dtype) for x in (1.0, 1.0, 0.0)))
    if kind != "paper":
        raise ValueError(f"kind: expected one of {', '.join(MOTIONS)}, got {kind!r}")
    S, seg = 4, float(seconds) / 4
    kd, ka, kw = jax.random.split(key, 3)
    d = jax.random.normal(kd, (S, 6), dtype)
    lin = d[:, :3] / jnp.linalg.norm(d[:, :3], axis=1, keepdims=True)
    ang = d[:, 3:] / jnp.linalg.norm(d[:, 3:], axis=1, keepdims=True)
    amp = jnp.concatenate(
        [
            speed * jax.random.uniform(ka, (S, 1), dtype, 0.5, 1.0) * lin,
            omega * jax.random.uniform(kw, (S, 1), dtype, 0.5, 1.0) * ang,
        ],
        1,
    )
    t0 = jnp.arange(S, dtype=dtype) * seg
    return Motion(
        amp,
        jnp.full((S,), 1.0 / seg, dtype),
        jnp.zeros((S, 6), dtype),
        t0,
        t0 + seg,
        *(jnp.asarray(x, dtype) for x in (1.0, 1.0, 0.0)),
    )


class RollingScene(NamedTuple):
    """Static description of a rolling simulation (built by :meth:`from_hand`)."""

    hand: object
    obj: object  # object surface in the object geom frame
    obj_geom: int
    obj_qpos: int  # first qpos slot of the object's free joint (-1: none)
    obj_dof: int
    body_from_geom: np.ndarray  # (4, 4) object geom frame in its body frame
    own: tuple  # per finger: free-dof column indices (into coupling_matrix's free list)
    E: np.ndarray  # (nv, k) coupling velocity map (constant: linear couplings)
    free: np.ndarray

    @staticmethod
    def from_hand(hand, object_geom="object", obj_surface=None):
        import mujoco

        m = hand.model
        g = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, object_geom)
        if g < 0:
            raise ValueError(f"object_geom: no geom named {object_geom!r}")
        if obj_surface is None:
            from ..hands import geom_surface

            if int(m.geom_type[g]) in (int(mujoco.mjtGeom.mjGEOM_BOX), int(mujoco.mjtGeom.mjGEOM_CYLINDER)):
                kind = "box" if int(m.geom_type[g]) == int(mujoco.mjtGeom.mjGEOM_BOX) else "cylinder"
                raise ValueError(
                    f"object_geom: {object_geom!r} is a {kind}, whose edges leave rolling undefined: the kinematic "
                    f"engine needs a smooth object (sphere, ellipsoid, capsule); use --engine mjx"
                )
            obj_surface = geom_surface(m, g, "object_geom")
        if not isinstance(obj_surface, Sphere) and not all(
            isinstance(t, Sphere) or (isinstance(t, Ellipsoid) and isinstance(obj_surface, Ellipsoid))
            for t in hand.surfaces
        ):
            raise ValueError(
                "obj_surface: a non-spherical object needs spherical fingertips, or ellipsoid tips on an ellipsoid "
                f"object (got {type(obj_surface).__name__} and {sorted({type(t).__name__ for t in hand.surfaces})})"
            )
        b = int(m.geom_bodyid[g])
        jadr = int(m.body_jntadr[b])
        has_free = m.body_jntnum[b] == 1 and int(m.jnt_type[jadr]) == int(mujoco.mjtJoint.mjJNT_FREE)
        Tbg = np.eye(4)
        R = np.zeros(9)
        mujoco.mju_quat2Mat(R, m.geom_quat[g])
        Tbg[:3, :3] = R.reshape(3, 3)
        Tbg[:3, 3] = m.geom_pos[g]
        from .probing import finger_dofs

        E, free, own = finger_dofs(hand, m.qpos0, what="hand")
        return RollingScene(
            hand,
            obj_surface,
            g,
            int(m.jnt_qposadr[jadr]) if has_free else -1,
            int(m.jnt_dofadr[jadr]) if has_free else -1,
            Tbg,
            own,
            E,
            free,
        )


def _mat_to_quat(R):
    """Unit quaternion (w, x, y, z) of a rotation matrix (branch-free, Shepperd-like)."""
    t = jnp.trace(R)
    w = 0.5 * jnp.sqrt(jnp.maximum(1.0 + t, 1e-30))
    x = 0.5 * jnp.sqrt(jnp.maximum(1.0 + R[0, 0] - R[1, 1] - R[2, 2], 0.0)) * jnp.sign(R[2, 1] - R[1, 2] + 1e-300)
    y = 0.5 * jnp.sqrt(jnp.maximum(1.0 - R[0, 0] + R[1, 1] - R[2, 2], 0.0)) * jnp.sign(R[0, 2] - R[2, 0] + 1e-300)
    z = 0.5 * jnp.sqrt(jnp.maximum(1.0 - R[0, 0] - R[1, 1] + R[2, 2], 0.0)) * jnp.sign(R[1, 0] - R[0, 1] + 1e-300)
    q = jnp.stack([w, x, y, z])
    return q / jnp.linalg.norm(q)


def _orthonormalize(R):
    x = R[:, 0] / jnp.linalg.norm(R[:, 0])
    y = R[:, 1] - x * jnp.dot(x, R[:, 1])
    y = y / jnp.linalg.norm(y)
    return jnp.stack([x, y, cross(x, y)], -1)


def _contacts(scene, d, Ro, po, obj):
    """Per finger: world contact point on the tip c (3,), tip outward normal n (3,), gap g,
    tip-local point, object-local point.  d: MJX data after kinematics."""
    out = []
    for gid, tip in zip(scene.hand.tip_geoms, scene.hand.surfaces):
        xf, Rf = d.geom_xpos[gid], d.geom_xmat[gid].reshape(3, 3)
        if isinstance(tip, Sphere):
            t = xf + matvec(Rf, tip.center)
            x = matvec(Ro.T, t - po)
            y = obj.closest(x)
            no = matvec(Ro, obj.normal_at(y))  # outward object normal at the contact
            gap = jnp.dot(matvec(Ro, x - y), no) - tip.radius
            n = -no
            c = t + tip.radius * n
            sl = matvec(Rf.T, c - xf)
        elif not isinstance(obj, Sphere):  # ellipsoid tip on an ellipsoid object: the common normal
            Rt, ct = Rf @ tip.rotation, xf + matvec(Rf, tip.center)
            Rq, cq = Ro @ obj.rotation, po + matvec(Ro, obj.center)
            n, gap = common_normal(Rt, tip.radii, ct, Rq, obj.radii, cq)
            c = support_point(Rt, tip.radii, ct, n)
            sl = matvec(Rf.T, c - xf)
            y = matvec(Ro.T, support_point(Rq, obj.radii, cq, -n) - po)
        else:  # spherical object, any tip
            o = po + matvec(Ro, obj.center)
            ol = matvec(Rf.T, o - xf)
            sl = tip.closest(ol)
            nl = tip.normal_at(sl)
            n = matvec(Rf, nl)
            c = xf + matvec(Rf, sl)
            gap = jnp.dot(o - c, n) - obj.radius
            y = matvec(Ro.T, (o - obj.radius * n) - po)
        out.append((c, n, gap, sl, y))
    return out


def support_point(R, a, c, n):
    """The point of the ellipsoid {c + R diag(a) x : |x| = 1} whose outward normal is the unit
    vector n (world): c + R A^2 m / |A m| with m = R^T n."""
    am = a * matvec(R.T, n)
    return c + matvec(R, a * am) / jnp.sqrt(jnp.sum(am * am))


def common_normal(Rt, at, ct, Ro, ao, co, iterations=12):
    """Contact normal n (outward from the tip) and signed gap of two ellipsoids (tip: R, a, c;
    object: R, a, c; world).  The gap along a unit direction n is the separation of the two
    supporting planes, g(n) = n . (co - ct) - |A_t R_t^T n| - |A_o R_o^T n|, and its maximum over
    n is the distance when the bodies are apart and minus the penetration depth when they overlap
    (separating-axis theorem); at the maximizer n is the common normal.  Damped Newton on the
    tangent plane of the current n (a fixed count, so it vmaps), from the centre line."""

    def g(n):
        return jnp.dot(n, co - ct) - jnp.linalg.norm(at * matvec(Rt.T, n)) - jnp.linalg.norm(ao * matvec(Ro.T, n))

    def step(n, _):
        t1, t2 = tangent_basis(n)
        T = jnp.stack([t1, t2], -1)  # (3, 2)

        def h(z):  # g on the sphere, in tangent coordinates about n
            return g(safe_normalize(n + T @ z))

        z0 = jnp.zeros((2,), n.dtype)
        gr = jax.grad(h)(z0)
        H = jax.hessian(h)(z0)
        # Newton where H is negative definite (near the maximum), else a gradient step
        det = H[0, 0] * H[1, 1] - H[0, 1] * H[1, 0]
        ok = (H[0, 0] < 0) & (det > 0)
        Hs = jnp.where(ok, H, -jnp.eye(2, dtype=n.dtype) * (jnp.linalg.norm(H) + 1e-3))
        dets = Hs[0, 0] * Hs[1, 1] - Hs[0, 1] * Hs[1, 0]  # > 0: 2x2 solve written out (no LAPACK under vmap)
        dz = -jnp.stack([Hs[1, 1] * gr[0] - Hs[0, 1] * gr[1], Hs[0, 0] * gr[1] - Hs[1, 0] * gr[0]]) / dets
        dz = dz * jnp.minimum(1.0, 0.5 / jnp.maximum(jnp.linalg.norm(dz), 1e-300))  # at most 0.5 rad a step
        return safe_normalize(n + T @ dz), None

    n0 = safe_normalize(co - ct)
    n, _ = jax.lax.scan(step, n0, None, length=iterations)
    return n, g(n)


def _twist_jac(mjx, mx, d, c, body):
    jacp, jacr = mjx.jac(mx, d, c, int(body))  # (nv, 3)
    return jnp.concatenate([jacp.T + hat(c) @ jacr.T, jacr.T], 0)  # (6, nv): v_origin = v_c + c x w


def _velocity(scene, mx, qpos, Ro, po, t, motion, tau):
    """qvel (nv,), object twist pieces (v_c, w), contacts, at one state.  ``tau=None``: no
    stabilization term (the exact constraint velocity, as logged)."""
    from ..hands import mjx_device, mjx_module

    mjx = mjx_module()
    d = mjx.make_data(mx, device=mjx_device()).replace(qpos=qpos)
    d = mjx.kinematics(mx, d)
    d = mjx.com_pos(mx, d)
    obj = scene.obj
    V = motion(t)
    vc, w = V[:3], V[3:]
    Vo = jnp.concatenate([vc - cross(w, po), w])  # world-origin convention
    E = jnp.asarray(scene.E, qpos.dtype)
    a = jnp.zeros((E.shape[1],), qpos.dtype)
    cons = _contacts(scene, d, Ro, po, obj)
    for i, (c, n, gap, _, _) in enumerate(cons):
        cols = list(scene.own[i])
        J = _twist_jac(mjx, mx, d, c, scene.hand.tip_bodies[i]) @ E[:, cols]  # (6, k_i)
        G = jnp.concatenate([hat(c), jnp.eye(3, dtype=c.dtype)], 0)  # rotation about c
        A = jnp.concatenate([J, -G], 1)
        b = Vo if tau is None else Vo + jnp.concatenate([n * gap / tau, jnp.zeros(3, c.dtype)])
        y, _ = spd_solve(A @ A.T, b, 1e-14)  # least-norm x = A^T (A A^T)^-1 b
        x = A.T @ y
        a = a.at[jnp.asarray(cols)].set(x[: len(cols)])
    qvel = E @ a
    return qvel, vc, w, cons


def _qpos_dot(scene, qpos, qvel):
    """dqpos/dt for hinge/slide joints (the hand); the object's slots are handled separately."""
    m = scene.hand.model
    out = jnp.zeros_like(qpos)
    for j in range(m.njnt):
        if int(m.jnt_type[j]) in (2, 3):
            out = out.at[int(m.jnt_qposadr[j])].set(qvel[int(m.jnt_dofadr[j])])
    return out


class _State(NamedTuple):
    qpos: jax.Array  # (nq,)
    Ro: jax.Array  # (3, 3) object geom frame
    po: jax.Array  # (3,)


def simulate(
    scene: RollingScene, qpos0, motion: Motion, seconds: float, *, dt_log=0.025, substeps=10, tau=None, obj=None
):
    """Integrate one grasp; jit/vmap-able over (qpos0, motion, obj).

    Args:
      scene: :class:`RollingScene` (static).  qpos0: (nq,) initial scene configuration with every
        tip touching the object (e.g. a scene keyframe).  motion: :class:`Motion`.
      seconds: duration (static).  dt_log: log interval (static).  substeps: RK4 steps per log
        interval (static).  tau: stabilization time constant (default 2 integration steps).
      obj: object surface override (e.g. a different traced radius; must match qpos0's contact).
    Returns:
      dict of arrays with leading axis T = round(seconds / dt_log) + 1: ``qpos`` (T, nq),
      ``qvel`` (T, nv), ``time``, ``true_point`` (T, n, 3) world contact points,
      ``true_normal`` (T, n, 3) tip outward normals, ``true_point_local`` (T, n, 3) in tip geom
      frames, ``true_u`` (T, n, 2), ``true_point_object`` (T, n, 3) in the object frame,
      ``true_u_object`` (T, n, 2), ``gap`` (T, n) (m; penetration < 0), ``object_pose``
      (T, 4, 4), ``object_twist`` (T, 6) (world-origin convention).
    """
    hand = scene.hand
    mx = hand.mjx_model(jnp.result_type(float))
    if obj is not None:  # the contacts, the constraint velocities and the log all use it
        scene = scene._replace(obj=obj)
    obj = scene.obj
    qpos0 = jnp.asarray(qpos0, jnp.result_type(float))
    dt = dt_log / substeps
    tau = 2.0 * dt if tau is None else tau
    T = int(round(seconds / dt_log)) + 1

    # initial object frame from the free joint of qpos0 (or the model's fixed pose)
    import mujoco

    m = hand.model
    if scene.obj_qpos >= 0:
        Ro0, po0 = _object_frame(scene, qpos0)
    else:
        dd = mujoco.MjData(m)
        mujoco.mj_kinematics(m, dd)
        Ro0 = jnp.asarray(dd.geom_xmat[scene.obj_geom].reshape(3, 3))
        po0 = jnp.asarray(dd.geom_xpos[scene.obj_geom])

    def deriv(s: _State, t):
        qvel, vc, w, _ = _velocity(scene, mx, s.qpos, s.Ro, s.po, t, motion, tau)
        return _State(_qpos_dot(scene, s.qpos, qvel), hat(w) @ s.Ro, vc)

    tmap = jax.tree_util.tree_map
    stages = (jnp.asarray([0.0, 0.5, 0.5, 1.0], qpos0.dtype), jnp.asarray([1.0, 2.0, 2.0, 1.0], qpos0.dtype))

    def rk4(s: _State, t):
        # the four stages as a scan over (c_i, b_i): deriv (MJX kinematics, Jacobians and the
        # constraint solve) is traced and compiled once instead of four times
        def stage(carry, cb):
            k, acc = carry
            c, b = cb
            ki = deriv(tmap(lambda x, y: x + (c * dt) * y, s, k), t + c * dt)
            return (ki, tmap(lambda a, y: a + b * y, acc, ki)), None

        zero = tmap(jnp.zeros_like, s)
        (_, acc), _ = jax.lax.scan(stage, (zero, zero), stages)
        new = tmap(lambda x, a: x + dt / 6 * a, s, acc)
        return new._replace(Ro=_orthonormalize(new.Ro))

    def record(s: _State, t):
        qvel, vc, w, cons = _velocity(scene, mx, s.qpos, s.Ro, s.po, t, motion, None)  # logged: exact, unstabilized
        q = s.qpos
        if scene.obj_qpos >= 0:
            Tbg = jnp.asarray(scene.body_from_geom, q.dtype)
            Rb = s.Ro @ Tbg[:3, :3].T
            pb = s.po - matvec(Rb, Tbg[:3, 3])
            q = (
                q.at[scene.obj_qpos : scene.obj_qpos + 3]
                .set(pb)
                .at[scene.obj_qpos + 3 : scene.obj_qpos + 7]
                .set(_mat_to_quat(Rb))
            )
            vb = vc + cross(w, pb - s.po)  # velocity of the body origin
            qvel = (
                qvel.at[scene.obj_dof : scene.obj_dof + 3]
                .set(vb)
                .at[scene.obj_dof + 3 : scene.obj_dof + 6]
                .set(matvec(Rb.T, w))
            )
        c = jnp.stack([x[0] for x in cons])
        n = jnp.stack([x[1] for x in cons])
        gap = jnp.stack([x[2] for x in cons])
        sl = jnp.stack([x[3] for x in cons])
        yo = jnp.stack([x[4] for x in cons])
        u = jnp.stack([tip.to_u(sl[i]) for i, tip in enumerate(hand.surfaces)])
        uo = jax.vmap(obj.to_u)(yo)
        Tobj = pose(s.Ro, s.po)
        Vo = jnp.concatenate([vc - cross(w, s.po), w])
        return dict(
            qpos=q,
            qvel=qvel,
            time=t,
            true_point=c,
            true_normal=n,
            true_point_local=sl,
            true_u=u,
            true_point_object=yo,
            true_u_object=uo,
            gap=gap,
            object_pose=Tobj,
            object_twist=Vo,
        )

    def log_step(s, k):
        t0 = k * dt_log

        def sub(s, j):
            return rk4(s, t0 + j * dt), None

        rec = record(s, t0)
        s, _ = jax.lax.scan(sub, s, jnp.arange(substeps))
        return s, rec

    s0 = _State(qpos0, Ro0, po0)
    # T records from one scan (record traced once); the integration after the last record is
    # discarded: 1/(T-1) more work, for a program that compiles record (a full _velocity) once
    _, recs = jax.lax.scan(log_step, s0, jnp.arange(T))
    return recs


def _object_frame(scene: RollingScene, q):
    """World rotation (3, 3) and position (3,) of the object geom frame from the free joint in q."""
    p = q[scene.obj_qpos : scene.obj_qpos + 3]
    qu = q[scene.obj_qpos + 3 : scene.obj_qpos + 7]
    Rb = _quat_to_mat(qu / jnp.linalg.norm(qu))
    Tbg = jnp.asarray(scene.body_from_geom, q.dtype)
    return Rb @ Tbg[:3, :3], p + matvec(Rb, Tbg[:3, 3])


def scaled_object(obj, scale):
    """The object surface scaled about its centre by ``scale`` (traced): Sphere and Ellipsoid."""
    import dataclasses

    from ..geometry import Ellipsoid

    if isinstance(obj, Sphere):
        return dataclasses.replace(obj, radius=obj.radius * scale)
    if isinstance(obj, Ellipsoid):
        return dataclasses.replace(obj, radii=obj.radii * scale)
    raise ValueError(f"obj: cannot scale a {type(obj).__name__} object (Sphere or Ellipsoid)")


def resize_grasp(scene: RollingScene, qpos0, obj, iterations: int = 12):
    """A grasp of a resized object: each finger moves along the direction of its own independent
    joints that closes its gap fastest (at ``qpos0``) until its tip touches ``obj`` (Newton on
    the step length, ``iterations`` fixed; traced, vmap-able over ``obj``'s numbers).

    The object keeps its pose from ``qpos0`` (a free joint is needed).  Returns (qpos (nq,),
    gaps (n,) in m, ~1e-15 when every finger reached it).
    """
    from ..hands import mjx_device, mjx_module
    from .probing import coupled_qpos_traced

    if scene.obj_qpos < 0:
        raise ValueError("scene: resize_grasp needs an object on a free joint")
    hand, m = scene.hand, scene.hand.model
    mjx = mjx_module()
    dtype = jnp.result_type(float)
    mx = hand.mjx_model(dtype)
    q0 = coupled_qpos_traced(hand, jnp.asarray(qpos0, dtype))
    Ro, po = _object_frame(scene, q0)
    sc = scene._replace(obj=obj)

    def gaps(q):
        d = mjx.kinematics(mx, mjx.make_data(mx, device=mjx_device()).replace(qpos=q))
        return jnp.stack([c[2] for c in _contacts(sc, d, Ro, po, obj)])

    free_qpos = [int(m.jnt_qposadr[m.dof_jntid[int(scene.free[k])]]) for k in range(len(scene.free))]
    idxs = [jnp.asarray([free_qpos[k] for k in cols]) for cols in scene.own]
    x0 = tuple(q0[idx] for idx in idxs)

    def q_of(xs):
        q = q0
        for idx, x in zip(idxs, xs):
            q = q.at[idx].set(x)
        return coupled_qpos_traced(hand, q)

    # a finger's own joints move its tip alone, so finger i's gap depends on its joints only: one
    # Jacobian of all the gaps gives every finger's direction (the diagonal blocks), and one Newton
    # iteration on the n step lengths together is n independent ones (diagonal derivative).  One
    # traced kinematics per pass instead of one per finger (the same numbers, a smaller program)
    J = jax.jacrev(lambda xs: gaps(q_of(xs)))(x0)  # per finger: (n, k_i)
    dirs = tuple(-J[i][i] / jnp.linalg.norm(J[i][i]) for i in range(len(idxs)))

    def q_s(s):
        return q_of(tuple(x + s[i] * d for i, (x, d) in enumerate(zip(x0, dirs))))

    def newton(_, s):  # a loop, not unrolled: one compiled body
        f, df = jax.jvp(lambda s: gaps(q_s(s)), (s,), (jnp.ones_like(s),))
        return s - f / jnp.where(jnp.abs(df) > 1e-12, df, 1e-12)

    s = jax.lax.fori_loop(0, iterations, newton, jnp.zeros((len(idxs),), dtype))
    q = q_s(s)
    return q, gaps(q)


def _quat_to_mat(q):
    w, x, y, z = q[0], q[1], q[2], q[3]
    return jnp.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )
