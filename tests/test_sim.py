"""The kinematic rolling simulator against MuJoCo C: no slip, no drift, reversibility, and the
engine's residual on its samples."""

import os

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from conftest import SCALE

import contactjax as cj
from contactjax.hands import Hand
from contactjax.residual import prepare, residual
from contactjax.sim import twist_jacobian
from contactjax.sim.kinematic import RollingScene, paper_motion, rich_motion, simulate

ASSETS = os.path.join(os.path.dirname(__file__), "..", "assets")
SECONDS = 1.0
# one xdist worker runs this file's tests, so the module fixture (a ~25 s compile) runs once
pytestmark = pytest.mark.xdist_group("kinematic_sim")


@pytest.fixture(scope="module")
def run():
    hand = Hand.from_mjcf(os.path.join(ASSETS, "scenes/dlr3_sphere.xml"), "f1_tip,f2_tip,f3_tip")
    scene = RollingScene.from_hand(hand)
    sim = jax.jit(lambda q, mo: simulate(scene, q, mo, SECONDS, substeps=5))
    motion = rich_motion(SECONDS, speed=0.01, omega=0.3, seed=1)
    out = jax.tree_util.tree_map(np.asarray, sim(hand.model.key_qpos[0], motion))
    return hand, scene, sim, motion, out


def test_no_slip_against_mujoco_c(run):
    """At every logged sample the tip's and the object's material points at the contact have the
    same velocity (MuJoCo C Jacobians of the logged qpos/qvel: the logged qvel is the exact
    constraint velocity; the gap stabilization acts only inside the integrator)."""
    hand, scene, _, _, out = run
    m = hand.model
    d = mujoco.MjData(m)
    obj_body = m.geom_bodyid[scene.obj_geom]
    worst_t, worst_n = 0.0, 0.0
    for k in range(0, len(out["time"]), 5):
        d.qpos[:] = out["qpos"][k]
        d.qvel[:] = out["qvel"][k]
        mujoco.mj_forward(m, d)
        for i in range(hand.n):
            c, n = out["true_point"][k, i], out["true_normal"][k, i]
            vf = twist_jacobian(m, d, c, hand.tip_bodies[i]) @ d.qvel
            vo = twist_jacobian(m, d, c, obj_body) @ d.qvel  # the object through its free joint
            dv = (vf[:3] + np.cross(vf[3:], c)) - (vo[:3] + np.cross(vo[3:], c))
            worst_n = max(worst_n, abs(dv @ n))
            worst_t = max(worst_t, np.linalg.norm(dv - (dv @ n) * n))
        # the logged contact really is on both surfaces: MuJoCo's own distance is ~0
        for g in hand.tip_geoms:
            assert abs(mujoco.mj_geomDistance(m, d, int(g), scene.obj_geom, 1.0, None)) < 1e-8
    assert worst_t < 1e-10
    assert worst_n < 1e-10


def test_contact_drift_and_motion(run):
    _, _, _, _, out = run
    assert np.abs(out["gap"]).max() < 1e-7
    # the contacts really roll: they move on the tips and on the object
    assert np.linalg.norm(out["true_point_local"][-1] - out["true_point_local"][0], axis=-1).min() > 5e-4
    assert np.linalg.norm(out["true_point_object"][-1] - out["true_point_object"][0], axis=-1).min() > 5e-4
    # u is the tip's own parameter of the logged local point
    tip = cj.Sphere.create(0.012)
    np.testing.assert_allclose(
        jax.vmap(tip.point)(jnp.asarray(out["true_u"][-1])), out["true_point_local"][-1], atol=1e-12
    )


