"""The online observer (sec. 4) on exact rolling data from the kinematic simulator (the session's demo
run, conftest): NaN samples, the rolling prediction against the simulator, the error bars on
coarse noise, collinear contacts, float32/float64 cycles at the truth.  The reproduction itself:
test_reproduce.py; `contactjax track`: test_cli.py."""

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import full_tier

from contactjax import reproduce
from contactjax.observer import ObserverWeights, observer_init, observer_step, rolling_displacement
from contactjax.residual import closed_residual_given_w
from contactjax.solve import Status
from contactjax.spatial import matvec

ASSETS = os.path.join(os.path.dirname(__file__), "..", "assets")
DLR = os.path.join(ASSETS, "scenes/dlr3_sphere.xml")
TIPS = "f1_tip,f2_tip,f3_tip"
# one worker runs this file: the reproduction (simulator + batched observer, ~45 s of
# compilation) runs once, and the NaN test and the CLI share one compiled observer scan
pytestmark = pytest.mark.xdist_group("observer")


def wrap_deg(x):
    return np.degrees(np.angle(np.exp(1j * x)))


def test_rolling_prediction_matches_the_simulator(demo):
    """Montana's rolling kinematics with the true curvature predict the simulator's contact
    displacement on each tip over one 25 ms sample to first order in dt."""
    from contactjax.hands import Hand

    hand = Hand.from_mjcf(DLR, TIPS)
    sim, P, V = demo["paper"]["sim"], demo["poses"], demo["twists"]
    worst = 0.0
    for k in (60, 200, 470, 800, 1000):
        Vo = sim["object_twist"][k]
        for i, t in enumerate(hand.surfaces):
            a = jnp.asarray(sim["true_point_local"][k, i])
            om = matvec(jnp.asarray(P[k, i, :3, :3]).T, jnp.asarray(Vo[3:] - V[k, i, 3:]))
            d = np.asarray(rolling_displacement(t, a, om, 1 / 0.03, 0.025))
            pred = np.asarray(t.chart(a, jnp.asarray(d)))
            true = sim["true_point_local"][k + 1, i]
            moved = np.linalg.norm(true - sim["true_point_local"][k, i])
            assert moved > 1e-6
            worst = max(worst, np.linalg.norm(pred - true) / moved)
    assert worst < 0.05


def test_error_bars_hold_on_coarse_noise(demo):
    """The paper's 30 s motion with coarse joint noise (5e-4 rad, 1e-2 rad/s; fresh draws, four
    logs: the demo's batch shape, so its compiled observer runs them), started as the demo starts:
    after the first 5 s, >= 90 % of the true contacts lie in the 3-sigma region of the tangent-plane
    covariance.  With the relative angular velocity held exact in the prediction (before it was
    propagated) 63-76 % did (benchmarks/RESULTS.md, "track's error bars on noisy logs")."""
    from contactjax.hands import Hand

    hand = Hand.from_mjcf(DLR, TIPS)
    sim = demo["paper"]["sim"]
    rng = np.random.default_rng(int.from_bytes(os.urandom(4), "little"))
    qs = sim["qpos"][None] + 5e-4 * rng.normal(size=(4,) + sim["qpos"].shape)
    vs = sim["qvel"][None] + 1e-2 * rng.normal(size=(4,) + sim["qvel"].shape)
    B, T = qs.shape[:2]
    P, V = hand.log_kinematics(jnp.asarray(qs.reshape(B * T, -1)), jnp.asarray(vs.reshape(B * T, -1)))
    P, V = P.reshape((B, T) + P.shape[1:]), V.reshape((B, T) + V.shape[1:])
    u0 = jnp.broadcast_to(jnp.asarray(demo["paper"]["u0"]), (B,) + demo["paper"]["u0"].shape)
    est = jax.tree_util.tree_map(np.asarray, reproduce.batched_observer(hand.surfaces)(P, V, u0))
    err = (est.point - sim["true_point"][None])[:, 200:]
    C = np.linalg.pinv(est.point_cov[:, 200:], rcond=1e-9, hermitian=True)  # rank 2: the tangent plane
    d2 = np.einsum("btni,btnij,btnj->btn", err, C, err)
    assert (d2 < 11.83).mean() >= 0.9, (d2 < 11.83).mean()  # chi^2_2's 99.73 % quantile


