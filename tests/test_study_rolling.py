"""The rolling-log study source: random motions, config, and a study of the three estimators with
the Cramér-Rao bound beside them."""

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from contactjax import study
from contactjax.sim.kinematic import random_motion, rich_motion
from contactjax.solution import Status

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCENE = os.path.join(ROOT, "assets", "scenes", "dlr3_sphere.xml")
TIPS = ["f1_tip", "f2_tip", "f3_tip"]
SCALE = int(os.environ.get("CONTACTJAX_TEST_SCALE", "1"))


def rolling_raw(**factors):
    return {
        "study": {"source": "rolling", "grasps": 2, "chunk": 2, "seed": 0},
        "hand": {"model": SCENE, "tips": TIPS},
        "base": {"seconds": 2.0},
        "factors": factors,
    }


@pytest.mark.parametrize("kind", ["rich", "paper"])
def test_random_motion_is_traced_and_within_its_amplitudes(kind):
    seconds, speed, omega = 8.0, 0.01, 0.2
    keys = jax.random.split(jax.random.PRNGKey(1), 16)
    ts = jnp.linspace(0.0, seconds, 161)

    @jax.jit
    def twists(keys, speed, omega):  # speed and omega traced
        return jax.vmap(lambda k: jax.vmap(random_motion(k, kind, seconds, speed, omega))(ts))(keys)

    V = np.asarray(twists(keys, speed, omega))  # (16, 161, 6)
    assert V.shape == (16, 161, 6) and np.isfinite(V).all()
    lin, ang = np.linalg.norm(V[..., :3], axis=-1), np.linalg.norm(V[..., 3:], axis=-1)
    cap = np.sqrt(3) if kind == "rich" else 1.0  # rich: each component up to the amplitude
    assert lin.max() <= cap * speed * (1 + 1e-9) and ang.max() <= cap * omega * (1 + 1e-9)
    assert lin.max() > 0.4 * speed and ang.max() > 0.4 * omega
    assert np.abs(V[0] - V[1]).max() > 1e-3 * speed  # every key its own motion
    if kind == "paper":  # four segments, one sine period each: at rest at every segment's ends
        ends = np.asarray([0, 40, 80, 120, 160])
        assert np.abs(V[:, ends[:-1]]).max() < 1e-9 * omega
        # one twist direction per segment: the segment's twists are parallel
        seg = V[:, 5:35]
        u = seg / np.linalg.norm(seg, axis=-1, keepdims=True)
        assert np.abs(np.abs(np.einsum("bti,bi->bt", u, u[:, 10])) - 1).max() < 1e-9
    # the same family as rich_motion: one component's sine at its own frequency and phase
    if kind == "rich":
        mo = rich_motion(seconds, speed, omega, seed=0)
        assert mo.amp.shape == random_motion(keys[0], kind, seconds, speed, omega).amp.shape


def test_random_motion_rejects_an_unknown_kind():
    with pytest.raises(ValueError, match="kind"):
        random_motion(jax.random.PRNGKey(0), "circle", 4.0, 0.01, 0.1)


@pytest.mark.parametrize(
    "raw, needle",
    [
        (rolling_raw(estimator=["kalman"]), "estimator"),
        (rolling_raw(motion=["circle"]), "motion"),
        (rolling_raw(seconds=[0.0]), "seconds"),
        (rolling_raw(window=[200]), "window"),  # longer than the 2 s log
        (rolling_raw(window=[2]), "window"),
        (rolling_raw(m=[10]), "'m'"),  # a factor of the other sources
        (rolling_raw(tip_radius=[0.01]), "tip_radius"),
        ({"study": {"source": "rolling"}}, "[hand]"),
        ({"study": {"source": "synth"}, "factors": {"estimator": ["track"]}}, "estimator"),
    ],
)
def test_bad_rolling_config_names_the_key(raw, needle):
    with pytest.raises(ValueError, match="CONFIG") as e:
        study.parse_config(raw, "x.toml")
    assert needle in str(e.value)


def test_rolling_defaults_are_the_rolling_benchmarks_motion():
    cfg = study.parse_config(rolling_raw(), "x.toml")
    assert cfg.base["omega"] == 0.1 and cfg.base["speed"] == 0.01 and cfg.base["estimator"] == "smooth"
    assert set(cfg.base) >= {"qpos_noise", "qvel_noise", "motion", "seconds", "window"}


