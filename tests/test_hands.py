"""Hands from MJCF: MJX fingertip kinematics against MuJoCo C, couplings, shared joints, errors."""

import glob
import os

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from conftest import full_tier

import contactjax as cj
from contactjax.hands import Hand
from contactjax.sim import grasp_contacts, probing_log

ASSETS = os.path.join(os.path.dirname(__file__), "..", "assets")
DLR_TIPS = "f1_tip,f2_tip,f3_tip"
ALLEGRO_TIPS = "index_tip,middle_tip,ring_tip,thumb_tip"
MODELS = {
    "dlr3": ("hands/dlr3.xml", DLR_TIPS),
    "allegro4": ("hands/allegro4.xml", ALLEGRO_TIPS),
    "dlr3_sphere": ("scenes/dlr3_sphere.xml", DLR_TIPS),
    "allegro4_ellipsoid": ("scenes/allegro4_ellipsoid.xml", ALLEGRO_TIPS),
    "menagerie3": ("hands/menagerie3/menagerie3_sphere.xml", "ff_tip,mf_tip,th_tip"),
}


def random_config(m, rng):
    """Random qpos within joint ranges (free joints: random position and unit quaternion) and qvel."""
    q = m.qpos0.copy()
    for j in range(m.njnt):
        a = m.jnt_qposadr[j]
        t = m.jnt_type[j]
        if t == mujoco.mjtJoint.mjJNT_FREE:
            q[a : a + 3] = rng.normal(scale=0.1, size=3)
            quat = rng.normal(size=4)
            q[a + 3 : a + 7] = quat / np.linalg.norm(quat)
        elif t == mujoco.mjtJoint.mjJNT_BALL:
            quat = rng.normal(size=4)
            q[a : a + 4] = quat / np.linalg.norm(quat)
        else:
            lo, hi = m.jnt_range[j] if m.jnt_limited[j] else (-np.pi, np.pi)
            q[a] = rng.uniform(lo, hi)
    return q, rng.normal(size=m.nv)


def c_oracle(hand, q, qd):
    """Tip geom poses from mj_kinematics and twists from mj_jacBody (at the body origin)."""
    m = hand.model
    d = mujoco.MjData(m)
    d.qpos[:] = q
    d.qvel[:] = qd
    mujoco.mj_kinematics(m, d)
    mujoco.mj_comPos(m, d)
    poses, twists = [], []
    for g, b in zip(hand.tip_geoms, hand.tip_bodies):
        T = np.eye(4)
        T[:3, :3] = d.geom_xmat[g].reshape(3, 3)
        T[:3, 3] = d.geom_xpos[g]
        jacp, jacr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        mujoco.mj_jacBody(m, d, jacp, jacr, int(b))
        w = jacr @ qd
        v = jacp @ qd - np.cross(w, d.xpos[b])  # velocity of the body origin -> world origin
        poses.append(T)
        twists.append(np.concatenate([v, w]))
    return np.stack(poses), np.stack(twists)


def test_every_asset_loads_in_mujoco_and_mjx_and_scenes_touch():
    from contactjax.hands import mjx_module

    mjx = mjx_module()
    files = sorted(glob.glob(os.path.join(ASSETS, "*", "*.xml")))
    assert len(files) >= 11
    for f in files:
        m = mujoco.MjModel.from_xml_path(f)
        mjx.put_model(m, impl="jax")  # with its collision pairs: MJX supports every pair used
        if "/scenes/" in f:
            tips = DLR_TIPS if "dlr3" in f else ALLEGRO_TIPS
            hand = Hand.from_mjcf(m, tips)
            _, dist = grasp_contacts(hand, m.key_qpos[0])
            assert np.abs(dist).max() < 1e-6, (f, dist)  # keyframe "grasp": every tip touches


