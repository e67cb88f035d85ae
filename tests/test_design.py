"""Probing-motion design: gradient of the criterion against finite differences, budget
invariance, and the CLI's designed-vs-random Monte-Carlo check."""

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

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