@pytest.mark.xdist_group("study_rolling")
@pytest.mark.timeout(1500)
def test_rolling_study_estimators_against_the_bound(tmp_path):
    """One study: estimator x joint-velocity noise on 2 s rich logs of the three-finger hand.

    The bound is positive, finite, larger at more noise and the same in every estimator's cell
    (the cells share their logs); efficiency = RMSE / sqrt(CRB); windowed identify is far above
    the bound (the contact moves within a window); the CSV carries the bound columns, and a second
    run resumes every cell.  At CONTACTJAX_TEST_SCALE >= 2 (4 grasps) also the smoother and the
    observer: on exact data the smoother (no initial guess) within 0.01 mm of the truth (median
    grasp) and every grasp within the bound of its assumed noise floor; at 2e-3 rad/s within 2x of
    the bound and at least 3x better than the other two.  CI runs identify's cells only (CI-time
    budget): each estimator compiles its own program (the smoother's about 3 min on one core);
    tests/test_smoother.py checks the smoother itself."""
    full = SCALE >= 2
    estimators = ["identify", "smooth", "track"] if full else ["identify"]
    raw = rolling_raw(estimator=estimators, qvel_noise=[0.0, 2e-3])
    raw["study"]["grasps"] = raw["study"]["chunk"] = 2 * SCALE
    cfg = study.parse_config(raw, "x.toml")
    out = str(tmp_path / "out")
    rows = study.run_study(cfg, out, log=lambda s: None)
    by = {(r["estimator"], r["qvel_noise"]): r for r in rows}
    cells = {}
    for c in study.cells(cfg):
        with np.load(os.path.join(out, "cells", cfg.hash_of(c) + ".npz")) as z:
            cells[(c["estimator"], c["qvel_noise"])] = {k: z[k] for k in z.files}
    for noise in (0.0, 2e-3):
        crb = cells[("identify", noise)]["crb"]
        assert np.isfinite(crb).all() and (crb > 0).all()
        assert not cells[("identify", noise)]["infeasible"].any()
        for e in estimators:
            np.testing.assert_array_equal(cells[(e, noise)]["crb"], crb)
        for e in estimators:
            r = by[(e, noise)]
            assert r["efficiency"] == pytest.approx(r["rmse_mm"] / r["crb_rms_mm"])
        assert by[("identify", noise)]["efficiency"] > 2.0, by[("identify", noise)]
    assert (cells[("identify", 2e-3)]["crb"] > cells[("identify", 0.0)]["crb"]).all()  # more noise, larger bound
    if full:
        exact = cells[("smooth", 0.0)]
        assert (exact["status"] == Status.CONVERGED).all()
        worst = exact["point_err"].max(1)  # per grasp, the worst finger's RMS over the log
        assert np.median(worst) < 1e-5, exact["point_err"]
        # a 2 s log can hold a local minimum near the truth (DEVELOPMENT.md hazards): never beyond
        # the bound of the noise floor the smoother assumes (1e-4 rad/s)
        assert (exact["point_err"] < np.sqrt(exact["crb"])).all(), (exact["point_err"], np.sqrt(exact["crb"]))
        noisy = by[("smooth", 2e-3)]
        assert 0.2 < noisy["efficiency"] < 2.0, noisy
        for e in ("track", "identify"):
            assert by[(e, 2e-3)]["rmse_mm"] > 3 * noisy["rmse_mm"], (e, by[(e, 2e-3)], noisy)
    head = open(os.path.join(out, "results.csv")).readline().strip().split(",")
    assert {"estimator", "qvel_noise", "rmse_mm", "crb_rms_mm", "efficiency"} <= set(head)
    said = []
    again = study.run_study(cfg, out, log=said.append)
    assert len(said) == len(rows) and all("resumed" in s for s in said)
    assert [r["rmse_mm"] for r in again] == [r["rmse_mm"] for r in rows]


