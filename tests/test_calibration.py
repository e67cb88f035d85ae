"""Self-calibration (contactjax.calibration, logs.calibrate_logs): planted tip sizes, tip centres and
joint zeros recovered from exact rolling logs made with the true hand, the estimator given the
nominal one; the unidentified list; bad input."""

import dataclasses
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import full_tier

from contactjax import ModelUncertainty
from contactjax.hands import Hand
from contactjax.model_error import perturb_tips

DLR = os.path.join(os.path.dirname(__file__), "..", "assets", "scenes", "dlr3_sphere.xml")
TIPS = "f1_tip,f2_tip,f3_tip"
pytestmark = pytest.mark.xdist_group("calibrate")


def _true_logs(hand, theta, seconds, seeds, joint_offsets=None):
    """Exact rolling logs of the hand with its tips perturbed by theta (tips part) and, with
    ``joint_offsets`` (nq,), logged angles = true angles - offsets.  The first 4 samples are
    dropped (the keyframe touches the nominal tips; the simulator's stabilization closes the
    gap within an interval)."""
    from contactjax.sim.kinematic import RollingScene, rich_motion, simulate

    true = dataclasses.replace(hand, surfaces=perturb_tips(hand.surfaces, jnp.asarray(theta)), _mjx={})
    scene = RollingScene.from_hand(true)
    run = jax.jit(lambda q, mo: simulate(scene, q, mo, seconds))
    out = []
    for s in seeds:
        sim = jax.tree_util.tree_map(np.asarray, run(jnp.asarray(hand.model.key_qpos[0]), rich_motion(seconds, seed=s)))
        assert np.abs(sim["gap"][4:]).max() < 1e-7, np.abs(sim["gap"][4:]).max()
        q = sim["qpos"][4:] - (0.0 if joint_offsets is None else joint_offsets)
        out.append((q, sim["qvel"][4:], sim["time"][4:], sim["true_u"][4:], sim["true_point_local"][4:]))
    return out


@full_tier("the calibration program compiles for about 2 min; CI keeps the file round trip and bad input")
@pytest.mark.timeout(900)
def test_planted_tip_sizes_are_recovered():
    """Two exact 4 s rich logs of a hand whose tips are 0.3 mm larger (exact data: the noise model
    at a floor of 1e-5 rad/s): calibrate_logs (started from the true trajectories: the smoother's
    own start has its tests) recovers each size to 0.02 mm, identified (a posterior std below a
    tenth of its prior) with the truth within 3 of it, and the contacts under the calibrated model lie closer to
    the truth than the nominal model's smoother puts them."""
    from contactjax import smoother as SM
    from contactjax.logs import calibrate_logs

    hand = Hand.from_mjcf(DLR, TIPS)
    n = hand.n
    theta = np.zeros(4 * n)
    theta[:n] = np.random.default_rng().uniform(0.2e-3, 0.4e-3, size=n)
    logs = _true_logs(hand, theta, 4.0, seeds=(31, 32))
    cal = calibrate_logs(
        hand,
        [(q, v, t) for q, v, t, _, _ in logs],
        params=("radius",),
        model_std=ModelUncertainty(1e-3, 1e-3, 0.0),
        qvel_std=1e-5,
        init=[u for *_, u, _ in logs],
    )
    r = cal.result
    got, sd = np.asarray(r.theta), np.asarray(r.std)
    assert np.asarray(r.estimated)[:n].all() and cal.unidentified() == [], cal.unidentified()
    assert np.abs(got[:n] - theta[:n]).max() < 2e-5, (got[:n], theta[:n])
    assert np.all(sd[:n] <= 0.1e-3) and np.all(np.abs(got[:n] - theta[:n]) < 3 * sd[:n]), sd[:n]
    assert np.all(got[n:] == 0)  # not asked for: the model's value
    assert cal.names[0] == "f1_tip.radius" and cal.names[n] == "f1_tip.offset.x"
    assert int(r.status) == 0
    q, v, t, u, truth = logs[0]
    P, V = hand.log_kinematics(jnp.asarray(q), jnp.asarray(v))
    cov = SM.twist_covariance(hand, jnp.asarray(q), 1e-5)
    nominal = SM.smooth(hand.surfaces, P, V, jnp.asarray(t), init=jnp.asarray(u), twist_cov=cov)
    e_nom = np.median(np.linalg.norm(np.asarray(nominal.point_local) - truth, axis=-1))
    e_cal = np.median(np.linalg.norm(np.asarray(r.logs.point_local[0]) - truth, axis=-1))
    assert e_cal < 0.25 * e_nom, (e_cal, e_nom)