@pytest.mark.parametrize("name", list(MODELS))
def test_tip_kinematics_match_mujoco_c(name):
    path, tips = MODELS[name]
    hand = Hand.from_mjcf(os.path.join(ASSETS, path), tips)
    rng = np.random.default_rng(hash(name) % 2**32)
    cfg = [random_config(hand.model, rng) for _ in range(16)]
    Q = np.stack([c[0] for c in cfg])
    QD = np.stack([c[1] for c in cfg])
    P, V = hand.log_kinematics(Q, QD)
    assert P.dtype == jnp.float64
    for k in range(len(cfg)):
        Po, Vo = c_oracle(hand, Q[k], QD[k])
        np.testing.assert_allclose(np.asarray(P[k]), Po, atol=1e-10, rtol=0)
        np.testing.assert_allclose(np.asarray(V[k]), Vo, atol=1e-10, rtol=0)
    # one unbatched call under jit agrees with the batch
    p1, v1 = jax.jit(hand.tip_kinematics)(Q[0], QD[0])
    np.testing.assert_allclose(np.asarray(p1), np.asarray(P[0]), atol=1e-12)
    np.testing.assert_allclose(np.asarray(v1), np.asarray(V[0]), atol=1e-12)


def _chain_xml(joint2):
    """Three fingers on a sliding palm; finger 2's second joint is ``joint2``."""
    finger = """
      <body name="f{i}" pos="{x} 0 0.1"><joint name="j{i}a" type="hinge" axis="0 1 0"/>
        <geom type="capsule" size="0.01 0.03" fromto="0 0 0 0 0 0.06"/>
        <body pos="0 0 0.06">{j2}<geom name="t{i}" type="sphere" size="0.012" pos="0 0.003 0.02"/></body>
      </body>"""
    fingers = "".join(
        finger.format(
            i=i, x=0.04 * (i - 1), j2=joint2 if i == 2 else f'<joint name="j{i}b" type="hinge" axis="1 0 0"/>'
        )
        for i in (1, 2, 3)
    )
    return f"""<mujoco><worldbody><body name="palm" pos="0 0 0.2" euler="0.3 0.2 0.1">
      <joint name="lift" type="slide" axis="0.3 0 1"/><geom type="box" size="0.05 0.03 0.01"/>{fingers}
    </body></worldbody></mujoco>"""


@pytest.mark.parametrize(
    "joint2, axial",
    [('<joint name="j2b" type="slide" axis="0 0.6 0.8"/>', True), ('<joint name="j2b" type="ball"/>', False)],
)
def test_tip_twists_through_slide_and_ball_joints_match_mujoco_c(joint2, axial):
    """Twists from the joints' own axes (hinges and slides: no Jacobians) and, where a ball joint
    moves a tip, from MJX's Jacobians: both against MuJoCo C."""
    hand = Hand.from_mjcf(mujoco.MjModel.from_xml_string(_chain_xml(joint2)), "t1,t2,t3")
    assert hand.twists_from_axes == axial
    rng = np.random.default_rng()
    cfg = [random_config(hand.model, rng) for _ in range(8)]
    P, V = hand.log_kinematics(np.stack([c[0] for c in cfg]), np.stack([c[1] for c in cfg]))
    for k, (q, qd) in enumerate(cfg):
        Po, Vo = c_oracle(hand, q, qd)
        np.testing.assert_allclose(np.asarray(P[k]), Po, atol=1e-10, rtol=0)
        np.testing.assert_allclose(np.asarray(V[k]), Vo, atol=1e-10, rtol=0)


def test_tip_discovery_surfaces_and_chains():
    hand = Hand.from_mjcf(os.path.join(ASSETS, "hands/allegro4.xml"), ALLEGRO_TIPS.split(","))
    assert [type(s).__name__ for s in hand.surfaces] == ["Ellipsoid"] * 3 + ["Capsule"]
    np.testing.assert_allclose(np.asarray(hand.surfaces[0].radii), [0.011, 0.0095, 0.015])
    np.testing.assert_allclose([float(hand.surfaces[3].radius), float(hand.surfaces[3].half_length)], [0.011, 0.008])
    wrist = {0, 1}
    for dofs in hand.tip_dofs:
        assert wrist <= set(dofs) and len(dofs) == 6  # the wrist's two dofs are shared by every tip
    assert len(set.intersection(*[set(d) for d in hand.tip_dofs])) == 2
    dlr = Hand.from_mjcf(os.path.join(ASSETS, "hands/dlr3.xml"), DLR_TIPS)
    assert [len(c) for c in dlr.tip_dofs] == [4, 4, 4] and len(dlr.couplings) == 3