def test_rolling_model_error_gives_the_estimator_the_erroneous_hand():
    """The rolling and physics sources' model error (:meth:`RollingProgram.model_view`), against
    its definition on a short log of the keyframe with random joint velocities: at level 0 the
    estimator gets the log's own poses, twists and tips; a joint offset is the MJX kinematics of
    the logged angles off by level x the draw (true = logged + offset); a tip offset moves the
    tip frame so that a point x' of the estimator's tip lies in the world where the point x' + off
    of the tip frame lies (the estimator's tip = the true one moved by off); a radius error shrinks
    every tip by the level."""
    from contactjax.study.program import traced
    from contactjax.study.rolling import RollingProgram, load_rolling_scene

    raw = rolling_raw(tip_radius_error_mm=[0.0, 0.3], tip_offset_mm=[0.0, 0.5], joint_offset_deg=[0.0, 0.4])
    cfg = study.parse_config(raw, "x.toml")
    hand, scene, q0, chain = load_rolling_scene(SCENE, TIPS)
    prog = RollingProgram(cfg, study.cells(cfg)[0], hand, scene, q0, chain)
    plain = RollingProgram(study.parse_config(rolling_raw(), "x.toml"), study.cells(cfg)[0], hand, scene, q0, chain)
    assert prog.model_error and not plain.model_error
    rng = np.random.default_rng(7)
    T, B = 3, 2
    qpos = np.broadcast_to(q0, (B, T, q0.size)).copy()
    qvel = rng.normal(0, 0.3, (B, T, hand.model.nv))
    kin = jax.jit(jax.vmap(jax.vmap(hand.tip_kinematics)))
    P, V = kin(qpos, qvel)
    draw = jax.jit(jax.vmap(prog.model_draw, in_axes=(None, 0)))
    view = jax.jit(prog.model_view)  # one program (eager, every op compiles)
    log = dict(poses=P, twists=V, qpos=jnp.asarray(qpos), qvel=jnp.asarray(qvel))
    cell0 = dict(study.cells(cfg)[0])
    log["model_dir"], log["model_z"] = draw(traced(cell0, jnp.float64), jnp.arange(B))
    np.testing.assert_allclose(np.linalg.norm(log["model_dir"], axis=-1), 1.0, rtol=1e-12)
    tips0, P0, V0, off0 = view(traced(cell0, jnp.float64), log)
    np.testing.assert_allclose(P0, P, atol=1e-14)
    np.testing.assert_allclose(V0, V, atol=1e-14)
    assert np.all(np.asarray(off0) == 0) and [float(t.radius) for t in tips0] == [
        float(t.radius) for t in hand.surfaces
    ]
    assert plain.model_view(traced(cell0, jnp.float64), log)[3] is None

    lv = dict(cell0, tip_radius_error_mm=0.3, tip_offset_mm=0.5, joint_offset_deg=0.4)
    tips1, P1, V1, off = view(traced(lv, jnp.float64), log)
    for t, t0 in zip(tips1, hand.surfaces):
        assert float(t.radius) == pytest.approx(float(t0.radius) - 3e-4, abs=1e-15)
        np.testing.assert_array_equal(np.asarray(t.center), np.asarray(t0.center))
    np.testing.assert_allclose(np.linalg.norm(off, axis=-1), 5e-4, rtol=1e-12)
    _, adr = hand.offset_joints
    dq = np.deg2rad(0.4) * np.asarray(log["model_z"])  # (B, k)
    q_est = qpos.copy()
    q_est[:, :, adr] -= dq[:, None, :]
    Pq, Vq = kin(q_est, qvel)
    np.testing.assert_allclose(V1, Vq, atol=1e-14)  # spatial twists: the frame's move leaves them
    np.testing.assert_allclose(P1[..., :3, :3], Pq[..., :3, :3], atol=1e-14)
    x = rng.normal(0, 0.01, 3)
    world_est = np.einsum("btnij,j->btni", P1[..., :3, :3], x) + P1[..., :3, 3]
    world_true = np.einsum("btnij,bnj->btni", Pq[..., :3, :3], x + np.asarray(off)) + Pq[..., :3, 3]
    np.testing.assert_allclose(world_est, world_true, atol=1e-14)


@pytest.mark.skipif(SCALE < 2, reason="CONTACTJAX_TEST_SCALE >= 2: the smoother's program (about 3 min on one core)")
@pytest.mark.xdist_group("study_rolling")
@pytest.mark.timeout(1500)
def test_rolling_study_smoother_against_the_hand_models_error(tmp_path):
    """The smoother on exact 2 s logs given a wrong hand (one model error at a time): exact with
    the true model; a 0.3 mm tip-size error and 0.2 deg joint zeros cost tenths of a mm (the
    size of the error, as in the hand source), and the CSV's sensitivity is (error - floor) / level."""
    raw = rolling_raw(estimator=["smooth"], tip_radius_error_mm=[0.0, 0.3], joint_offset_deg=[0.0, 0.2])
    raw["study"]["model_errors"] = "one-at-a-time"
    cfg = study.parse_config(raw, "x.toml")
    out = str(tmp_path / "out")
    rows = study.run_study(cfg, out, log=lambda s: None)
    by = {(r["tip_radius_error_mm"], r["joint_offset_deg"]): r for r in rows}
    assert set(by) == {(0.0, 0.0), (0.3, 0.0), (0.0, 0.2)}
    floor, radius, joint = (by[k]["point_err_median_mm"] for k in ((0.0, 0.0), (0.3, 0.0), (0.0, 0.2)))
    assert floor < 0.01 and 0.05 < radius < 1.5 and 0.01 < joint < 2.0, (floor, radius, joint)
    import csv

    with open(os.path.join(out, "results.csv")) as f:
        got = {(float(r["tip_radius_error_mm"]), float(r["joint_offset_deg"])): r for r in csv.DictReader(f)}
    assert float(got[(0.3, 0.0)]["model_sensitivity"]) == pytest.approx((radius - floor) / 0.3, rel=1e-5)
