"""The physics study source: config errors, one study against a direct MJX rollout, dropped grasps
counted and excluded, resume (and, at CONTACTJAX_TEST_SCALE >= 2, sharding over host devices)."""

import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from contactjax import study
from contactjax.solution import Status

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCENE = os.path.join(ROOT, "assets", "scenes", "dlr3_sphere_hold.xml")
TIPS = ["f1_tip", "f2_tip", "f3_tip"]
SCALE = int(os.environ.get("CONTACTJAX_TEST_SCALE", "1"))


def physics_raw(**factors):
    return {
        "study": {"source": "physics", "grasps": 2, "chunk": 2, "seed": 0},
        "hand": {"model": SCENE, "tips": TIPS},
        "base": {"seconds": 1.0, "estimator": "identify"},
        "factors": factors,
    }


@pytest.mark.parametrize(
    "raw, needle",
    [
        (physics_raw(solref=[0.0]), "solref"),
        (physics_raw(friction=[-1.0]), "friction"),
        (physics_raw(impratio=[0]), "impratio"),
        (physics_raw(squeeze=["a lot"]), "squeeze"),
        (physics_raw(motion=["rich"]), "'motion'"),  # a factor of the kinematic rolling source
        (physics_raw(omega=[0.1]), "'omega'"),
        (physics_raw(window=[100]), "window"),  # longer than the 1 s log
        ({"study": {"source": "physics"}}, "[hand]"),
        ({"study": {"source": "rolling"}, "factors": {"wrench": [1.0]}}, "wrench"),
    ],
)
def test_bad_physics_config_names_the_key(raw, needle):
    with pytest.raises(ValueError, match="CONFIG") as e:
        study.parse_config(raw, "x.toml")
    assert needle in str(e.value)


def test_physics_defaults():
    cfg = study.parse_config(physics_raw(), "x.toml")
    assert cfg.chunk == 2 and cfg.max_iter == 60
    assert {k: cfg.base[k] for k in ("friction", "solref", "impratio", "wrench")} == dict(
        friction=1.0, solref=0.005, impratio=100.0, wrench=1.0
    )
    assert "motion" not in cfg.base and "omega" not in cfg.base
    raw = physics_raw()
    del raw["study"]["chunk"]
    assert study.parse_config(raw, "x.toml").chunk == 32  # MJX rollouts' best batch on the CPU


@pytest.mark.parametrize(
    "hand, needle",
    [
        ({"model": SCENE, "tips": TIPS, "keyframe": "nope"}, "keyframe"),
        ({"model": SCENE, "tips": TIPS, "object": "floor"}, "object"),
        ({"model": os.path.join(ROOT, "assets", "hands", "dlr3.xml"), "tips": TIPS}, "keyframe"),
    ],
)
def test_bad_physics_scene_names_the_key(tmp_path, hand, needle):
    raw = physics_raw()
    raw["hand"] = hand
    cfg = study.parse_config(raw, "x.toml")
    with pytest.raises(ValueError, match=r"CONFIG: \[hand\]") as e:
        study.run_study(cfg, str(tmp_path / "out"), log=lambda s: None)
    assert needle in str(e.value)
    assert not (tmp_path / "out").exists()  # nothing written