def test_nan_samples_hold_the_estimate_and_recover(demo):
    """Samples with NaN poses or twists (and a NaN first sample) are skipped: no NaN anywhere,
    status NONFINITE_INPUT, the previous estimate repeated; the observer still converges."""
    from contactjax.hands import Hand

    hand = Hand.from_mjcf(DLR, TIPS)
    sim = demo["paper"]["sim"]
    P, V = demo["poses"].copy(), demo["twists"].copy()
    bad = [0, 300, 301, 302, 650]
    P[[0, 300, 650]] = np.nan
    V[[301, 302]] = np.inf
    u0 = demo["paper"]["u0"]
    # through the demo's compiled batch program (4 logs: this one and 3 clean copies)
    B = 4
    Pb = np.concatenate([P[None], np.repeat(demo["poses"][None], B - 1, 0)])
    Vb = np.concatenate([V[None], np.repeat(demo["twists"][None], B - 1, 0)])
    out = reproduce.batched_observer(hand.surfaces)(Pb, Vb, np.repeat(u0[None], B, 0))
    est = jax.tree_util.tree_map(lambda a: np.asarray(a)[0], out)
    clean = jax.tree_util.tree_map(lambda a: np.asarray(a)[1], out)
    np.testing.assert_array_equal(clean.u, demo["paper"]["est"].u)  # the batch members are independent
    for name, x in est._asdict().items():
        if name != "u_cov" and not name.startswith("runner_up"):  # an observer has no runner-up (NaN, inf)
            assert np.all(np.isfinite(x)), name
    assert set(np.flatnonzero(est.status == Status.NONFINITE_INPUT)) == set(bad)
    np.testing.assert_allclose(est.u[0], u0, atol=1e-12)  # before any data: the initial guess
    for k in (300, 301, 302, 650):
        np.testing.assert_array_equal(est.u[k], est.u[k - 1])
    assert np.max(np.abs(wrap_deg(est.u[-1] - sim["true_u"][-1]))) < 1.0


def test_collinear_contacts_are_flagged():
    """Three contacts on a line constrain the relative rotation about that line not at all."""
    p = jnp.array([[0.0, 0.0, 0.0], [0.03, 0.0, 0.0], [0.06, 0.0, 0.0]])
    V = jnp.zeros((3, 6))
    _, deficient = closed_residual_given_w(p, V, 0.03, jnp.zeros(3))
    assert bool(deficient)
    _, deficient = closed_residual_given_w(p.at[2, 1].set(0.02), V, 0.03, jnp.zeros(3))
    assert not bool(deficient)


@pytest.mark.parametrize("dtype", [jnp.float64, jnp.float32])
def test_observer_step_float32_at_the_truth(demo, dtype):
    """A cycle started at the truth (contacts and w) on exact data stays there, and the state
    and estimate keep the requested dtype."""
    from contactjax.hands import Hand

    hand = Hand.from_mjcf(DLR, TIPS)
    sim = demo["paper"]["sim"]
    k = 470
    P, V = jnp.asarray(demo["poses"][k], dtype), jnp.asarray(demo["twists"][k], dtype)
    w0 = sim["object_twist"][k, 3:] - demo["twists"][k, 0, 3:]  # the true relative angular velocity
    st = observer_init(hand.surfaces, jnp.asarray(sim["true_u"][k], dtype), P, ObserverWeights(init_std=1e-4), w0=w0)
    st2, est = jax.jit(lambda s, p, v: observer_step(hand.surfaces, s, p, v, 0.025))(st, P, V)
    assert est.point.dtype == dtype and st2.P.dtype == dtype
    assert int(est.status) == Status.CONVERGED
    tol = 1e-10 if dtype == jnp.float64 else 1e-6
    assert np.max(np.linalg.norm(np.asarray(est.point_local) - sim["true_point_local"][k], axis=-1)) < tol