def test_bad_calibration_input_names_the_argument():
    from contactjax.logs import calibrate_logs

    hand = Hand.from_mjcf(DLR, TIPS)
    q = np.tile(hand.model.key_qpos[0], (10, 1))
    v = np.zeros((10, hand.nv))
    with pytest.raises(ValueError, match="params"):
        calibrate_logs(hand, [(q, v, None)], params=("radius", "links"))
    with pytest.raises(ValueError, match="model_std"):
        calibrate_logs(hand, [(q, v, None)], model_std=ModelUncertainty(0.0, 1e-3, 1e-2))
    with pytest.raises(ValueError, match=r"logs\[0\]"):
        calibrate_logs(hand, [(q[:, :3], v, None)])
    bad = q.copy()
    bad[3, 0] = np.nan
    with pytest.raises(ValueError, match=r"logs\[0\].*finite"):
        calibrate_logs(hand, [(bad, v, None)])
    with pytest.raises(ValueError, match="segment"):
        calibrate_logs(hand, [(q, v, None)], segment=20)
    # the engine's joints: (kinematics, qpos, qvel, addresses), each checked before anything runs
    from contactjax.calibration import calibrate

    n, (_, adr) = hand.n, hand.offset_joints
    P, V = hand.log_kinematics(jnp.asarray(q), jnp.asarray(v))
    args = (hand.surfaces, P[None], V[None], jnp.arange(10.0)[None] * 0.025)
    kw = dict(init=np.zeros((1, 10, n, 2)), prior_std=np.full(4 * n + len(adr), 1e-3))
    Q, W = q[None], v[None]
    for joints, needle in [
        ((hand.kinematics(), Q, W), "joints: expected"),
        ((None, Q, W, adr), "joints: the kinematics must be a function"),
        ((hand.kinematics(), Q[:, :5], W, adr), r"joints: expected qpos \(1, 10, nq\)"),
        ((hand.kinematics(), Q, W, [adr[0], adr[0]]), "joints: expected distinct qpos addresses"),
        ((hand.kinematics(), Q, W, [hand.nq]), "joints: expected distinct qpos addresses"),
    ]:
        with pytest.raises(ValueError, match=needle):
            calibrate(*args, joints=joints, **kw)
    assert hand.kinematics() is hand.kinematics()  # one object per hand: the jit cache holds


@full_tier("planted joint zeros with tips, 4 logs; CI keeps the tip-size recovery")
@pytest.mark.timeout(1800)
def test_planted_joint_zeros_and_tips_are_recovered():
    """Four exact 3 s rich logs, tips off by 0.3 mm and every joint's zero off by N(0, 0.3 deg):
    every parameter reported as estimated lies within 3 of its std of the truth, and every one
    listed as unidentified reports its prior std."""
    from contactjax.logs import calibrate_logs

    hand = Hand.from_mjcf(DLR, TIPS)
    n = hand.n
    names, adr = hand.offset_joints
    rng = np.random.default_rng()
    theta = np.zeros(4 * n + len(adr))
    theta[:n] = 3e-4
    d = rng.normal(size=(n, 3))
    theta[n : 4 * n] = (3e-4 * d / np.linalg.norm(d, axis=1, keepdims=True)).ravel()
    theta[4 * n :] = np.radians(0.3) * rng.normal(size=len(adr))
    q_off = np.zeros(hand.nq)
    q_off[adr] = theta[4 * n :]
    logs = _true_logs(hand, theta[: 4 * n], 3.0, seeds=(41, 42, 43, 44), joint_offsets=q_off)
    cal = calibrate_logs(
        hand,
        [(q, v, t) for q, v, t, _, _ in logs],
        model_std=ModelUncertainty(1e-3, 1e-3, np.radians(1.0)),
        qvel_std=1e-5,
        init=[u for *_, u, _ in logs],
    )
    r = cal.result
    est, lost = np.asarray(r.estimated), np.asarray(r.unidentified)
    got, sd, prior = np.asarray(r.theta), np.asarray(r.std), np.asarray(r.prior_std)
    bad = est & (np.abs(got - theta) > 3 * sd)
    assert not bad.any(), [(cal.names[i], got[i], theta[i], sd[i]) for i in np.flatnonzero(bad)]
    np.testing.assert_array_equal(sd[lost], prior[lost])
    assert est.sum() >= n, cal.unidentified()