@pytest.mark.xdist_group("study_physics")
@pytest.mark.timeout(900)
def test_physics_study_held_and_torn_cells_and_resume(tmp_path):
    """One study (windowed identify on 1 s physics logs of the held sphere): grasp 0's results equal
    those of a direct MJX rollout with the same random wrench, identified directly; a cell whose
    wrench tears the object out of the hand counts every grasp as dropped and leaves them out of
    the errors; the CSV carries the physics columns, and a second run resumes every cell.  (The
    direct rollout, an oracle that compiles a rollout and identify of its own, runs in the full
    tier.)"""
    raw = physics_raw(wrench=[1.0, 40.0])
    cfg = study.parse_config(raw, "x.toml")
    out = str(tmp_path / "out")
    rows = study.run_study(cfg, out, log=lambda s: None)
    cells = {}
    for c in study.cells(cfg):
        with np.load(os.path.join(out, "cells", cfg.hash_of(c) + ".npz")) as z:
            cells[c["wrench"]] = {k: z[k] for k in z.files}
    held, torn = cells[1.0], cells[40.0]
    assert not held["infeasible"].any() and held["status"][0] == Status.CONVERGED
    if SCALE >= 2:  # the direct oracle compiles a rollout and identify of its own (~40 s on one core)
        _grasp0_matches_a_direct_rollout(cfg, held)
    # on exact joints, the physics is near rolling: slip a few % of the contacts' speed at most,
    # identify about a millimetre off (the contacts move within its window; RESULTS.md), the bound finite
    assert (held["slip"] < 0.05 * held["roll_speed"]).all(), (held["slip"], held["roll_speed"])
    assert (held["point_err"] < 5e-3).all() and np.isfinite(held["crb"]).all() and (held["crb"] > 0).all()

    assert torn["dropped"].all() and torn["infeasible"].all()
    by = {r["wrench"]: r for r in rows}
    assert by[40.0]["n_dropped"] == by[40.0]["infeasible"] == cfg.grasps and by[40.0]["success_rate"] == 0
    assert np.isnan(by[40.0]["point_err_median_mm"]) and np.isnan(by[40.0]["rmse_mm"])  # excluded, not averaged
    assert by[1.0]["n_dropped"] == by[1.0]["n_lost_contact"] == 0 and by[1.0]["slip_pct"] < 5
    head = open(os.path.join(out, "results.csv")).readline().strip().split(",")
    assert {"wrench", "rmse_mm", "crb_rms_mm", "slip_pct", "n_lost_contact", "n_dropped"} <= set(head)
    said = []
    again = study.run_study(cfg, out, log=said.append)
    assert len(said) == len(rows) and all("resumed" in s for s in said)
    assert again[0]["slip_pct"] == rows[0]["slip_pct"] and again[1]["n_dropped"] == rows[1]["n_dropped"]


def _grasp0_matches_a_direct_rollout(cfg, held):
    """Grasp 0 of the held cell, directly: an MJX rollout with the same random wrench (the scene's
    own contact settings, the factors' defaults, no overrides), identified directly."""
    from contactjax import identify
    from contactjax.sim.grasps import contact_errors
    from contactjax.sim.physics import random_disturbance, rollout
    from contactjax.study.physics import FORCE, TORQUE, load_physics_scene

    hand, scene, _, _ = load_physics_scene(SCENE, TIPS)
    kd = jax.random.split(jax.random.fold_in(jax.random.PRNGKey(cfg.seed), 0), 3)[0]
    dist = random_disturbance(kd, force=FORCE, torque=TORQUE)._replace(squeeze=jnp.asarray(cfg.base["squeeze"]))
    log = jax.tree_util.tree_map(np.asarray, jax.jit(lambda d: rollout(scene, d, 1.0))(dist))
    assert log["valid"] and not held["infeasible"].any()
    np.testing.assert_allclose(held["slip"][0], np.median(log["slip"][1:]), rtol=1e-6)
    P, V = hand.log_kinematics(jnp.asarray(log["qpos"]), jnp.asarray(log["qvel"]))
    sol = identify(hand.surfaces, P[:40], V[:40], n_starts=cfg.n_starts, max_iter=cfg.max_iter, keepout=hand.keepout)
    assert int(sol.status) == held["status"][0] == Status.CONVERGED
    pe, _ = jax.vmap(lambda s: contact_errors(hand.surfaces, sol, s))(jnp.asarray(log["true_point_local"]))
    # the study's error: each finger's RMS over the log's 41 samples (all take the one window's estimate)
    np.testing.assert_allclose(held["point_err"][0], np.sqrt(np.mean(np.asarray(pe) ** 2, axis=0)), atol=1e-9)