def test_coupling_velocity_map_matches_finite_differences():
    """A nonlinear polynomial coupling: E(q) maps independent velocities to qvel consistent with
    the derivative of the coupled positions; chains of couplings are followed."""
    xml = """<mujoco><worldbody>
      <body name="a"><joint name="j0" axis="0 1 0" ref="0.1"/><geom size="0.01" fromto="0 0 0 0 0 0.05" type="capsule"/>
        <body pos="0 0 0.05"><joint name="j1" axis="0 1 0"/><geom size="0.01" fromto="0 0 0 0 0 0.03" type="capsule"/>
          <body pos="0 0 0.03"><joint name="j2" axis="0 1 0"/>
            <geom name="t1" type="sphere" size="0.01" pos="0 0 0.02"/></body></body></body>
      <body name="b" pos="0.1 0 0"><joint name="k0" axis="0 1 0"/>
        <geom name="t2" type="sphere" size="0.01" pos="0 0 0.05"/></body>
    </worldbody><equality>
      <joint joint1="j1" joint2="j0" polycoef="0.05 0.8 0.3 -0.2 0"/>
      <joint joint1="j2" joint2="j1" polycoef="0 1.2 0 0 0"/>
    </equality></mujoco>"""
    hand = Hand.from_mjcf(xml, ["t1", "t2"])
    q = hand.coupled_qpos(np.array([0.4, 0.0, 0.0, -0.3]))
    E, free = hand.coupling_matrix(q)
    assert list(free) == [0, 3]
    h = 1e-6
    for k, j in enumerate(free):
        dq = np.zeros(4)
        dq[j] = h
        fd = (hand.coupled_qpos(q + dq) - hand.coupled_qpos(q - dq)) / (2 * h)
        np.testing.assert_allclose(E[:, k], fd, atol=1e-8)
    x = 0.4 - hand.model.qpos0[0]  # offset from j0's reference (ref="0.1" is in degrees)
    assert hand.model.qpos0[0] == pytest.approx(np.radians(0.1))
    assert q[1] == pytest.approx(0.05 + 0.8 * x + 0.3 * x**2 - 0.2 * x**3)
    assert q[2] == pytest.approx(1.2 * q[1])


def with_free_base(path):
    """The hand of ``path`` mounted on a free-floating base (6 shared dofs above the palm)."""
    spec = mujoco.MjSpec.from_file(path)
    spec.body("palm").add_freejoint()
    return spec.compile()


@full_tier("a second hand's compilations; CI keeps the ball/slide twists against MuJoCo C")
def test_moving_base_gives_the_same_contacts_as_the_fixed_hand():
    """The loop closure cancels any common motion: a hand on a moving arm (free base, random
    base twists in every sample) identifies the same contacts as the fixed hand."""
    path = os.path.join(ASSETS, "scenes/dlr3_sphere.xml")
    fixed = Hand.from_mjcf(path, DLR_TIPS)
    q = fixed.model.key_qpos[0]
    pts, dist = grasp_contacts(fixed, q)
    assert np.abs(dist).max() < 1e-9
    moving = Hand.from_mjcf(with_free_base(path), DLR_TIPS)
    assert all(len(d) == 10 for d in moving.tip_dofs)  # 6 base + 4 finger dofs
    qm = np.concatenate([[0.02, -0.01, 0.03, np.cos(0.2), 0.0, np.sin(0.2), 0.0], q])
    # seed 3 is a log on which the global search with whole-surface starts failed (14.7 mm off, status
    # max_iterations); the global search's facing starts find it
    logs = [probing_log(fixed, q, pts, 10, seed=3), probing_log(moving, qm, pts, 10, seed=4, shared_scale=1.0)]
    assert logs[1]["max_constraint_error"] < 1e-12
    assert np.abs(logs[1]["qvel"][:, :6]).min() > 0  # the base really moves
    sols = []
    for hand, log in zip((fixed, moving), logs):
        P, V = hand.log_kinematics(log["qpos"], log["qvel"])
        sols.append(cj.identify(hand.surfaces, P, V))
    for sol in sols:
        assert int(sol.status) == cj.Status.CONVERGED
        np.testing.assert_allclose(np.asarray(sol.point_local), logs[0]["true_point_local"], atol=1e-9)
    np.testing.assert_allclose(np.asarray(sols[0].point_local), np.asarray(sols[1].point_local), atol=1e-9)