def test_calibration_file_round_trip(tmp_path):
    """calibration_dict -> save_calibration -> load_calibration gives back every parameter (tip
    sizes through radius_scale), and the schema's keys are there."""
    import json

    from contactjax.calibration import Calibrated
    from contactjax.io import calibration_dict, load_calibration, save_calibration
    from contactjax.logs import LogCalibration

    hand = Hand.from_mjcf(DLR, TIPS)
    names_j, _ = hand.offset_joints
    K = 4 * hand.n + len(names_j)
    rng = np.random.default_rng()
    theta = rng.normal(size=K) * 1e-4
    est = np.ones(K, bool)
    lost = np.zeros(K, bool)
    lost[hand.n + 3 : hand.n + 6] = True  # f2_tip's offset
    cov = np.diag(np.where(lost, 1e-3, 1e-5) ** 2)
    cov[hand.n + 3, hand.n + 4] = cov[hand.n + 4, hand.n + 3] = -0.9e-6  # f2 offset x against y
    r = Calibrated(theta, np.full(K, 1e-5), np.full(K, 1e-3), est & ~lost, lost, cov, None, 1.0, 10.0, 5, 0)
    names = tuple(
        [f"{t}.radius" for t in hand.tip_names] + [f"{t}.offset.{c}" for t in hand.tip_names for c in "xyz"]
    ) + tuple(names_j)
    cal = LogCalibration(r, names, ((0, 0, 10),))
    d = calibration_dict(cal, hand, ["a.npz"], DLR)
    assert d["unidentified"] == ["f2_tip.offset"] and d["schema"] == 1 and set(d["tips"]) == set(hand.tip_names)
    assert d["reasons"] == {
        "f2_tip.offset": "posterior std 1 mm, 1.00 of the prior's; correlation -0.90 with f2_tip.offset.y"
    }, d["reasons"]
    assert set(d["joints"]) == set(names_j) and d["status"] == "converged"
    f = tmp_path / "cal.json"
    save_calibration(f, d)
    json.loads(f.read_text())
    np.testing.assert_allclose(load_calibration(str(f), hand), theta, rtol=1e-12, atol=1e-18)


@pytest.mark.parametrize(
    "extra, needle",
    [
        (["--out-model", "corrected.txt"], "--out-model: expected an .xml"),
        (["--out-model", "/nonexistent/dir/c.xml"], "--out-model: folder does not exist"),
    ],
)
def test_calibrate_out_model_bad_input_fails_before_the_run(tmp_path, capsys, monkeypatch, extra, needle):
    """calibrate's --out-model: a bad name fails at once (one line naming it, exit 2, nothing
    written), before any log is read or anything compiled."""
    from contactjax.cli import main

    monkeypatch.chdir(tmp_path)
    argv = ["calibrate", DLR, "missing_log.npz", "--tips", TIPS, "--out", "cal.json", *extra]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and needle in err, err
    assert os.listdir(tmp_path) == []


