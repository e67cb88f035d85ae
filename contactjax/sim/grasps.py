"""Random grasps of a hand about a keyframe, their measurements and their errors against the truth.

Shared by the Monte-Carlo studies (:mod:`contactjax.study`) and probing-motion design
(:mod:`contactjax.design`): a grasp is drawn about a keyframe (joint and contact-point jitter), the
object is moved with given twists, the joint velocities that keep every contact rolling with twist
are solved (:func:`contactjax.sim.probing.traced_qvel`), encoder noise is added and the noisy joint
log is mapped to the tips through MJX - the path of a real joint log.  All traced and vmap-able.
"""

from __future__ import annotations

import os
from typing import NamedTuple

import jax
import numpy as np

from ..geometry import cast_surfaces

__all__ = [
    "HandGrasp",
    "hand_grasp",
    "hand_measure",
    "load_hand_grasp",
    "calibrated_scene",
    "motion_twists",
    "random_object_twists",
    "tilted_point",
    "contact_errors",
]


def tilted_point(tip, s, angle, key):
    """The tip point whose direction from the tip's centre is that of s tilted by ``angle``
    (rad) in a random tangent direction (an initial guess ``angle`` away from s)."""
    import jax
    import jax.numpy as jnp

    from ..spatial import safe_normalize, tangent_basis
    from ..synth import _center

    c = _center(tip)
    d = safe_normalize(s - c)
    t1, t2 = tangent_basis(d)
    phi = jax.random.uniform(key, (), s.dtype, -jnp.pi, jnp.pi)
    t = jnp.cos(phi) * t1 + jnp.sin(phi) * t2
    return tip.project(c + 10.0 * tip.size() * (jnp.cos(angle) * d + jnp.sin(angle) * t))


def contact_errors(tips, sol, s_true):
    """Per-finger point error (m) and normal error (rad) in the tip frames."""
    import jax.numpy as jnp

    from ..synth import tip_normal

    pe = jnp.sqrt(jnp.sum((sol.point_local - s_true) ** 2, -1))
    nt = jnp.stack([tip_normal(t, s_true[i]) for i, t in enumerate(tips)])
    cosang = jnp.clip(jnp.sum(sol.normal_local * nt, -1), -1.0, 1.0)
    return pe, jnp.arccos(cosang)


class HandGrasp(NamedTuple):
    """One random grasp of a hand about its keyframe.  q (nq,) configuration; s_true (n, 3)
    contact points in the tip geom frames; poses (n, 4, 4) tip poses at q; centre (3,) centroid
    of the world contact points; ell () RMS distance of the contacts from it (m); tips: the
    hand's surfaces in the working dtype."""

    q: jax.Array
    s_true: jax.Array
    poses: jax.Array
    centre: jax.Array
    ell: jax.Array
    tips: tuple


def hand_grasp(hand, setup, s0, key, qpos_jitter, point_jitter_deg) -> HandGrasp:
    """Jitter the independent chain joints of the keyframe by ``qpos_jitter`` (rad, Gaussian)
    and each contact point by up to ``point_jitter_deg`` over its tip (uniform on the cap)."""
    import jax
    import jax.numpy as jnp

    from .probing import coupled_qpos_traced

    dtype = jnp.asarray(qpos_jitter).dtype
    n = hand.n
    ks = jax.random.split(key, 3)
    tips = cast_surfaces(hand.surfaces, dtype)
    q = jnp.asarray(setup.q, dtype)
    q = q.at[setup.free_qpos].add(qpos_jitter * jax.random.normal(ks[0], (len(setup.free_qpos),), dtype))
    q = coupled_qpos_traced(hand, q)
    s0 = jnp.asarray(s0, dtype)
    tilt = jnp.deg2rad(point_jitter_deg) * jnp.sqrt(jax.random.uniform(ks[1], (n,), dtype))
    kk = jax.random.split(ks[2], n)
    s_true = jnp.stack([tilted_point(t, s0[i], tilt[i], kk[i]) for i, t in enumerate(tips)])
    poses, _ = hand.tip_kinematics(q, jnp.zeros((hand.nv,), dtype))
    pw = jnp.einsum("nij,nj->ni", poses[:, :3, :3], s_true) + poses[:, :3, 3]
    centre = jnp.mean(pw, 0)
    ell = jnp.sqrt(jnp.mean(jnp.sum((pw - centre) ** 2, -1)))
    return HandGrasp(q, s_true, poses, centre, ell, tips)