def test_engine_residual_vanishes_on_each_sample(run):
    """One logged sample at its own true contact points: the engine's residual (eq. 7) through
    the MJX kinematics of the logged qpos/qvel is zero."""
    hand, _, _, _, out = run
    model = cj.get_model("rolling-twist")

    def one(q, qd, s_true):  # one program for the three samples (eager, each op compiles)
        P, V = hand.tip_kinematics(q, qd)
        meas = prepare(P[None], V[None])
        anchors = tuple(t.anchor_from_point(s) for t, s in zip(hand.surfaces, s_true))
        e, _ = residual(model, "closed", tuple(hand.surfaces), anchors, jnp.zeros((3, 2)), meas)
        return jnp.abs(e).max(), jnp.abs(V).max()

    ks = np.asarray([0, len(out["time"]) // 2, len(out["time"]) - 1])
    e, scale = jax.jit(jax.vmap(one))(*(jnp.asarray(out[k][ks]) for k in ("qpos", "qvel", "true_point_local")))
    assert np.all(np.asarray(e) < 1e-9 * np.asarray(scale)), (e, scale)


def test_reversed_motion_returns_to_the_start(run):
    hand, _, sim, motion, out = run
    back = jax.tree_util.tree_map(np.asarray, sim(out["qpos"][-1], motion.reversed(SECONDS)))
    np.testing.assert_allclose(back["qpos"][-1], out["qpos"][0], atol=1e-7)
    np.testing.assert_allclose(back["true_point_local"][-1], out["true_point_local"][0], atol=1e-7)
    np.testing.assert_allclose(back["object_twist"][::-1], -out["object_twist"], atol=1e-12)


def test_paper_motion_is_four_sine_segments():
    mo = paper_motion(seed=3)
    t = jnp.linspace(0.0, 30.0, 1201)[:-1]
    V = np.asarray(jax.vmap(mo)(t))
    seg = np.asarray(t) // 7.5
    for s in range(4):
        Vs = V[seg == s]
        # one fixed direction per segment (rank 1), one full period (zero mean, zero at the ends)
        sv = np.linalg.svd(Vs, compute_uv=False)
        assert sv[1] < 1e-9 * sv[0]
        assert np.abs(Vs.mean(0)).max() < 1e-3 * np.abs(Vs).max()
    dirs = [np.linalg.svd(V[seg == s])[2][0] for s in range(4)]
    assert all(abs(dirs[a] @ dirs[b]) < 0.99 for a in range(4) for b in range(a))


def _two_ellipsoids(rng):
    """A random tip ellipsoid near a random object ellipsoid as a MuJoCo model (both free),
    moved along the centre line so that MuJoCo's distance is a random gap in [-1, 2] mm."""

    def quat():
        q = rng.normal(size=4)
        return q / np.linalg.norm(q)

    at, ao = rng.uniform(0.008, 0.016, 3), rng.uniform(0.02, 0.05, 3)
    qt, qo = quat(), quat()
    d = rng.normal(size=3)
    d /= np.linalg.norm(d)
    ct = d * (ao.max() + at.max())
    f = lambda v: " ".join(map(str, v))  # noqa: E731
    m = mujoco.MjModel.from_xml_string(
        f'<mujoco><worldbody><body pos="{f(ct)}" quat="{f(qt)}"><freejoint/><geom type="ellipsoid" '
        f'size="{f(at)}"/></body>'
        f'<body quat="{f(qo)}"><freejoint/><geom type="ellipsoid" size="{f(ao)}"/></body></worldbody></mujoco>'
    )
    data = mujoco.MjData(m)
    mujoco.mj_forward(m, data)
    dist = mujoco.mj_geomDistance(m, data, 0, 1, 1.0, None)
    data.qpos[:3] -= d * (dist - rng.uniform(-1e-3, 2e-3))
    mujoco.mj_forward(m, data)
    return m, data, at, ao


def test_ellipsoid_common_normal_against_mujoco_c():
    """Ellipsoid tip on an ellipsoid object (kinematic engine): the separating-axis Newton gives
    MuJoCo C's distance and nearest tip point where the bodies are apart (MuJoCo's own iterative
    distance agrees to ~3e-8 m), and is exact by its own optimality condition everywhere: the
    two support points differ only along the common normal."""
    from contactjax.sim.kinematic import common_normal, support_point

    rng = np.random.default_rng()  # fresh inputs every run
    f = jax.jit(common_normal)
    for _ in range(12):
        m, d, at, ao = _two_ellipsoids(rng)
        ft = np.zeros(6)
        dist = mujoco.mj_geomDistance(m, d, 0, 1, 1.0, ft)
        Rt, Ro = (jnp.asarray(d.geom_xmat[i].reshape(3, 3)) for i in (0, 1))
        ct, co = (jnp.asarray(d.geom_xpos[i]) for i in (0, 1))
        n, gap = f(Rt, jnp.asarray(at), ct, Ro, jnp.asarray(ao), co)
        xt, xo = support_point(Rt, jnp.asarray(at), ct, n), support_point(Ro, jnp.asarray(ao), co, -n)
        dv = np.asarray(xo - xt)
        assert np.linalg.norm(dv - (dv @ np.asarray(n)) * np.asarray(n)) < 1e-14  # optimality
        assert abs(float(gap) - dv @ np.asarray(n)) < 1e-15
        if dist > 0:
            assert abs(float(gap) - dist) < 1e-7 and np.linalg.norm(np.asarray(xt) - ft[:3]) < 1e-6
        else:  # penetration: MuJoCo's depth is its own estimate; ours is the minimum translation
            assert float(gap) < 0 and abs(float(gap) - dist) < 5e-6


def test_ellipsoid_tips_roll_on_an_ellipsoid_object():
    """The kinematic engine with three ellipsoid tips on an ellipsoid object (allegro4): no slip
    at MuJoCo C's Jacobians, contact gap within 1e-6 m, contacts moving over the tips."""
    if SCALE < 2:  # CI-time budget (~100 s of compilation); the geometry is checked above in CI
        pytest.skip("runs at CONTACTJAX_TEST_SCALE >= 2 (CI-time budget)")
    hand = Hand.from_mjcf(os.path.join(ASSETS, "scenes/allegro4_ellipsoid.xml"), "index_tip,middle_tip,ring_tip")
    scene = RollingScene.from_hand(hand)
    out = jax.tree_util.tree_map(
        np.asarray,
        jax.jit(lambda q, mo: simulate(scene, q, mo, 1.0, substeps=5))(
            hand.model.key_qpos[0], rich_motion(1.0, speed=0.01, omega=0.3, seed=1)
        ),
    )
    assert np.abs(out["gap"]).max() < 1e-6
    m, d = hand.model, mujoco.MjData(hand.model)
    ob = m.geom_bodyid[scene.obj_geom]
    for k in range(0, len(out["time"]), 5):
        d.qpos[:], d.qvel[:] = out["qpos"][k], out["qvel"][k]
        mujoco.mj_forward(m, d)
        for i in range(hand.n):
            c = out["true_point"][k, i]
            vf = twist_jacobian(m, d, c, hand.tip_bodies[i]) @ d.qvel
            vo = twist_jacobian(m, d, c, ob) @ d.qvel
            assert np.linalg.norm((vf[:3] + np.cross(vf[3:], c)) - (vo[:3] + np.cross(vo[3:], c))) < 1e-10
            assert abs(mujoco.mj_geomDistance(m, d, int(hand.tip_geoms[i]), scene.obj_geom, 1.0, None)) < 2e-6
    moved = np.linalg.norm(out["true_point_local"][-1] - out["true_point_local"][0], axis=-1)
    assert (moved > 5e-4).all()  # the contacts roll over the tips (1.2-4.2 mm in 1 s)
