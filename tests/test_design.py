"""Probing-motion design: gradient of the criterion against finite differences, budget
invariance, and the CLI's designed-vs-random Monte-Carlo check."""

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import full_tier

from contactjax import design
from contactjax.cli import main
from contactjax.sim.grasps import load_hand_grasp

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCENE = os.path.join(ROOT, "assets", "scenes", "dlr3_sphere.xml")
TIPS = "f1_tip,f2_tip,f3_tip"
pytestmark = pytest.mark.xdist_group("design")


@pytest.fixture(scope="module")
def problem():
    hand, setup, s0 = load_hand_grasp(SCENE, TIPS)
    spec = design.DesignSpec(m=6)
    G = design.design_grasps(hand, setup, s0, spec, jax.random.PRNGKey(0), 8)
    f, vg = design.criterion_functions(hand, setup, spec)
    return hand, setup, s0, spec, G, f, vg


def test_criterion_gradient_matches_finite_differences(problem):
    hand, setup, s0, spec, G, f, vg = problem
    rng = np.random.default_rng(int.from_bytes(os.urandom(4), "little"))  # fresh inputs every run
    x = jnp.asarray(rng.normal(size=(spec.m, 6)))
    v, g = vg(x, G)
    assert np.isfinite(float(v)) and np.all(np.isfinite(np.asarray(g)))
    for _ in range(2):
        d = jnp.asarray(rng.normal(size=x.shape))
        h = 1e-5
        fd = (float(f(x + h * d, G)) - float(f(x - h * d, G))) / (2 * h)
        an = float(jnp.sum(g * d))
        assert abs(fd - an) <= 1e-5 * max(1.0, abs(an)), (fd, an)


def test_criterion_is_budget_invariant_and_prefers_information(problem):
    hand, setup, s0, spec, G, f, vg = problem
    x = design.random_motions(jax.random.PRNGKey(3), spec.m)
    assert abs(float(f(3.0 * x, G)) - float(f(x, G))) < 1e-9  # every motion is scaled to the budget
    # repeating one motion m times carries the information of one direction only: worse
    rep = jnp.broadcast_to(x[:1], x.shape)
    assert float(f(rep, G)) > float(f(x, G)) + 1.0


def test_design_cli_beats_random_motions(tmp_path, capsys):
    out = str(tmp_path / "d.npz")
    args = [
        "design",
        "--scene",
        SCENE,
        "--tips",
        TIPS,
        "--grasps",
        "8",
        "--max-iter",
        "60",
        "--restarts",
        "1",
        "--eval-grasps",
        "64",
        "--out",
        out,
    ]
    assert main(args) == 0
    text = capsys.readouterr().out
    with np.load(out) as z:
        assert z["motion"].shape == (6, 6) and z["qvel"].shape[0] == 6 and z["object_twist"].shape == (6, 6)
        assert z["history"][0, -1] < z["criterion_random"][0] - 1.0  # the optimiser improved on its random start
        assert float(z["ratio"]) > 1.5, text  # lower median contact error than random motions of the same budget
        assert z["eval_err_designed"].shape == (64, 3) and np.isfinite(z["eval_err_designed"]).all()
        chain = [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11]  # the finger joints (the object's free joint is held)
        assert np.sqrt(np.mean(z["qvel"][:, chain] ** 2)) == pytest.approx(0.2, rel=1e-9)  # the RMS budget
        assert np.abs(z["qvel"][:, 12:]).max() == 0.0
    assert os.path.isfile(str(tmp_path / "d_report.png"))
    assert "median error ratio" in text


# --- motions designed for self-calibration ------------------------------------------------------------


@pytest.fixture(scope="module")
def calibration_problem():
    hand, setup, s0 = load_hand_grasp(SCENE, TIPS)
    spec = design.DesignSpec(m=4, target="calibration", point_jitter_deg=40.0, logs=8)
    G = design.design_grasps(hand, setup, s0, spec, jax.random.PRNGKey(0), 3)
    return hand, setup, s0, spec, G, design.calibration_grasps(hand, setup, G, spec)