def motion_twists(x, centre, ell):
    """Object twists (m, 6), world-origin convention, from dimensionless motion parameters
    x (m, 6) = [v_centre / ell, w] (rad/s): the grasp centre moves with ell * x[:3], the object
    turns with x[3:]."""
    import jax.numpy as jnp

    w = x[:, 3:]
    return jnp.concatenate([ell * x[:, :3] - jnp.cross(centre, w), w], -1)


def random_object_twists(key, m, centre, omega, speed):
    """m random object twists: angular velocity ~ N(0, omega^2 I), velocity of the grasp centre
    ~ N(0, speed^2 I)."""
    import jax
    import jax.numpy as jnp

    dtype = jnp.asarray(omega).dtype
    k1, k2 = jax.random.split(key)
    w = omega * jax.random.normal(k1, (m, 3), dtype)
    vc = speed * jax.random.normal(k2, (m, 3), dtype)
    return jnp.concatenate([vc - jnp.cross(centre, w), w], -1)


def hand_measure(hand, setup, g: HandGrasp, Vo, key, qpos_noise, qvel_noise, qvel=None, qpos_offset=None):
    """The noisy measurements of object twists ``Vo`` (m, 6) at grasp ``g``: joint velocities that
    keep every contact rolling with twist, encoder noise on the chain joints (qpos, qvel), then
    the tips' poses and twists through MJX, as from a real joint log.  Returns poses (m, n, 4, 4),
    twists (m, n, 6) and the constraint mismatch (m,) (m/s).  ``qvel`` (m, nv): use these joint
    velocities (already solved) instead.  ``qpos_offset`` (addresses (k,), values (k,)): added to
    the logged angles there (a model's joint zeros off the truth: logged = true - offset)."""
    import jax
    import jax.numpy as jnp

    from .probing import traced_qvel

    m = Vo.shape[0]
    dtype = Vo.dtype
    if qvel is None:
        qvel, _, err = traced_qvel(hand, setup, g.q, g.s_true, Vo)
    else:
        err = jnp.zeros((m,), dtype)
    k1, k2 = jax.random.split(key)
    qpos_log = (
        jnp.broadcast_to(g.q, (m, hand.nq))
        .at[:, setup.chain_qpos]
        .add(qpos_noise * jax.random.normal(k1, (m, len(setup.chain_qpos)), dtype))
    )
    if qpos_offset is not None:
        qpos_log = qpos_log.at[:, np.asarray(qpos_offset[0], int)].add(jnp.asarray(qpos_offset[1], dtype))
    qvel_log = qvel + qvel_noise * jax.random.normal(k2, (m, hand.nv), dtype)
    poses, twists = jax.vmap(hand.tip_kinematics)(qpos_log, qvel_log)
    return poses, twists, err