def test_calibrate_out_model_refuses_mesh_growth_before_the_run(tmp_path, capsys):
    """A mesh tip's size has no MJCF form: with radius among --params, --out-model is refused
    before the (minutes-long) calibration runs."""
    from contactjax.cli import main

    model = os.path.join(os.path.dirname(__file__), "..", "assets", "hands", "menagerie3", "menagerie3.xml")
    out = str(tmp_path / "cal.json")
    argv = ["calibrate", model, "missing_log.npz", "--tips", "ff_tip,mf_tip,th_tip", "--out", out]
    assert main([*argv, "--out-model", str(tmp_path / "c.xml")]) == 2
    err = capsys.readouterr().err.strip()
    assert "--out-model: tips th_tip are meshes" in err and "\n" not in err, err
    assert os.listdir(tmp_path) == []


@full_tier("the CLI's calibration compiles the no-guess smoother and the calibration program (about 4 min)")
@pytest.mark.timeout(1200)
def test_calibrate_cli_end_to_end(tmp_path, capsys):
    """`contactjax calibrate` on two exact 2 s logs of a hand whose tips are 0.3 mm larger and
    moved 0.3 mm, every tip parameter asked for, the smoother's no-guess start: it converges (exit
    0), writes a file that load_calibration accepts, lists what the short logs do not inform with
    a reason for each (printed and in the file), and the corrected MJCF."""
    import json

    from contactjax.cli import main
    from contactjax.io import load_calibration

    hand = Hand.from_mjcf(DLR, TIPS)
    n = hand.n
    rng = np.random.default_rng()
    theta = np.zeros(4 * n)
    theta[:n] = 3e-4
    d = rng.normal(size=(n, 3))
    theta[n:] = (3e-4 * d / np.linalg.norm(d, axis=1, keepdims=True)).ravel()
    paths = []
    for j, (q, v, t, _, _) in enumerate(_true_logs(hand, theta, 2.0, seeds=(51, 52))):
        paths.append(str(tmp_path / f"log{j}.npz"))
        np.savez(paths[-1], qpos=q, qvel=v, time=t)
    out, xml = tmp_path / "cal.json", tmp_path / "corrected.xml"
    argv = ["calibrate", DLR, *paths, "--tips", TIPS, "--params", "radius,offset", "--qvel-std", "1e-5"]
    rc = main([*argv, "--out", str(out)])
    printed = capsys.readouterr().out
    assert rc == 0, printed
    d = json.loads(out.read_text())
    assert d["status"] == "converged" and d["cost"] < 2 * d["dof"], (d["status"], d["cost"], d["dof"])
    assert set(d["reasons"]) == set(d["unidentified"]), d["reasons"]
    for key in d["unidentified"]:
        assert f"    {key}: posterior std" in printed, printed
    got = load_calibration(str(out), hand)
    assert np.all(np.isfinite(got)) and np.all(got[4 * n :] == 0)
    # offsets only (a sphere's growth has an MJCF form too; the mesh refusal has its own test)
    assert main([*argv, "--out", str(tmp_path / "cal2.json"), "--out-model", str(xml)]) == 0
    assert xml.exists() and "f1_tip" in xml.read_text()


# --- probing logs (calibration.calibrate_probing) ---------------------------------------------


def _planted(hand, rng, kinds, size=0.5e-3):
    """theta (KINDS order) with every tip's size off by U(-size, size), every centre moved by size
    in a random direction and every joint's zero off by N(0, 0.5 deg), for the kinds asked."""
    n, (_, adr) = hand.n, hand.offset_joints
    theta = np.zeros(4 * n + len(adr))
    if "radius" in kinds:
        theta[:n] = rng.uniform(-size, size, n)
    if "offset" in kinds:
        d = rng.normal(size=(n, 3))
        theta[n : 4 * n] = (size * d / np.linalg.norm(d, axis=1, keepdims=True)).ravel()
    if "joint" in kinds:
        theta[4 * n :] = np.radians(0.5) * rng.normal(size=len(adr))
    return theta


