"""The online observer (sec. 4) on exact rolling data from the kinematic simulator: the demo's
reproduction (convergence from the paper's 33 deg start, tracking through rolling), NaN samples,
the rolling prediction against the simulator, and `contactjax track`."""

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from contactjax import reproduce
from contactjax.cli import main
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


@pytest.fixture(scope="module")
def res():
    return reproduce.run(noise_seeds=1)


def test_reproduction_converges_and_tracks_rolling(res, tmp_path):
    """The paper's scenario, noise-free: from finger 2's latitude 16 deg off (33 deg), every
    parameter of every finger ends within 1 deg (the issue's target; the paper: 5-7 and ~20 deg)
    while the contacts roll over 10-30 deg of latitude on the tips."""
    sim, err = res["paper"]["sim"], res["paper"]["err"]
    lat = np.degrees(sim["true_u"][:, :, 1])
    assert np.all(lat.max(0) - lat.min(0) > 5.0)  # the contacts really move: tracking is tested
    assert abs(err[0, 1, 1] - (33.0 - lat[0, 1])) < 1e-6  # the offset start
    assert np.max(np.abs(err[-1])) < 1.0
    assert np.max(np.abs(err[-400:])) < 1.0  # ... and stays there through the last 10 s of rolling
    assert np.max(res["paper"]["point_err"][-400:]) < 2e-4  # m
    # the object's curvature (a 30 mm sphere: 33.3 1/m) was never given; it is learned
    kappa = res["paper"]["est"].curvature[-1]
    assert np.all(np.abs(kappa - 1 / 0.03) < 6.0)
    # the table and the figures are produced
    text = reproduce.table(res)
    assert "latitude error at 30 s" in text and "typical" in text
    paths = reproduce.figures(res, str(tmp_path))
    assert [os.path.basename(p) for p in paths] == ["fig7_landscape.png", "fig8_latitude.png", "fig9_error.png"]
    assert all(os.path.getsize(p) > 10_000 for p in paths)
    # fig. 7: a single sample's L nearly vanishes next to the truth (exact data; the grid point
    # nearest to it, in the column through the true longitude) and is 10^4 times larger elsewhere
    ls = res["landscape"]
    for j in range(4):
        col = ls["L"][j][:, ls["lon"].shape[1] // 2]
        near = np.argmin(np.abs(ls["lat"] - ls["truth"][j, 1]))
        assert col[near - 1 : near + 2].min() < 1e-4 * ls["L"][j].max()


def test_rolling_prediction_matches_the_simulator(res):
    """Montana's rolling kinematics with the true curvature predict the simulator's contact
    displacement on each tip over one 25 ms sample to first order in dt."""
    from contactjax.hands import Hand

    hand = Hand.from_mjcf(DLR, TIPS)
    sim, P, V = res["paper"]["sim"], res["poses"], res["twists"]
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


def test_nan_samples_hold_the_estimate_and_recover(res):
    """Samples with NaN poses or twists (and a NaN first sample) are skipped: no NaN anywhere,
    status NONFINITE_INPUT, the previous estimate repeated; the observer still converges."""
    from contactjax.hands import Hand

    hand = Hand.from_mjcf(DLR, TIPS)
    sim = res["paper"]["sim"]
    P, V = res["poses"].copy(), res["twists"].copy()
    bad = [0, 300, 301, 302, 650]
    P[[0, 300, 650]] = np.nan
    V[[301, 302]] = np.inf
    u0 = res["paper"]["u0"]
    # through the demo's compiled batch program (4 logs: this one and 3 clean copies)
    B = 4
    Pb = np.concatenate([P[None], np.repeat(res["poses"][None], B - 1, 0)])
    Vb = np.concatenate([V[None], np.repeat(res["twists"][None], B - 1, 0)])
    out = reproduce.batched_observer(hand.surfaces)(Pb, Vb, np.repeat(u0[None], B, 0))
    est = jax.tree_util.tree_map(lambda a: np.asarray(a)[0], out)
    clean = jax.tree_util.tree_map(lambda a: np.asarray(a)[1], out)
    np.testing.assert_array_equal(clean.u, res["paper"]["est"].u)  # the batch members are independent
    for name, x in est._asdict().items():
        if name != "u_cov":
            assert np.all(np.isfinite(x)), name
    assert set(np.flatnonzero(est.status == Status.NONFINITE_INPUT)) == set(bad)
    np.testing.assert_allclose(est.u[0], u0, atol=1e-12)  # before any data: the initial guess
    for k in (300, 301, 302, 650):
        np.testing.assert_array_equal(est.u[k], est.u[k - 1])
    assert np.max(np.abs(wrap_deg(est.u[-1] - sim["true_u"][-1]))) < 1.0


def test_track_cli(res, tmp_path, capsys):
    """`contactjax track` on a simulated log writes per-step estimates (leading axis T) with the
    identify arrays; bad arguments give one line and exit status 2."""
    sim = res["paper"]["sim"]
    log = tmp_path / "log.npz"
    np.savez(log, qpos=sim["qpos"], qvel=sim["qvel"], time=sim["time"], true_point_local=sim["true_point_local"])
    init = ",".join(f"{x:.6f}" for x in res["paper"]["u0"].ravel())
    out = tmp_path / "track.npz"
    assert main(["track", DLR, str(log), "--tips", TIPS, f"--init={init}", "--out", str(out)]) == 0
    r = np.load(out)
    T = sim["qpos"].shape[0]
    for k in ("u", "point", "point_local", "normal", "status", "cost", "point_cov", "object_twist", "curvature"):
        assert r[k].shape[0] == T, k
    assert np.max(np.linalg.norm(r["point_local"][-1] - sim["true_point_local"][-1], axis=-1)) < 2e-4
    assert "error vs log's truth" in capsys.readouterr().out
    for extra, match in [
        (["--init", "1,2,3"], "--init"),
        (["--iterations", "0"], "--iterations"),
        (["--dt", "-1"], "--dt"),
        (["--meas-std", "0"], "--meas-std"),
        (["--init-window", "100000"], "--init-window"),
    ]:
        capsys.readouterr()
        rc = main(["track", DLR, str(log), "--tips", TIPS, "--out", str(tmp_path / "x.npz"), *extra])
        err = capsys.readouterr().err
        assert rc == 2 and match in err and len(err.strip().splitlines()) == 1, (extra, err)
    assert not (tmp_path / "x.npz").exists()


def test_collinear_contacts_are_flagged():
    """Three contacts on a line constrain the relative rotation about that line not at all."""
    p = jnp.array([[0.0, 0.0, 0.0], [0.03, 0.0, 0.0], [0.06, 0.0, 0.0]])
    V = jnp.zeros((3, 6))
    _, deficient = closed_residual_given_w(p, V, 0.03, jnp.zeros(3))
    assert bool(deficient)
    _, deficient = closed_residual_given_w(p.at[2, 1].set(0.02), V, 0.03, jnp.zeros(3))
    assert not bool(deficient)


@pytest.mark.parametrize("dtype", [jnp.float64, jnp.float32])
def test_observer_step_float32_at_the_truth(res, dtype):
    """A cycle started at the truth (contacts and w) on exact data stays there, and the state
    and estimate keep the requested dtype."""
    from contactjax.hands import Hand

    hand = Hand.from_mjcf(DLR, TIPS)
    sim = res["paper"]["sim"]
    k = 470
    P, V = jnp.asarray(res["poses"][k], dtype), jnp.asarray(res["twists"][k], dtype)
    w0 = sim["object_twist"][k, 3:] - res["twists"][k, 0, 3:]  # the true relative angular velocity
    st = observer_init(hand.surfaces, jnp.asarray(sim["true_u"][k], dtype), P, ObserverWeights(init_std=1e-4), w0=w0)
    st2, est = jax.jit(lambda s, p, v: observer_step(hand.surfaces, s, p, v, 0.025))(st, P, V)
    assert est.point.dtype == dtype and st2.P.dtype == dtype
    assert int(est.status) == Status.CONVERGED
    tol = 1e-10 if dtype == jnp.float64 else 1e-6
    assert np.max(np.linalg.norm(np.asarray(est.point_local) - sim["true_point_local"][k], axis=-1)) < tol