def calibrated_scene(model, tips, calibration, keyframe="grasp", object_geom="object", name="[hand] calibration"):
    """(MjModel, note): the scene ``model`` (a path) with a calibration file applied
    (:func:`contactjax.hands.calibrated_mjcf`: tips moved and grown, joint zeros as refs, the model
    that reads logged angles) and the keyframe's fingers re-closed onto the object
    (:func:`contactjax.sim.grasp_scene.close_fingers`): the calibrated tips no longer touch where
    the nominal ones did.  ``note`` is one line on what was applied and how far the fingers moved.
    ValueError naming ``name`` for a file that is not a calibration of this hand, and naming the
    keyframe where a finger cannot close onto the object."""
    import mujoco

    from ..hands import Hand, calibrated_mjcf
    from ..io import calibration_summary, load_calibration
    from .grasp_scene import close_fingers
    from .probing import grasp_contacts

    hand = Hand.from_mjcf(model, tips)
    theta = load_calibration(calibration, hand, name)
    try:
        m = mujoco.MjModel.from_xml_string(calibrated_mjcf(model, hand, theta))
    except ValueError as e:
        raise ValueError(f"{name}: {e}") from None
    k = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_KEY, keyframe)
    obj = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, object_geom)
    if k < 0 or obj < 0:
        raise ValueError(f"keyframe: no keyframe {keyframe!r} or object geom {object_geom!r} in {model}")
    hc = Hand.from_mjcf(m, tips)
    q0 = np.array(m.key_qpos[k])
    _, before = grasp_contacts(hc, q0, object_geom)
    q = close_fingers(m, hc, q0, obj, tol=1e-9)
    _, after = grasp_contacts(hc, q, object_geom)
    if np.abs(after).max() > 1e-6:
        bad = hc.tip_names[int(np.argmax(np.abs(after)))]
        raise ValueError(
            f"keyframe: with {calibration} applied, tip {bad} cannot close onto {object_geom!r} from {keyframe!r} "
            f"({1e3 * float(np.abs(after).max()):.3g} mm left)"
        )
    m.key_qpos[k] = q
    hinges = [int(m.jnt_qposadr[j]) for j in range(m.njnt) if int(m.jnt_type[j]) == int(mujoco.mjtJoint.mjJNT_HINGE)]
    moved = float(np.degrees(np.abs(q - q0)[hinges].max(initial=0.0)))
    note = (
        f"{name} {calibration}: {calibration_summary(theta, hand.n)}; keyframe {keyframe!r} re-closed onto "
        f"the calibrated tips (they stood up to {1e3 * float(np.abs(before).max()):.3f} mm off; joints moved by up "
        f"to {moved:.3f} deg)"
    )
    return m, note


_LOADED: dict = {}


def load_hand_grasp(model, tips, keyframe="grasp", object_geom="object", names=("keyframe", "tips")):
    """(hand, ProbeSetup, s0): a hand at a keyframe grasp, with the keyframe's contact points s0
    (n, 3) in the tip frames.  ValueError naming the argument when the keyframe is missing or a
    tip does not touch the object; ``names`` are the keyframe's and the tips' argument names as the
    caller spells them (``("--keyframe", "--tips")`` for the CLI).

    A model file loaded again in one process (same path, size and modification time, same tips,
    keyframe and object) returns the same objects: the Hand's compiled kinematics and the programs
    cached per hand (:func:`contactjax.design.criterion_functions`) serve every caller."""
    key = None
    if isinstance(model, (str, os.PathLike)) and os.path.isfile(model):
        st = os.stat(model)
        tip_key = tips if isinstance(tips, str) else tuple(tips)
        key = (os.path.abspath(model), st.st_size, st.st_mtime_ns, tip_key, keyframe, object_geom)
        if key in _LOADED:
            return _LOADED[key]
    out = _load_hand_grasp(model, tips, keyframe, object_geom, names)
    if key is not None:
        _LOADED[key] = out
    return out


def _load_hand_grasp(model, tips, keyframe, object_geom, names):
    import mujoco

    from ..hands import Hand
    from .probing import ProbeSetup, grasp_contacts

    hand = Hand.from_mjcf(model, tips)
    k = mujoco.mj_name2id(hand.model, mujoco.mjtObj.mjOBJ_KEY, keyframe)
    if k < 0:
        raise ValueError(f"{names[0]}: no keyframe named {keyframe!r} in {model}")
    q0 = np.asarray(hand.model.key_qpos[k])
    s0, dist = grasp_contacts(hand, q0, object_geom)
    if np.abs(dist).max() > 1e-4:
        off = [f"{t} at {d:.5f} m" for t, d in zip(hand.tip_names, np.asarray(dist, float)) if abs(d) > 1e-4]
        raise ValueError(
            f"{names[0]} / {names[1]}: in {keyframe!r} not every tip touches {object_geom!r} ({', '.join(off)})"
        )
    return hand, ProbeSetup(hand, q0), s0
