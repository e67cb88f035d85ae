"""MJX physics rollouts (contactjax.sim.physics): flags, ground truth against MuJoCo C, the CLI."""

import os

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from conftest import full_tier

from contactjax.cli import main
from contactjax.hands import Hand
from contactjax.sim.physics import PhysicsScene, random_disturbance, rolling_speed, rollout

ASSETS = os.path.join(os.path.dirname(__file__), "..", "assets")
HOLD = os.path.join(ASSETS, "scenes/dlr3_sphere_hold.xml")
TIPS = "f1_tip,f2_tip,f3_tip"
SECONDS = 2.0  # the wrench ramps in over the first second: the object rolls in the second
pytestmark = pytest.mark.xdist_group("physics")  # one compiled rollout (B = 2) shared by the tests


@pytest.fixture(scope="module")
def run():
    hand = Hand.from_mjcf(HOLD, TIPS)
    scene = PhysicsScene.from_hand(hand)
    d = jax.vmap(random_disturbance)(jax.random.split(jax.random.PRNGKey(0), 2))
    # grasp 1: a 40 N push, far beyond what the squeeze holds -> must be flagged
    d = d._replace(amp=d.amp.at[1, 0].set(40.0))
    out = jax.tree_util.tree_map(np.asarray, jax.jit(jax.vmap(lambda x: rollout(scene, x, SECONDS)))(d))
    return hand, scene, out, np.asarray(d.size_scale)


def test_flags_and_shapes(run):
    hand, _, out, _ = run
    T = int(round(SECONDS / 0.025)) + 1
    assert (
        out["qpos"].shape == (2, T, hand.nq)
        and out["true_point"].shape == (2, T, 3, 3)
        and out["slip"].shape == (2, T, 3)
    )
    assert bool(out["valid"][0]) and not bool(out["valid"][1])
    assert bool(out["lost_contact"][1] | out["dropped"][1])
    assert np.all(out["dist"][0] < 0) and np.all(out["dist"][0] > -1e-3)  # touching, soft penetration < 1 mm
    assert np.all(np.isfinite(out["slip"][0])) and out["max_slip"][0] < 5e-3  # m/s


def test_contacts_roll_without_slipping(run):
    """Slip (the tips' material points against the object's, tangential) at most 5 % of the speed
    at which the contacts move over the tips (issue 21's target; the MJCF's impratio 10 and
    MuJoCo's solimp read 30 %: benchmarks/RESULTS.md, "Slip per contact setting")."""
    _, _, out, _ = run
    slip = out["slip"][0, 1:]
    rolling = rolling_speed(out["true_point_local"][0])
    assert np.median(rolling) > 2e-4, np.median(rolling)  # m/s: the contacts do roll
    assert np.median(slip) < 0.05 * np.median(rolling), (np.median(slip), np.median(rolling))
    assert np.percentile(slip, 95) < 0.05 * np.median(rolling)


def test_ground_truth_against_mujoco_c(run):
    """The logged contacts are MuJoCo's: MuJoCo C at the logged qpos finds the same contact
    positions and normals; the local points lie on the tips; the normal is the tip's."""
    import copy

    hand, scene, out, scale = run
    m = copy.deepcopy(scene.model)
    m.geom_size[scene.obj_geom] *= scale[0]  # this grasp's object size
    m.geom_rbound[scene.obj_geom] *= scale[0]
    d = mujoco.MjData(m)
    for k in (0, 7, 20):
        d.qpos[:] = out["qpos"][0, k]
        d.qvel[:] = out["qvel"][0, k]
        mujoco.mj_forward(m, d)
        for i, g in enumerate(hand.tip_geoms):
            c = [
                d.contact[j]
                for j in range(d.ncon)
                if {int(d.contact[j].geom1), int(d.contact[j].geom2)} == {int(g), scene.obj_geom}
            ]
            assert len(c) == 1
            np.testing.assert_allclose(out["true_point"][0, k, i], c[0].pos, atol=1e-6)  # MJX vs C: ~2e-7 m
            sgn = 1.0 if int(c[0].geom1) == int(g) else -1.0
            np.testing.assert_allclose(out["true_normal"][0, k, i], sgn * c[0].frame[:3], atol=1e-4)  # ~1.4e-5 seen
            tip = hand.surfaces[i]
            sl = jnp.asarray(out["true_point_local"][0, k, i])
            np.testing.assert_allclose(np.asarray(tip.project(sl)), out["true_point_local"][0, k, i], atol=1e-12)
            n_local = np.asarray(tip.normal_at(sl))
            n_world = d.geom_xmat[int(g)].reshape(3, 3) @ n_local
            assert np.degrees(np.arccos(np.clip(n_world @ out["true_normal"][0, k, i], -1, 1))) < 0.1


@full_tier("a rollout compiled again in the CLI; CI keeps the rollouts against MuJoCo C and the physics study")
def test_simulate_mjx_cli(tmp_path, capsys, run):
    out = tmp_path / "mjx.npz"
    rc = main(
        [
            "simulate",
            "--engine",
            "mjx",
            "--scene",
            HOLD,
            "--tips",
            TIPS,
            "--seconds",
            str(SECONDS),
            "--grasps",
            "2",
            "--out",
            str(out),
        ]
    )
    assert rc == 0
    text = capsys.readouterr().out
    assert "slip at the contacts" in text and "valid grasps:" in text
    z = np.load(out)
    for k in (
        "qpos",
        "qvel",
        "time",
        "true_point",
        "true_normal",
        "true_u",
        "slip",
        "valid",
        "lost_contact",
        "dropped",
    ):
        assert k in z, k
    rc = main(
        [
            "simulate",
            "--engine",
            "mjx",
            "--scene",
            HOLD,
            "--tips",
            TIPS,
            "--force",
            "-1",
            "--out",
            str(tmp_path / "x.npz"),
        ]
    )
    assert rc == 2 and "--force" in capsys.readouterr().err