@pytest.mark.timeout(600)
def test_probing_logs_recover_planted_tips():
    """Five exact probing logs (10 test motions each) at fresh random grasps, made by a hand whose
    tips are off the model by up to 0.5 mm in size and 0.5 mm in centre: calibrate_probing, given
    the nominal tips and a start at the nominal tips' nearest points, recovers every size and
    centre component to 0.5 um and every world contact to 0.05 um, converged, none unidentified.
    (A vague prior, 10 mm: the MAP's pull toward the model, (posterior / prior std)^2 of the
    error, is then far below the tolerance; at a 1 mm prior it is about a micrometre.)"""
    from contactjax import smoother as SM
    from contactjax.calibration import calibrate_probing
    from contactjax.sim.probing import planted_probing_logs

    hand = Hand.from_mjcf(DLR, TIPS)
    n = hand.n
    seed = int(np.random.default_rng().integers(1 << 20))
    theta = _planted(hand, np.random.default_rng(seed), ("radius", "offset"))
    logs = planted_probing_logs(hand, theta, 5, 10, seed=seed)
    P, V = zip(*[hand.log_kinematics(jnp.asarray(g["qpos"]), jnp.asarray(g["qvel"])) for g in logs])
    near = lambda t, s: np.asarray(t.to_u(t.project(jnp.asarray(s))))  # noqa: E731
    init = np.stack([[near(t, s) for t, s in zip(hand.surfaces, g["true_point_local"])] for g in logs])
    # exact data: the noise model at a floor (what is identified is relative to it)
    tc = jnp.stack([SM.twist_covariance(hand, jnp.asarray(g["qpos"]), 1e-5) for g in logs])
    cal = calibrate_probing(
        hand.surfaces, jnp.stack(P), jnp.stack(V), init=init, prior_std=np.full(4 * n, 1e-2), twist_cov=tc
    )
    assert int(cal.status) == 0 and not np.asarray(cal.unidentified).any() and np.asarray(cal.estimated).all()
    np.testing.assert_allclose(np.asarray(cal.theta), theta[: 4 * n], atol=5e-7, err_msg=f"seed {seed}")
    world = np.linalg.norm(np.asarray(cal.logs.point) - np.stack([g["true_point"] for g in logs]), axis=-1)
    assert world.max() < 5e-8, (seed, world.max())
    # the exact data fit far inside the noise model's 1e-5 rad/s: chi-square well below its dof
    assert float(cal.cost) < 0.01 * float(cal.dof) and np.all(np.isfinite(np.asarray(cal.logs.point_cov)))


@full_tier("the joints' program compiles for about 2 min; CI keeps the tips' recovery from probing logs")
@pytest.mark.timeout(1800)
def test_probing_logs_recover_planted_joint_zeros_and_name_what_they_cannot():
    """Six exact probing logs (12 motions each), tips and every joint zero planted, through
    calibrate_logs(probing=True) from identify's global search under the nominal model: each
    finger's distal (DIP) zero and its tip's centre along the distal link move the contact alike,
    so they are listed unidentified with that trade-off as the reason; every other parameter lies
    within 0.01 mm / 0.01 deg of the truth, and every world contact within 1 um."""
    from contactjax.logs import calibrate_logs
    from contactjax.sim.probing import planted_probing_logs

    hand = Hand.from_mjcf(DLR, TIPS)
    n, (names_j, _) = hand.n, hand.offset_joints
    theta = _planted(hand, np.random.default_rng(0), ("radius", "offset", "joint"))
    logs = planted_probing_logs(hand, theta, 6, 12, seed=1)
    cal = calibrate_logs(
        hand,
        [(g["qpos"], g["qvel"], None) for g in logs],
        probing=True,
        qvel_std=1e-5,
        model_std=ModelUncertainty(1e-3, 1e-3, np.radians(1.0)),
        max_iter=60,
    )
    r = cal.result
    assert int(r.status) == 0
    lost = set(cal.unidentified())
    dips = {nm for nm in names_j if nm.endswith("dip")}
    assert dips <= lost and lost <= dips | {f"{t}.offset" for t in TIPS.split(",")}, lost
    why = cal.reasons()
    assert all("correlation" in why[d] and "offset" in why[d] for d in dips), why
    est = np.asarray(r.estimated)
    tol = np.where(np.arange(theta.size) < 4 * n, 1e-5, np.radians(0.01))
    err = np.abs(np.asarray(r.theta) - theta)
    assert est.sum() >= theta.size - 2 * n and np.all(err[est] < tol[est]), [
        (nm, e) for nm, e, ok in zip(cal.names, err, est) if ok and e >= tol[list(cal.names).index(nm)]
    ]
    world = np.linalg.norm(np.asarray(r.logs.point) - np.stack([g["true_point"] for g in logs]), axis=-1)
    assert world.max() < 1e-6, world.max()