@pytest.mark.parametrize(
    "tips,match",
    [
        ("f1_tip,nope", "no geom or body named 'nope'"),
        ("f1_tip,palm", "which no joint moves"),  # a cylinder: a tip type, but on the fixed palm
        ("f1_tip,f1_distal", "names the same geom as 'f1_tip'"),
        ("f1_tip,#999", "is not a geom id"),
        ("f1_tip,f1_tip", "repeated"),
        ("f1_tip", "at least 2"),
    ],
)
def test_from_mjcf_bad_tips(tips, match):
    with pytest.raises(ValueError, match=match):
        Hand.from_mjcf(os.path.join(ASSETS, "hands/dlr3.xml"), tips)


def test_from_mjcf_bad_models(tmp_path):
    with pytest.raises(ValueError, match="MODEL: no such file"):
        Hand.from_mjcf(str(tmp_path / "missing.xml"), DLR_TIPS)
    bad = tmp_path / "bad.xml"
    bad.write_text("<mujoco><worldbody><geom type='sphere'></worldbody></mujoco>")
    with pytest.raises(ValueError, match="does not load"):
        Hand.from_mjcf(str(bad), DLR_TIPS)
    xml = (
        "<mujoco><worldbody><geom name='a' type='sphere' size='0.01'/><body><joint/><geom name='b' type='sphere' "
        "size='0.01'/></body></worldbody></mujoco>"
    )
    with pytest.raises(ValueError, match="which no joint moves"):
        Hand.from_mjcf(xml, ["a", "b"])


_FROMTO_XML = """<mujoco><compiler angle="radian"/><worldbody><body name="palm" pos="0 0 0.2" euler="0.3 0.2 0.1">
  <joint name="lift" type="slide" axis="0.3 0 1" ref="0.01"/><geom type="box" size="0.05 0.03 0.01"/>
  <body name="f1" pos="-0.04 0 0.1"><joint name="j1" axis="0 1 0" ref="0.2"/>
    <geom name="t1" type="capsule" size="0.008" fromto="0 0 0 0.01 0 0.05"/></body>
  <body name="f2" pos="0 0 0.1"><joint name="j2" axis="1 0 0"/>
    <geom name="t2" type="ellipsoid" size="0.01 0.012 0.014" pos="0 0.003 0.02" euler="0.4 0 0.2"/></body>
  <body name="f3" pos="0.04 0 0.1"><joint name="j3" type="slide" axis="0 0 1"/>
    <geom name="t3" type="sphere" size="0.012" pos="0 0.003 0.02"/></body>
</body></worldbody></mujoco>"""