def test_calibration_information_matches_the_exact_kinematics(calibration_problem):
    """The criterion's information (per-grasp tensors: first-order joint offsets, one whitening
    for every sample) against the Schur complement of the probing residual itself, with the tips'
    poses and twists from MJX at the logged angles plus the offsets and each sample's whitening
    from its own twists; its Jacobians by central differences (an independent path)."""
    from contactjax.calibration import probing_residual, probing_whitening
    from contactjax.model_error import perturb_tips
    from contactjax.sim.probing import tip_jacobians

    hand, setup, s0, spec, G, CG = calibration_problem
    rng = np.random.default_rng(int.from_bytes(os.urandom(4), "little"))
    i = int(rng.integers(G.q.shape[0]))
    g, cg = (jax.tree_util.tree_map(lambda a: a[i], t) for t in (G, CG))
    x = jnp.asarray(rng.normal(size=(spec.m, 6)))
    F, qvel = design.calibration_information(hand, setup, cg, x, spec)
    n, (_, adr) = hand.n, hand.offset_joints
    K = 4 * n + len(adr)
    assert F.shape == (K, K)
    kin = hand.kinematics()
    anchors = tuple(t.anchor_from_point(g.s_true[j]) for j, t in enumerate(g.tips))
    Q = jnp.broadcast_to(g.q, (spec.m, hand.nq))
    P0, V0 = kin(Q, qvel)
    J = tip_jacobians(hand, g.q)[1]
    S = jnp.broadcast_to(spec.qvel_std**2 * jnp.einsum("niv,njv->nij", J, J), (spec.m, n, 6, 6))
    ell, Linv = probing_whitening(g.tips, P0, V0, S, anchors, 0.0)

    @jax.jit
    def r(z):  # z = (delta (2n), theta (K)): the log's whitened residual
        P, V = kin(Q.at[:, jnp.asarray(adr)].add(z[2 * n :][4 * n :]), qvel)
        return probing_residual(perturb_tips(g.tips, z[2 * n :]), P, V, ell, Linv, anchors, z[: 2 * n].reshape(n, 2))

    h = 1e-6
    E = np.eye(2 * n + K)
    Jz = np.stack([(np.asarray(r(jnp.asarray(h * e))) - np.asarray(r(jnp.asarray(-h * e)))) / (2 * h) for e in E], 1)
    Jd, Jt = Jz[:, : 2 * n], Jz[:, 2 * n :]
    B = Jd.T @ Jt
    Fo = Jt.T @ Jt - B.T @ np.linalg.solve(Jd.T @ Jd, B)
    assert np.abs(np.asarray(F) - Fo).max() <= 1e-5 * np.abs(Fo).max(), np.abs(np.asarray(F) - Fo).max()
    chain = np.asarray(setup.chain_dofs)
    assert np.sqrt(np.mean(np.asarray(qvel)[:, chain] ** 2)) == pytest.approx(spec.joint_speed, rel=1e-9)


def test_calibration_criterion_gradient_budget_and_design(calibration_problem):
    hand, setup, s0, spec, G, CG = calibration_problem
    f, vg = design.criterion_functions(hand, setup, spec)
    rng = np.random.default_rng(int.from_bytes(os.urandom(4), "little"))
    x = jnp.asarray(rng.normal(size=(spec.m, 6)))
    v, g = vg(x, CG)
    assert np.isfinite(float(v)) and np.all(np.isfinite(np.asarray(g)))
    d = jnp.asarray(rng.normal(size=x.shape))
    h = 1e-5
    fd = (float(f(x + h * d, CG)) - float(f(x - h * d, CG))) / (2 * h)
    assert abs(fd - float(jnp.sum(g * d))) <= 1e-5 * max(1.0, abs(fd)), (fd, float(jnp.sum(g * d)))
    assert abs(float(f(3.0 * x, CG)) - float(v)) < 1e-9  # every motion is scaled to the budget
    # the prior bounds the criterion: log trace of the normalized posterior <= log K (no data)
    prior, free = design.calibration_prior(hand, spec)
    assert float(v) < np.log(free.sum())
    res = design.design(hand, setup, s0, spec, grasps=3, max_iter=40, restarts=1, seed=1)
    assert res["history"][0, -1] < res["criterion_random"][0] - 0.05, res["history"][0, [0, -1]]