@full_tier(
    "map_tips' regrouping equals the per-tip loop, both ways, in test_geometry; the rolling study's track "
    "(vectorize_tips=False) and every other track test (True) run the two programs"
)
def test_vectorized_tips_give_the_per_tip_observer(demo):
    """``vectorize_tips`` (like tips as one vmapped group) changes the program, not the numbers:
    every field of 40 observer cycles equals the per-tip program's to rounding, for tips whose
    like members are not adjacent (two spheres around an ellipsoid: a regrouped order)."""
    from contactjax.geometry import Ellipsoid
    from contactjax.hands import Hand
    from contactjax.observer import track

    tips = Hand.from_mjcf(DLR, TIPS).surfaces
    tips = (tips[0], Ellipsoid.create((0.012, 0.010, 0.011)), tips[2])
    P, V = demo["poses"][400:440].copy(), demo["twists"][400:440]
    P[7] = np.nan  # a skipped sample on the way
    u0 = demo["paper"]["sim"]["true_u"][400] + 0.05
    run = jax.jit(lambda p, v, u, vt: track(tips, p, v, init=u, vectorize_tips=vt), static_argnums=3)
    a, b = run(P, V, u0, True), run(P, V, u0, False)
    for name in a._fields:
        x, y = np.asarray(getattr(a, name)), np.asarray(getattr(b, name))
        np.testing.assert_allclose(x, y, rtol=1e-9, atol=1e-13, err_msg=name)
    assert np.all(np.asarray(a.status)[[7]] == Status.NONFINITE_INPUT)


@pytest.mark.parametrize("bad", ["no", 1, None])
def test_vectorize_tips_must_be_a_bool(bad):
    """A non-bool ``vectorize_tips`` (a typo'd string is truthy) is a ValueError naming it, from
    both entry points, before anything is traced."""
    from contactjax.geometry import Sphere
    from contactjax.observer import track

    tips = [Sphere.create(0.01)] * 3
    P = jnp.broadcast_to(jnp.eye(4), (2, 3, 4, 4))
    with pytest.raises(ValueError, match="vectorize_tips"):
        track(tips, P, jnp.zeros((2, 3, 6)), init=jnp.zeros((3, 2)), vectorize_tips=bad)
    with pytest.raises(ValueError, match="vectorize_tips"):
        observer_step(tips, None, P[0], jnp.zeros((3, 6)), 0.0, vectorize_tips=bad)


def test_model_sensitivity_against_re_tracking_with_a_wrong_model(demo):
    """track's model sensitivity (forward mode through the observer) against the observer re-run
    on a perturbed model, as a central difference: every tip grown and moved by fresh random
    amounts of ~10 um, two joints' zeros moved by ~0.1 mrad (poses from MuJoCo's kinematics at
    the offset angles); prediction and difference agree to 2 % of the largest shift.  The column
    of sample t uses samples <= t only (causal): other data after sample 20 leave the columns up
    to it as they are (the same compiled program)."""
    from contactjax.hands import Hand
    from contactjax.model_error import perturb_tips
    from contactjax.observer import model_sensitivity, track

    hand = Hand.from_mjcf(DLR, TIPS)
    sl = slice(400, 440)
    qpos, qvel = (np.asarray(demo["paper"]["sim"][k])[sl] for k in ("qpos", "qvel"))
    P, V = (jnp.asarray(x[sl]) for x in (demo["poses"], demo["twists"]))
    u0 = jnp.asarray(demo["paper"]["sim"]["true_u"][400])
    names, adr = hand.offset_joints
    jt = hand.joint_tangents(qpos, qvel)
    S = np.asarray(model_sensitivity(hand.surfaces, P, V, init=u0, joint_tangents=jt))
    n = 3
    assert S.shape == (40, n, 3, 4 * n + len(adr)) and np.all(np.isfinite(S))
    rng = np.random.default_rng()
    theta = np.zeros(S.shape[-1])
    theta[: 4 * n] = rng.uniform(-1e-5, 1e-5, size=4 * n)
    q_off = np.zeros(hand.nq)
    for j in rng.choice(len(adr), 2, replace=False):
        theta[4 * n + j] = rng.choice([-1, 1]) * rng.uniform(5e-5, 1e-4)
        q_off[adr[j]] = theta[4 * n + j]
    run = jax.jit(lambda tips, p, v: track(tips, p, v, init=u0).point)

    def shifted(sign):
        P2, V2 = hand.log_kinematics(jnp.asarray(qpos + sign * q_off), jnp.asarray(qvel))
        return np.asarray(run(perturb_tips(hand.surfaces, jnp.asarray(sign * theta)), P2, V2))

    moved = (shifted(1) - shifted(-1)) / 2
    pred = np.einsum("tnak,k->tna", S, theta)
    scale = np.abs(moved).max()
    assert scale > 1e-6, scale
    np.testing.assert_allclose(pred, moved, atol=0.02 * scale)
    later = np.asarray(model_sensitivity(hand.surfaces, P, V.at[21:].multiply(1.5), init=u0, joint_tangents=jt))
    np.testing.assert_array_equal(later[:21], S[:21])
    assert not np.allclose(later[21:], S[21:])
