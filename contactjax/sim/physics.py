"""MJX physics rollouts of a grasp: fingers under joint impedance (position servo) control squeeze
a free object that an external, time-varying wrench moves, so that the fingertips roll on it.
Ground truth from MJX's own contacts; the log format is the kinematic simulator's, plus ``slip``.

Physics and contact settings (documented choices, measured in ``benchmarks/RESULTS.md``):

* The scene's MJCF, with stiffer contacts: the embedded hands have ``cone="elliptic"`` and
  condim 3 tip geoms (sliding friction 1, no torsional or rolling friction), i.e. the contacts may
  roll and twist freely but resist sliding -- rolling with twist, the paper's model.  Slip is not
  zero in a soft-constraint simulator: it is the constraints' regularization (not friction running
  out), so :meth:`PhysicsScene.from_hand` sets the tips' and the object's solref (5 ms), solimp
  (:data:`SOLIMP`) and ``impratio`` (:data:`IMPRATIO`), which bring it from a large fraction of the
  rolling speed to well under 1 % (benchmarks/RESULTS.md, "Slip per contact setting").  It is measured
  (``slip``: tangential speed of the tip's material point relative to the object's at the
  contact) and reported.
* Control: every position actuator holds its joint's keyframe angle plus ``squeeze`` (rad) in
  the closing direction, so that the fingers press on the object (joint impedance kp of the MJCF).
* Disturbance: an external wrench on the object body (``xfrc_applied``), a sum of sines per
  component (random amplitude direction, frequency and phase per grasp), ramped in over the first
  second; the object's weight is compensated by the same channel (a hand holding an object
  against gravity is a different experiment).
* Per grasp random: wrench, squeeze, and the object size (``size_scale``: the object geom is
  scaled and the fingers close onto it during a settling phase before logging starts).
* Flags per grasp: ``lost_contact`` (some tip separated by more than 0.5 mm, or its contact
  left MJX's contact set), ``dropped`` (the object moved more than 3 cm from its start),
  ``nonfinite``; ``valid`` = none of them.  Nothing is silently kept or dropped.

Truth per logged sample and tip: ``true_point`` (MJX contact position, the midpoint of the
penetration), ``true_normal`` (tip outward normal, world), ``true_point_local`` (that point
projected onto the tip surface, tip geom frame), ``true_u``, ``dist`` (MJX signed distance, m),
``slip`` (m/s).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..spatial import matvec

__all__ = ["PhysicsScene", "Disturbance", "random_disturbance", "rollout", "rolling_speed", "IMPRATIO", "SOLIMP"]


class Disturbance(NamedTuple):
    """Per-grasp random inputs (traced; vmap over a leading axis).

    amp: (6,) wrench amplitudes [force N; torque N m] (world).  freq: (6,) Hz.  phase: (6,) rad.
    squeeze: () rad added to every actuated joint's target in the closing direction.
    size_scale: () object geom size factor (<= 1: the fingers close onto it while settling).
    """

    amp: jax.Array
    freq: jax.Array
    phase: jax.Array
    squeeze: jax.Array
    size_scale: jax.Array


def random_disturbance(key, force=0.5, torque=0.04, squeeze=(0.08, 0.15), size_scale=(0.92, 1.0)):
    """A random :class:`Disturbance`: force and torque of random directions with magnitudes up
    to ``force`` (N) and ``torque`` (N m) per component, 0.2-0.6 Hz, random phases."""
    k = jax.random.split(key, 5)
    amp = jax.random.uniform(k[0], (6,), minval=-1.0, maxval=1.0) * jnp.array([force] * 3 + [torque] * 3)
    freq = jax.random.uniform(k[1], (6,), minval=0.2, maxval=0.6)
    phase = jax.random.uniform(k[2], (6,), minval=0.0, maxval=2 * jnp.pi)
    sq = jax.random.uniform(k[3], (), minval=squeeze[0], maxval=squeeze[1])
    sc = jax.random.uniform(k[4], (), minval=size_scale[0], maxval=size_scale[1])
    return Disturbance(amp, freq, phase, sq, sc)


#: friction rows' impedance over the normal row's (MuJoCo ``opt.impratio``): the soft contacts'
#: slip while rolling falls with it (10, the embedded MJCFs' value: slip 30 % of the rolling speed)
IMPRATIO = 100.0
#: the tips' and the object's ``solimp``: a hard impedance (MuJoCo's default 0.9-0.95 lets the
#: contacts slip and penetrate ten times more)
SOLIMP = (0.99, 0.999, 0.001, 0.5, 2.0)


class PhysicsScene(NamedTuple):
    """Static description of an MJX rollout (built by :meth:`from_hand`)."""

    hand: object
    obj_geom: int
    obj_body: int
    contact_index: tuple  # per tip: index into MJX's contact arrays of the (tip, object) pair
    tip_is_geom1: tuple  # per tip: MJX's normal points from geom1 to geom2
    act_qpos: np.ndarray  # (nu,) qpos address of each actuator's joint
    act_sign: np.ndarray  # (nu,) signed alignment of each actuated joint's tip motion with the object direction
    obj_qpos: int
    mass: float
    timestep: float
    model: object  # the MjModel actually simulated (timestep and contact softness applied)
    key: int = 0  # the keyframe the rollouts start from (the grasp)

    @staticmethod
    def from_hand(
        hand,
        object_geom="object",
        timestep=0.0025,
        solref=(0.005, 1.0),
        impratio=IMPRATIO,
        solimp=SOLIMP,
        keyframe=0,
    ):
        """``hand``: a :class:`contactjax.hands.Hand` of a scene (hand + free object + keyframe 0
        grasp).  ``timestep``: physics step (s), a divisor of the log interval.  ``solref``: contact
        (time constant s, damping ratio) of the tips and the object -- stiffer than MuJoCo's
        default 0.02 s, which lets a squeezed grasp creep (benchmarks/RESULTS.md, "MJX physics rollouts").
        ``impratio`` (the friction rows' impedance over the normal's; None: the MJCF's) and
        ``solimp`` (5 numbers, tips and object; None: the MJCF's) set how far the soft contacts
        slip while they roll: the defaults (:data:`IMPRATIO`, :data:`SOLIMP`) keep the slip at
        about 0.4 % of the rolling speed, the MJCF's (impratio 10, MuJoCo's solimp) at about 30 %
        (benchmarks/RESULTS.md, "Slip per contact setting"; MuJoCo C agrees).  ``keyframe``: the
        grasp the rollouts start from (index or name; ValueError naming it when missing)."""
        import copy

        import mujoco

        m = hand.model
        g = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, object_geom)
        if g < 0:
            raise ValueError(f"object_geom: no geom named {object_geom!r}")
        b = int(m.geom_bodyid[g])
        jadr = int(m.body_jntadr[b])
        if not (m.body_jntnum[b] == 1 and int(m.jnt_type[jadr]) == int(mujoco.mjtJoint.mjJNT_FREE)):
            raise ValueError(f"object_geom: {object_geom!r} must sit on a body with a free joint")
        if m.nu < 1 or m.nkey < 1:
            raise ValueError("hand: the scene needs position actuators and a keyframe (the grasp)")
        if isinstance(keyframe, str):
            key = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_KEY, keyframe)
            if key < 0:
                raise ValueError(f"keyframe: no keyframe named {keyframe!r}")
        else:
            key = int(keyframe)
            if not 0 <= key < m.nkey:
                raise ValueError(f"keyframe: {keyframe} is not a keyframe index (the scene has {m.nkey})")
        m2 = copy.deepcopy(m)  # the hand's model stays untouched
        m2.opt.timestep = timestep
        if solref is not None:
            for gg in list(hand.tip_geoms) + [g]:
                m2.geom_solref[int(gg)] = solref
        if solimp is not None:
            for gg in list(hand.tip_geoms) + [g]:
                m2.geom_solimp[int(gg)] = solimp
        if impratio is not None:
            m2.opt.impratio = impratio
        geom = _mjx_contact_geoms(m2, m.key_qpos[key])
        idx, first = [], []
        for tg in hand.tip_geoms:
            hit = [k for k in range(geom.shape[0]) if set(geom[k].tolist()) == {int(tg), g}]
            if not hit:
                raise ValueError(
                    f"tips: MJX has no contact pair between tip geom {int(tg)} and {object_geom!r} (check "
                    f"contype/conaffinity)"
                )
            idx.append(hit[0])
            first.append(bool(geom[hit[0], 0] == int(tg)))
        # closing direction of each actuated joint: the one that moves its tip toward the object
        dd = mujoco.MjData(m)
        dd.qpos[:] = m.key_qpos[key]
        mujoco.mj_forward(m, dd)
        act_q, sign = [], []
        for a in range(m.nu):
            j = int(m.actuator_trnid[a, 0])
            act_q.append(int(m.jnt_qposadr[j]))
            dof = int(m.jnt_dofadr[j])
            s = 0.0
            for i, tb in enumerate(hand.tip_bodies):
                jacp = np.zeros((3, m.nv))
                mujoco.mj_jac(m, dd, jacp, None, dd.geom_xpos[hand.tip_geoms[i]], int(tb))
                col = jacp[:, dof]
                if np.linalg.norm(col) > 0:
                    to_obj = dd.geom_xpos[g] - dd.geom_xpos[hand.tip_geoms[i]]
                    # signed alignment of the joint's tip motion with the direction to the object:
                    # flexion joints squeeze, abduction joints (sideways) hardly
                    s = float(col @ to_obj / (np.linalg.norm(col) * np.linalg.norm(to_obj)))
            sign.append(s)
        mass = float(m.body_subtreemass[b])
        return PhysicsScene(
            hand,
            g,
            b,
            tuple(idx),
            tuple(first),
            np.asarray(act_q),
            np.asarray(sign),
            int(m.jnt_qposadr[jadr]),
            mass,
            float(timestep),
            m2,
            int(key),
        )


def _mjx_contact_geoms(m, qpos) -> np.ndarray:
    """(ncon, 2) geom ids of MJX's contact slots, in MJX's order, for the MuJoCo model ``m``.

    MJX (JAX backend) fills its contacts from a static list: the collision driver's geom-pair
    groups (one group per collision function and condim, each pair repeated for the function's
    contact count), concatenated by condim.  That list is read from the driver here without a
    compiled forward pass (seconds of XLA per scene); where the model asks for a broad
    phase or a contact limit (numerics ``max_geom_pairs`` / ``max_contact_points``) the slots
    depend on the state, and one forward pass at ``qpos`` (the grasp keyframe) gives them instead.  The rollout's
    contacts against MuJoCo C (tests/test_physics.py) check the order."""
    from ..hands import mjx_device, mjx_module

    mjx = mjx_module()
    try:
        from mujoco.mjx._src import collision_driver as cd

        static = cd._numeric(m, "max_geom_pairs") < 0 and cd._numeric(m, "max_contact_points") < 0
    except (ImportError, AttributeError):  # another MJX layout: the forward pass
        static = False
    if static:
        by_condim = {}
        for key, ids in cd._geom_groups(m).items():
            if key.types not in cd._COLLISION_FUNC:
                import mujoco

                a, b = (int(x) for x in np.asarray(ids, int)[0, :2])
                kinds = " and a ".join(mujoco.mjtGeom(int(t)).name[7:].lower() for t in key.types)
                name = lambda g: mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) or "(unnamed)"  # noqa: E731
                labels = ", ".join(f"#{g} {name(g)}" for g in (a, b))
                raise ValueError(
                    f"MJX has no collision function for a {kinds} ({labels}), so MJX physics cannot roll this scene "
                    f"out; the kinematic engine can (--engine kinematic), or exclude the pair (<contact><exclude>)"
                )
            g = np.repeat(np.asarray(ids, int)[:, :2], cd._COLLISION_FUNC[key.types].ncon, axis=0)
            by_condim.setdefault(key.condim, []).append(g)
        parts = [g for c in sorted(by_condim) for g in by_condim[c]]
        return np.concatenate(parts) if parts else np.zeros((0, 2), int)
    dev = mjx_device()
    mx = mjx.put_model(m, device=dev)
    d = mjx.make_data(mx, device=dev).replace(qpos=jax.device_put(np.asarray(qpos), dev))
    d = jax.jit(mjx.forward)(mx, d)
    return np.asarray(d._impl.contact.geom)


def rollout(
    scene: PhysicsScene,
    dist: Disturbance,
    seconds: float,
    *,
    dt_log: float = 0.025,
    settle: float = 0.5,
    friction=None,
    solref=None,
    impratio=None,
):
    """One MJX rollout; jit/vmap-able over ``dist`` and the contact overrides.

    ``friction`` (sliding coefficient), ``solref`` (contact time constant, s; MuJoCo clamps it to
    at least two physics steps) of the tips and the object, and ``impratio``: optional scalars
    (traced: a sweep over them compiles once) that replace the scene's.

    Returns a dict with leading axis T = round(seconds / dt_log) + 1: ``qpos``, ``qvel``,
    ``time``, ``true_point``, ``true_normal``, ``true_point_local``, ``true_u`` (n, ...),
    ``object_point_local`` (T, n, 3: the contact in the object geom's frame, as scaled),
    ``dist`` (T, n), ``slip`` (T, n), ``object_pose`` (T, 4, 4); and per-grasp flags
    ``lost_contact``, ``dropped``, ``nonfinite``, ``valid``, ``max_slip`` (m/s).
    """
    from ..hands import mjx_device, mjx_module

    mjx = mjx_module()
    hand = scene.hand
    m = scene.model
    dev = mjx_device()
    mx = mjx.put_model(m, device=dev)
    sub = int(round(dt_log / scene.timestep))
    if abs(sub * scene.timestep - dt_log) > 1e-12:
        raise ValueError(f"dt_log: {dt_log} s is not a multiple of the physics timestep {scene.timestep} s")
    T = int(round(seconds / dt_log)) + 1
    n_settle = int(round(settle / scene.timestep))
    dtype = jnp.result_type(float)
    # per-grasp object size (the model is a pytree: its geom_size is traced here)
    size = mx.geom_size.at[scene.obj_geom].multiply(dist.size_scale)
    mx = mx.replace(geom_size=size, geom_rbound=mx.geom_rbound.at[scene.obj_geom].multiply(dist.size_scale))
    touching = jnp.asarray(list(hand.tip_geoms) + [scene.obj_geom])
    if friction is not None:
        mx = mx.replace(geom_friction=mx.geom_friction.at[touching, 0].set(friction))
    if solref is not None:
        mx = mx.replace(geom_solref=mx.geom_solref.at[touching, 0].set(solref))
    if impratio is not None:
        mx = mx.replace(opt=mx.opt.replace(impratio=jnp.asarray(impratio, mx.opt.impratio.dtype)))
    q0 = jnp.asarray(m.key_qpos[scene.key], dtype)
    ctrl = q0[jnp.asarray(scene.act_qpos)] + dist.squeeze * jnp.asarray(scene.act_sign, dtype)
    lo, hi = jnp.asarray(m.actuator_ctrlrange[:, 0]), jnp.asarray(m.actuator_ctrlrange[:, 1])
    ctrl = jnp.clip(ctrl, lo, hi)
    g = jnp.asarray(m.opt.gravity, dtype)
    weight = -scene.mass * g  # compensating force on the object

    def wrench(t):
        ramp = jnp.clip(t, 0.0, 1.0)
        w = ramp * dist.amp * jnp.sin(2 * jnp.pi * dist.freq * t + dist.phase)
        return w.at[:3].add(weight)

    # one loop for settling and logging, so that MJX's step (and the record's forward pass) is in
    # the program once: K = settle / dt_log blocks of ``sub`` steps at negative times (the wrench's
    # ramp is zero there: the object's weight alone, as held), then the T logged blocks; the
    # settling blocks' records are computed and dropped (record does not touch the state)
    if n_settle % sub:
        raise ValueError(f"settle: {settle} s is not a multiple of dt_log = {dt_log} s")
    K = n_settle // sub

    def step(d, t):
        xfrc = jnp.zeros((m.nbody, 6), dtype).at[scene.obj_body].set(wrench(t))
        d = d.replace(ctrl=ctrl, xfrc_applied=xfrc)
        return mjx.step(mx, d)

    d0 = mjx.make_data(mx, device=dev).replace(qpos=q0, ctrl=ctrl)

    def record(d, t):
        # after mjx.step, d's contacts and poses belong to the state *before* the integration;
        # the position stage makes them those of the logged (qpos, qvel): the poses, the bodies'
        # com frames (for mjx.jac) and the contacts, not the whole forward pass (its constraint
        # solve is the larger part of the program, and record reads no force)
        d = mjx.collision(mx, mjx.com_pos(mx, mjx.kinematics(mx, d)))
        c = d._impl.contact
        pts, nrm, loc, us, dists, slips, opts = [], [], [], [], [], [], []
        Ro, xo = d.geom_xmat[scene.obj_geom], d.geom_xpos[scene.obj_geom]
        for i, tip in enumerate(hand.surfaces):
            k = scene.contact_index[i]
            pos = c.pos[k]
            nw = c.frame[k, 0] * (1.0 if scene.tip_is_geom1[i] else -1.0)
            gi = int(hand.tip_geoms[i])
            R, x = d.geom_xmat[gi], d.geom_xpos[gi]
            sl = tip.project(matvec(R.T, pos - x))
            jt, _ = mjx.jac(mx, d, pos, int(hand.tip_bodies[i]))
            jo, _ = mjx.jac(mx, d, pos, scene.obj_body)
            dv = (jt - jo).T @ d.qvel
            tang = dv - jnp.sum(dv * nw) * nw
            pts.append(pos)
            opts.append(matvec(Ro.T, pos - xo))
            nrm.append(nw)
            loc.append(sl)
            us.append(tip.to_u(sl))
            dists.append(c.dist[k])
            slips.append(jnp.sqrt(jnp.sum(tang * tang) + 1e-30))
        Tobj = jnp.eye(4, dtype=dtype).at[:3, :3].set(d.xmat[scene.obj_body]).at[:3, 3].set(d.xpos[scene.obj_body])
        return dict(
            qpos=d.qpos,
            qvel=d.qvel,
            time=t,
            true_point=jnp.stack(pts),
            true_normal=jnp.stack(nrm),
            true_point_local=jnp.stack(loc),
            true_u=jnp.stack(us),
            object_point_local=jnp.stack(opts),
            dist=jnp.stack(dists),
            slip=jnp.stack(slips),
            object_pose=Tobj,
        )

    def log_step(d, k):
        t0 = (k - K) * dt_log
        rec = record(d, t0)

        def inner(d, j):
            return step(d, t0 + j * scene.timestep), None

        d, _ = jax.lax.scan(inner, d, jnp.arange(sub))
        return d, rec

    # K + T records from one scan (one trace of record and of MJX's step); the last sample's
    # physics steps run and are discarded (1 / (T - 1) more steps, a smaller program)
    _, out = jax.lax.scan(log_step, d0, jnp.arange(K + T))
    out = jax.tree_util.tree_map(lambda a: a[K:], out)
    p_start = out["object_pose"][0, :3, 3]
    moved = jnp.max(jnp.linalg.norm(out["object_pose"][:, :3, 3] - p_start, axis=-1))
    nonfinite = ~(jnp.all(jnp.isfinite(out["qpos"])) & jnp.all(jnp.isfinite(out["qvel"])))
    lost = jnp.any(out["dist"] > 5e-4)
    dropped = moved > 0.03
    out.update(
        lost_contact=lost,
        dropped=dropped,
        nonfinite=nonfinite,
        valid=~(lost | dropped | nonfinite),
        max_slip=jnp.max(out["slip"]),
        object_travel=moved,
    )
    return out


def rolling_speed(true_point_local, dt_log=0.025):
    """(..., T-1, n) speed (m/s) at which each contact moves over its tip between logged samples,
    from ``true_point_local`` (..., T, n, 3) (m, tip frames): the rolling speed that ``slip``
    (whose samples 1.. belong to the same intervals) is compared with."""
    x = np.asarray(true_point_local)
    return np.linalg.norm(np.diff(x, axis=-3), axis=-1) / dt_log