def test_choose_calibration_grasps(calibration_problem):
    """The logs' grasps chosen greedily from a pool, the motion refined for them: the chosen set's
    criterion is below the pool's mean at the start motion; a bad pool or target is refused."""
    hand, setup, s0, spec, G, CG = calibration_problem
    spec2 = spec._replace(logs=2)
    x = design.random_motions(jax.random.PRNGKey(4), spec.m)
    ch = design.choose_calibration_grasps(hand, setup, s0, spec2, x, pool=3, rounds=1, max_iter=10)
    assert ch["grasps"].q.shape == (2, hand.nq) and ch["grasps"].s_true.shape == (2, hand.n, 3)
    assert len(set(ch["index"].tolist())) == 2 and ch["x"].shape == (spec.m, 6)
    assert np.isfinite(ch["criterion"]).all() and ch["criterion"][-1] < ch["criterion_pool"], ch
    with pytest.raises(ValueError, match="pool"):
        design.choose_calibration_grasps(hand, setup, s0, spec2, x, pool=1)
    with pytest.raises(ValueError, match="target"):
        design.choose_calibration_grasps(hand, setup, s0, spec2._replace(target="contacts"), x)


@pytest.mark.parametrize(
    "change, match",
    [
        (dict(target="contact"), "target"),
        (dict(params=("radius", "size")), "params"),
        (dict(params=()), "params"),
        (dict(model_std=(5e-4, -1e-4, 0.01)), "model_std"),
        (dict(model_std=(0.0, 5e-4, 0.01)), "model_std"),
        (dict(qvel_std=0.0), "qvel_std"),
        (dict(logs=0), "logs"),
    ],
)
def test_calibration_spec_errors_name_the_field(calibration_problem, change, match):
    hand, setup, s0, spec, _, _ = calibration_problem
    with pytest.raises(ValueError, match=match):
        design.design(hand, setup, s0, spec._replace(**change), grasps=2, max_iter=1, restarts=1)


@pytest.mark.parametrize(
    "trials",
    [
        0,
        pytest.param(
            3, marks=full_tier("CI runs the design; evaluate_calibration's calibrate_probing in test_calibration")
        ),
    ],
)
def test_design_cli_for_calibration(tmp_path, capsys, trials):
    """``contactjax design --target calibration``: the criterion improves on random motions; with
    --eval-trials, the Monte-Carlo check calibrates held-out hands with both arms (the designed
    arm's median error no larger than random's: the linearised gain is 1.1-1.6x, RESULTS.md)."""
    out = str(tmp_path / "d.npz")
    args = ["design", "--scene", SCENE, "--tips", TIPS, "--target", "calibration", "--m", "4", "--logs", "3",
            "--grasps", "3", "--max-iter", "40", "--restarts", "1", "--choose-grasps", "3",
            "--model-std", "radius=0.5mm,offset=0.5mm,joint=0.5deg", "--eval-trials", str(trials),
            "--out", out]  # fmt: skip
    assert main(args) == 0
    text = capsys.readouterr().out
    assert "for calibration of radius,offset,joint from 3 probing logs" in text and "3 chosen of 3" in text
    with np.load(out) as z:
        assert z["motion"].shape == (4, 6) and str(z["target"]) == "calibration"
        assert z["grasp_qpos"].shape[0] == 3 and z["grasp_points_local"].shape == (3, 3, 3)
        assert z["history"][0, -1] < z["criterion_random"][0], text
        if trials:
            K = z["eval_prior"].shape[0]
            assert z["eval_err_designed"].shape == (trials, K) and np.isfinite(z["eval_err_designed"]).all()
            assert float(z["ratio"]) > 0.9, text
    assert os.path.isfile(str(tmp_path / "d_report.png"))


def test_design_cli_calibration_bad_input(tmp_path, capsys):
    base = ["design", "--scene", SCENE, "--tips", TIPS, "--out", str(tmp_path / "d.npz")]
    for extra, needle in [
        (["--target", "joints"], "--target"),
        (["--target", "calibration", "--params", "radius,size"], "--params"),
        (["--target", "calibration", "--model-std", "radius=0.5"], "--model-std"),
        (["--target", "calibration", "--logs", "0"], "--logs"),
        (["--target", "calibration", "--criterion", "d"], "--criterion"),
        (["--target", "calibration", "--logs", "4", "--choose-grasps", "2"], "--choose-grasps"),
        (["--choose-grasps", "8"], "--choose-grasps"),
    ]:
        assert main(base + extra) == 2, extra
        err = capsys.readouterr().err
        assert needle in err and len(err.strip().splitlines()) == 1, (extra, err)
    assert not os.path.exists(tmp_path / "d.npz")