@pytest.mark.parametrize("which", ["dlr3_sphere", "allegro4_ellipsoid", "fromto"])
def test_calibrated_mjcf_is_the_calibration_applied(tmp_path, which):
    """``calibrated_mjcf`` (calibrate's --out-model) against the calibration applied in memory, both
    through MuJoCo C: at the logged angles the written model's tips lie where the nominal model's
    tips, grown and moved by theta (:func:`perturb_tips`), lie at the true angles (logged + offset),
    with the same orientation and size; to the XML writer's 6 significant digits.  Hinges in
    degrees (dlr3) and radians with a nonzero ref, slides, a fromto capsule, rotated geoms."""
    from contactjax.hands import calibrated_mjcf
    from contactjax.model_error import perturb_tips

    if which == "fromto":
        path = tmp_path / "fromto.xml"
        path.write_text(_FROMTO_XML)
        tips = "t1,t2,t3"
    else:
        rel, tips = MODELS[which]
        path = os.path.join(ASSETS, rel)
    hand = Hand.from_mjcf(str(path), tips)
    n = hand.n
    _, adr = hand.offset_joints
    rng = np.random.default_rng()
    d = rng.normal(size=(n, 3))
    theta = np.concatenate(
        [
            rng.uniform(-5e-4, 5e-4, n),
            (5e-4 * d / np.linalg.norm(d, axis=1, keepdims=True)).ravel(),
            np.radians(0.5) * rng.normal(size=len(adr)),
        ]
    )
    out = tmp_path / "corrected.xml"
    out.write_text(calibrated_mjcf(str(path), hand, theta))
    fixed = Hand.from_mjcf(str(out), tips)
    true_tips = perturb_tips(hand.surfaces, jnp.asarray(theta))
    for _ in range(3):
        q, qd = random_config(hand.model, rng)
        q_true = q.copy()
        q_true[adr] += theta[4 * n :]
        P_true, _ = c_oracle(hand, q_true, qd)
        P_fix, _ = c_oracle(fixed, q, qd)
        for i in range(n):
            c_true = P_true[i, :3, :3] @ np.asarray(true_tips[i].center) + P_true[i, :3, 3]
            c_fix = P_fix[i, :3, :3] @ np.asarray(fixed.surfaces[i].center) + P_fix[i, :3, 3]
            np.testing.assert_allclose(c_fix, c_true, atol=1e-6, rtol=5e-6)  # 6 digits of a 4 m lever
            np.testing.assert_allclose(P_fix[i, :3, :3], P_true[i, :3, :3], atol=2e-6, rtol=0)
            assert abs(float(fixed.surfaces[i].size()) - float(true_tips[i].size())) < 1e-7
    # without a change nothing moves (the writer's rounding aside)
    same = Hand.from_mjcf(calibrated_mjcf(str(path), hand, np.zeros_like(theta)), tips)
    np.testing.assert_allclose(same.model.qpos0, hand.model.qpos0, atol=1e-6)


def test_calibrated_mjcf_refuses_to_grow_a_mesh(tmp_path):
    """MJCF cannot inflate a mesh: a size change of a mesh tip is refused, naming --out-model; a
    mesh tip's centre offset is written (meshdir made absolute: the file loads from anywhere)."""
    from contactjax.hands import calibrated_mjcf

    path = os.path.join(ASSETS, "hands/menagerie3/menagerie3.xml")
    hand = Hand.from_mjcf(path, "ff_tip,mf_tip,th_tip")
    n = hand.n
    mesh = [i for i, s in enumerate(hand.surfaces) if isinstance(s, cj.ConvexMesh)]
    assert mesh, "the asset has a mesh tip"
    theta = np.zeros(4 * n + len(hand.offset_joints[1]))
    theta[mesh[0]] = 1e-4
    with pytest.raises(ValueError, match="--out-model: tip th_tip is a mesh"):
        calibrated_mjcf(path, hand, theta)
    theta[mesh[0]] = 0.0
    theta[n + 3 * mesh[0] : n + 3 * mesh[0] + 3] = [1e-4, -2e-4, 3e-4]
    out = tmp_path / "corrected.xml"
    out.write_text(calibrated_mjcf(path, hand, theta))
    fixed = Hand.from_mjcf(str(out), "ff_tip,mf_tip,th_tip")
    q = hand.model.key_qpos[0] if hand.model.nkey else hand.model.qpos0
    P0, _ = c_oracle(hand, q, np.zeros(hand.nv))
    P1, _ = c_oracle(fixed, q, np.zeros(hand.nv))
    g = mesh[0]
    np.testing.assert_allclose(P1[g, :3, 3], P0[g, :3, 3] + P0[g, :3, :3] @ theta[n + 3 * g : n + 3 * g + 3], atol=2e-7)