def test_probing_calibration_bad_input_names_the_argument():
    from contactjax.calibration import calibrate_probing

    hand = Hand.from_mjcf(DLR, TIPS)
    n = hand.n
    P = jnp.broadcast_to(jnp.eye(4), (2, 5, n, 4, 4))
    V = jnp.zeros((2, 5, n, 6))
    kw = dict(init=np.zeros((2, n, 2)), prior_std=np.full(4 * n, 1e-3))
    for call, needle in [
        (lambda: calibrate_probing(hand.surfaces, P[:, :1], V[:, :1], **kw), "m >= 2"),
        (lambda: calibrate_probing(hand.surfaces, P, V[..., :5], **kw), "twists"),
        (lambda: calibrate_probing(hand.surfaces[:2], P, V, **kw), "tips"),
        (lambda: calibrate_probing(hand.surfaces, P, V, init=np.zeros((3, n, 2)), prior_std=kw["prior_std"]), "init"),
        (lambda: calibrate_probing(hand.surfaces, P, V, init=kw["init"], prior_std=np.full(3, 1e-3)), "prior_std"),
        (lambda: calibrate_probing(hand.surfaces, P, V, twist_cov=np.zeros((2, 5, n, 6)), **kw), "twist_cov"),
        (lambda: calibrate_probing(hand.surfaces, P, V, max_iter=0, **kw), "max_iter"),
    ]:
        with pytest.raises(ValueError, match=needle):
            call()


@full_tier("the CLI's probing calibration compiles identify's global search and the solve (about 1 min)")
@pytest.mark.timeout(1200)
def test_calibrate_cli_probing_logs(tmp_path, capsys):
    """`contactjax calibrate --probing` on five exact probing logs of a hand whose tips are off by
    up to 0.5 mm: exit 0, the tips' sizes and centres in the file within 0.01 mm of the truth
    (or listed unidentified), the joints not estimated; the printed line names the probing logs."""
    import json

    from contactjax.cli import main
    from contactjax.io import load_calibration
    from contactjax.sim.probing import planted_probing_logs

    hand = Hand.from_mjcf(DLR, TIPS)
    n = hand.n
    theta = _planted(hand, np.random.default_rng(4), ("radius", "offset"))
    paths = []
    for j, g in enumerate(planted_probing_logs(hand, theta, 5, 12, seed=9)):
        paths.append(str(tmp_path / f"probe{j}.npz"))
        np.savez(paths[-1], qpos=g["qpos"], qvel=g["qvel"], time=g["time"])
    out = tmp_path / "cal.json"
    argv = ["calibrate", DLR, *paths, "--tips", TIPS, "--probing", "--params", "radius,offset", "--qvel-std", "1e-5"]
    rc = main([*argv, "--out", str(out)])
    printed = capsys.readouterr().out
    assert rc == 0 and "5 probing log(s)" in printed and "5 probing window(s) of 12 samples" in printed, printed
    d = json.loads(out.read_text())
    assert d["status"] == "converged", d
    got = load_calibration(str(out), hand)
    lost = set(d["unidentified"])
    for i, t in enumerate(TIPS.split(",")):
        if f"{t}.radius" not in lost:
            assert abs(got[i] - theta[i]) < 1e-5, (t, got[i], theta[i])
        if f"{t}.offset" not in lost:
            np.testing.assert_allclose(got[n + 3 * i : n + 3 * i + 3], theta[n + 3 * i : n + 3 * i + 3], atol=1e-5)
    assert np.all(got[4 * n :] == 0)