SHARD = r"""
import json, os, sys
os.environ["XLA_FLAGS"] = os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2"
import jax, numpy as np
jax.config.update("jax_enable_x64", True)
from contactjax.runtime import pin_to_one_core
pin_to_one_core(0)
from contactjax import study
cfg = study.parse_config(json.loads(sys.argv[1]), "x.toml")
runner = study.Runner(cfg)
r = runner.run_cell(study.cells(cfg)[0])
print(json.dumps(dict(devices=len(jax.devices()), **{k: np.asarray(v, float).tolist() for k, v in r.items()})))
"""


@pytest.mark.xdist_group("study_physics")
@pytest.mark.timeout(1200)
@pytest.mark.skipif(SCALE < 2, reason="CONTACTJAX_TEST_SCALE >= 2: a second compilation of the physics program")
def test_physics_study_sharded_over_two_host_devices_matches_one():
    raw = physics_raw()
    raw["study"].update(grasps=4, chunk=2)
    runs = []
    for devices in (1, 2):
        env = dict(os.environ, XLA_FLAGS=os.environ.get("XLA_FLAGS", ""))
        code = SHARD if devices == 2 else SHARD.replace("device_count=2", "device_count=1")
        p = subprocess.run(
            [sys.executable, "-c", code, json.dumps(raw)], capture_output=True, text=True, env=env, timeout=1100
        )
        assert p.returncode == 0, p.stderr[-3000:]
        runs.append(json.loads(p.stdout.strip().splitlines()[-1]))
    one, two = runs
    assert (one["devices"], two["devices"]) == (1, 2)
    np.testing.assert_array_equal(one["status"], two["status"])
    np.testing.assert_allclose(one["point_err"], two["point_err"], atol=1e-10)
    np.testing.assert_allclose(one["slip"], two["slip"], rtol=1e-9)
    assert one["dropped"] == two["dropped"]


def _free_port():
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.xdist_group("study_physics")
@pytest.mark.timeout(1500)
@pytest.mark.skipif(SCALE < 2, reason="CONTACTJAX_TEST_SCALE >= 2: three compilations of the physics program")
def test_physics_study_in_two_processes_matches_one(tmp_path):
    """The physics source through jax.distributed: two CLI processes (one core each) write the
    one-process study's cells, per grasp to rounding.  (MJX's default device is the first global
    one, which process 1 cannot address: every put_model / make_data names this process's own.)"""
    cfgp = tmp_path / "p.toml"
    cfgp.write_text(
        f'[study]\nsource = "physics"\ngrasps = 4\nchunk = 2\n[hand]\nmodel = "{SCENE}"\ntips = {json.dumps(TIPS)}\n'
        '[base]\nseconds = 1.0\nestimator = "identify"\n'
    )
    env = dict(os.environ, PYTHONPATH=ROOT)
    env.pop("CONTACTJAX_NO_PIN", None)
    base = [sys.executable, "-m", "contactjax.cli", "study", str(cfgp)]
    one = subprocess.run([*base, "--out", str(tmp_path / "one")], capture_output=True, text=True, env=env, timeout=900)
    assert one.returncode == 0, one.stderr[-2000:]
    addr = f"127.0.0.1:{_free_port()}"
    procs = [
        subprocess.Popen(
            [*base, "--out", str(tmp_path / "two"), "--coordinator", addr, "--num-processes", "2"]
            + ["--process-id", str(k)],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=env,
        )
        for k in range(2)
    ]
    for p in procs:
        o, e = p.communicate(timeout=900)
        assert p.returncode == 0, (o[-1000:], e[-2000:])
    names = sorted(os.listdir(tmp_path / "one" / "cells"))
    assert names == sorted(os.listdir(tmp_path / "two" / "cells"))
    for name in names:
        with np.load(tmp_path / "one" / "cells" / name) as a, np.load(tmp_path / "two" / "cells" / name) as b:
            np.testing.assert_array_equal(a["status"], b["status"])
            np.testing.assert_allclose(a["point_err"], b["point_err"], atol=1e-10)
            np.testing.assert_allclose(a["slip"], b["slip"], rtol=1e-9)
