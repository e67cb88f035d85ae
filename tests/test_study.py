"""Monte-Carlo studies: config validation, exact cells, resume, sharding, traced probing."""

import json
import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import SCALE, full_tier

import contactjax as cj
from contactjax import study
from contactjax.cli import main
from contactjax.sim.grasps import load_hand_grasp
from contactjax.sim.probing import grasp_contacts

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCENE = os.path.join(ROOT, "assets", "scenes", "dlr3_sphere.xml")
TIPS = "f1_tip,f2_tip,f3_tip"
pytestmark = pytest.mark.xdist_group("study")


@pytest.mark.parametrize(
    "raw, needle",
    [
        ({"study": {"source": "fem"}}, "source"),
        ({"study": {"grasps": 0}}, "grasps"),
        ({"study": {"dtype": "float16"}}, "dtype"),
        ({"study": {"colour": 1}}, "colour"),
        ({"factors": {"noise": [1]}}, "noise"),
        ({"factors": {"m": [4, 0]}}, "m"),
        ({"factors": {"m": []}}, "m"),
        ({"factors": {"twist_noise": [0.1, 0.1]}}, "repeated"),
        ({"factors": {"twist_noise": [-1.0]}}, "twist_noise"),
        ({"factors": {"tip_shape": ["cube"]}}, "tip_shape"),
        ({"factors": {"init_error_deg": ["local"]}}, "init_error_deg"),
        ({"factors": {"qvel_noise": [0.1]}}, "qvel_noise"),  # a hand factor in a synth study
        ({"study": {"source": "hand"}}, "[hand]"),
        ({"study": {"source": "hand"}, "hand": {"model": "/no/such.xml", "tips": TIPS}}, "model"),
        (
            {
                "study": {"source": "hand"},
                "hand": {"model": SCENE, "tips": TIPS},
                "factors": {"contact_true": ["sliding"]},
            },
            "contact_true",
        ),
        ({"tables": {}}, "tables"),
        ({"study": {"solver": "lbfgs"}}, "solver"),
        ({"study": {"seed": "abc"}}, "seed"),
        ({"study": {"seed": 1.7}}, "seed"),
        ({"study": {"seed": -3}}, "seed"),
    ],
)
def test_bad_config_names_the_key(raw, needle):
    with pytest.raises(ValueError, match="CONFIG") as e:
        study.parse_config(raw, "x.toml")
    assert needle in str(e.value)


def test_cells_are_the_full_factorial():
    cfg = study.parse_config({"base": {"m": 7}, "factors": {"twist_noise": [0.0, 0.1], "fingers": [3, 4, 5]}})
    cs = study.cells(cfg)
    assert len(cs) == 6 and all(c["m"] == 7 for c in cs)
    assert {(c["twist_noise"], c["fingers"]) for c in cs} == {(a, b) for a in (0.0, 0.1) for b in (3, 4, 5)}
    assert len({cfg.hash_of(c) for c in cs}) == 6  # each cell its own result file


def test_a_hand_cell_is_identified_by_the_compiled_model_not_its_path(tmp_path):
    """A hand cell's identity is the compiled model's content: the same assets copied to another
    folder give the same cell hash (a moved checkout resumes), an edit to an included file or to a
    mesh gives another one (no stale cell is resumed), and so does another object body."""
    import shutil

    a, b = tmp_path / "a", tmp_path / "b"
    for d in (a, b):
        shutil.copytree(os.path.join(ROOT, "assets", "scenes"), d / "scenes")
        shutil.copytree(os.path.join(ROOT, "assets", "hands"), d / "hands")

    def cell_hash(folder, model="scenes/dlr3_sphere.xml", tips=TIPS, **hand):
        raw = {"study": {"source": "hand"}, "hand": {"model": str(folder / model), "tips": tips, **hand}}
        cfg = study.parse_config(raw, str(folder / "x.toml"))
        return cfg.hash_of(study.cells(cfg)[0])

    mesh = ("hands/menagerie3/menagerie3_sphere.xml", "ff_tip,mf_tip,th_tip")
    h0, m0 = cell_hash(a), cell_hash(a, *mesh)
    assert cell_hash(b) == h0 and cell_hash(b, *mesh) == m0
    assert cell_hash(a, object="other") != h0
    inc = b / "hands" / "dlr3.xml"  # included by the scene
    text = inc.read_text()
    k = text.index('size="') + len('size="')
    inc.write_text(text[:k] + "0.0201 " + text[k:].split(" ", 1)[1])
    obj = next((b / "hands" / "menagerie3" / "assets").glob("*.obj"))
    with open(obj, "a") as f:
        f.write("v 0.0005 0.0005 0.0005\n")
    assert cell_hash(b) != h0 and cell_hash(b, *mesh) != m0


def test_synth_grasps_are_drawn_from_the_stream_the_cell_hash_names():
    """A synth chunk draws its grasps with threefry's non-partitionable form (study.program), also
    when the program is compiled outside that setting, as the runner compiles it: grasp i's
    measurements are random_grasp's from key fold_in(seed, i) under that form, not under the
    default one (StudyConfig.hash_of names the form, so no resumed cell mixes the two)."""
    from contactjax.study.program import Program, traced

    cfg = study.parse_config({"study": {"grasps": 4, "seed": 3}, "base": {"m": 5, "twist_noise": 0.01}})
    cell = study.cells(cfg)[0]
    prog, prm, idx = Program(cfg, cell), traced(cell, jnp.float64), jnp.arange(4)
    got = jax.jit(jax.vmap(prog.measure, in_axes=(None, 0)))(prm, idx)

    with jax.threefry_partitionable(False):
        key = lambda i: jax.random.fold_in(jax.random.PRNGKey(3), i)  # noqa: E731
        same = jax.jit(jax.vmap(lambda i: prog.synth(prm, key(i))))(idx)
    for name in ("poses", "twists", "s_true", "init"):  # two programs: equal to rounding
        np.testing.assert_allclose(got[name], same[name], rtol=1e-12, atol=1e-14)
    # and the two forms are different streams (else the first check could not fail)
    key = jax.random.PRNGKey(3)
    with jax.threefry_partitionable(True):
        a = jax.random.normal(key, (8,))
    with jax.threefry_partitionable(False):
        b = jax.random.normal(key, (8,))
    assert not np.allclose(a, b)


def test_a_float32_synth_chunk_is_float32_throughout():
    """The study's dtype reaches every input of identify: the tips (whose default centre is a
    float64 array under x64) and the drawn poses, twists, truth and starts.  A float64 leaf would
    promote the whole "float32" identification to float64 (it did)."""
    from contactjax.study.program import Program, traced
    from contactjax.synth import random_grasp

    cfg = study.parse_config({"study": {"grasps": 2, "dtype": "float32"}, "base": {"m": 4}})
    cell = study.cells(cfg)[0]
    prog, prm = Program(cfg, cell), traced(cell, jnp.float32)
    assert {x.dtype for x in jax.tree_util.tree_leaves(prog.tips(prm))} == {jnp.dtype("float32")}
    meas = jax.eval_shape(lambda p: prog.measure(p, 0), prm)
    assert {k: str(v.dtype) for k, v in meas.items() if k != "infeasible"} == dict.fromkeys(
        ("poses", "twists", "s_true", "init"), "float32"
    )
    g = jax.eval_shape(
        lambda k: random_grasp(k, [cj.Sphere.create(0.01)] * 3, 4, dtype=jnp.float32), jax.random.PRNGKey(0)
    )
    assert {str(x.dtype) for x in jax.tree_util.tree_leaves(g) if jnp.issubdtype(x.dtype, jnp.floating)} == {"float32"}


def test_traced_probing_matches_mujoco_c():
    """The JAX joint velocities of a rolling-with-twist test motion against the MuJoCo C oracle
    (sim.probing.probing_log solves the same constraints from mj_jac)."""
    from contactjax.sim.probing import grasp_contacts, probing_log, traced_qvel

    hand, setup, s0 = load_hand_grasp(SCENE, TIPS)
    log = probing_log(hand, setup.q, s0, 5, seed=3)
    qv, _, err = jax.jit(lambda q, s, V: traced_qvel(hand, setup, q, s, V))(
        jnp.asarray(setup.q), jnp.asarray(log["true_point_local"]), jnp.asarray(log["object_twist"])
    )
    assert np.abs(np.asarray(qv) - log["qvel"]).max() < 1e-12 * max(1.0, np.abs(log["qvel"]).max())
    assert float(jnp.max(err)) < 1e-14
    assert np.allclose(grasp_contacts(hand, setup.q)[0], s0)


def _write(tmp_path, name, text):
    p = tmp_path / name
    p.write_text(textwrap.dedent(text))
    return str(p)


SYNTH = """
    [study]
    name = "tiny"
    source = "synth"
    grasps = 40
    chunk = 7
    [base]
    m = 8
    init_error_deg = 10
    [factors]
    twist_noise = {levels}
"""


@pytest.fixture(scope="module")
def synth_study(tmp_path_factory):
    """One small synth study through the CLI (shared: its cell files are the one-device
    reference of the sharding test)."""
    tmp = tmp_path_factory.mktemp("study")
    cfg = _write(tmp, "tiny.toml", SYNTH.format(levels="[0.0, 0.02]"))
    out = str(tmp / "out")
    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        assert main(["study", cfg, "--out", out]) == 0
    return tmp, cfg, out, buf.getvalue()


def _rows(out):
    import csv

    with open(os.path.join(out, "results.csv")) as f:
        return list(csv.DictReader(f))


def test_study_cli_exact_noisy_and_resume(synth_study, capsys):
    tmp, cfg, out, text = synth_study
    rows = _rows(out)
    assert [float(r["twist_noise"]) for r in rows] == [0.0, 0.02]
    exact, noisy = rows
    assert float(exact["point_err_p90_mm"]) < 1e-6 and float(exact["success_rate"]) == 1.0  # exact data: the truth
    assert 0.01 < float(noisy["point_err_median_mm"]) < 5.0 and float(noisy["normal_err_median_deg"]) > 0.01
    assert int(exact["grasps"]) == 40 and os.path.isfile(os.path.join(out, "error_vs_twist_noise.png"))
    assert "twist_noise" in text and "wrote" in text
    files = sorted(os.listdir(os.path.join(out, "cells")))
    with np.load(os.path.join(out, "cells", files[0])) as z:
        assert z["point_err"].shape == (40, 3)  # every grasp kept (the padded last chunk trimmed)
    mtimes = {f: os.path.getmtime(os.path.join(out, "cells", f)) for f in files}
    # resume: a re-run recomputes nothing; a new level computes only its own cell
    out2 = str(tmp / "out2")
    import shutil

    shutil.copytree(out, out2)
    cfg2 = _write(tmp, "tiny2.toml", SYNTH.format(levels="[0.0, 0.02, 0.04]"))
    assert main(["study", cfg2, "--out", out2]) == 0
    text = capsys.readouterr().out
    assert text.count("(resumed)") >= 2
    assert {f: os.path.getmtime(os.path.join(out2, "cells", f)) for f in files} == mtimes
    rows = _rows(out2)
    assert len(rows) == 3 and float(rows[2]["point_err_median_mm"]) > float(rows[1]["point_err_median_mm"])
    # a damaged cell file (a run killed while writing) is recomputed, not a traceback
    bad = os.path.join(out2, "cells", files[0])
    with open(bad, "wb") as f:
        f.write(b"PK\x03\x04 truncated")
    assert main(["study", cfg2, "--out", out2]) == 0
    text = capsys.readouterr().out
    assert "unreadable or incomplete; recomputing" in text
    np.testing.assert_allclose(
        [float(r["point_err_median_mm"]) for r in _rows(out2)], [float(r["point_err_median_mm"]) for r in rows]
    )
    # the default solver (identify_batch) against vmap(identify), grasp by grasp, on the noisy cell
    import dataclasses

    c = study.load_config(cfg)
    cell = study.cells(c)[1]
    with np.load(os.path.join(out, "cells", c.hash_of(cell) + ".npz")) as z:
        rb = {k: z[k] for k in ("status", "point_err", "normal_err")}
    cv = dataclasses.replace(c, solver="vmap")
    rv = study.Runner(cv).run_cell(cell)
    assert cv.hash_of(cell) != c.hash_of(cell)
    # same minimum to the LM's tolerance (xtol 1e-9); a grasp at a tolerance knife-edge may end
    # as max-iterations in one solver (seen: vmap(identify) at XLA -O0, 20 iterations to the
    # batch's 6, points 1.3e-10 m apart), so at most one status may differ
    differ = rv["status"] != rb["status"]
    assert differ.sum() <= 1 and (rb["status"] == cj.Status.CONVERGED).mean() > 0.9
    assert np.isin(
        np.r_[rv["status"][differ], rb["status"][differ]], [cj.Status.CONVERGED, cj.Status.MAX_ITERATIONS]
    ).all()
    np.testing.assert_allclose(rb["point_err"], rv["point_err"], rtol=0, atol=1e-8)
    np.testing.assert_allclose(rb["normal_err"], rv["normal_err"], rtol=0, atol=1e-6)


@pytest.mark.xdist_group("hand_study")  # one compiled hand-source program for both
def test_hand_study_exact_and_noisy(tmp_path):
    """The hand source (jittered grasps, MJX kinematics of the joint log): exact logs give the
    truth; encoder noise gives errors, never NaN."""
    cfg = study.parse_config(
        {
            "study": {"source": "hand", "grasps": 16, "chunk": 16},
            "hand": {"model": SCENE, "tips": TIPS},
            "base": {"m": 8},
            "factors": {"qvel_noise": [0.0, 3e-3]},
        },
        "x.toml",
    )
    rows = study.run_study(cfg, str(tmp_path / "o"))
    exact, noisy = rows
    assert exact["point_err_p90_mm"] < 1e-6 and exact["success_rate"] == 1.0 and exact["infeasible"] == 0
    assert 0.02 < noisy["point_err_median_mm"] < 5.0 and np.isfinite(noisy["normal_err_p90_deg"])
    # the status columns account for every grasp that did not converge
    for r in rows:
        counts = [r[k] for k in r if k.startswith("n_")]
        assert len(counts) == len(cj.Status) - 1
        assert sum(counts) == round(cfg.grasps * (1 - r["converged_rate"]))
    assert exact["n_max_iterations"] == exact["n_inconsistent"] == 0


@pytest.mark.xdist_group("hand_study")
def test_hand_study_with_a_calibration(tmp_path):
    """[hand] calibration: the study's hand is the calibrated one (tips grown and moved, a joint
    zero as its ref), and the keyframe's fingers are re-closed onto the calibrated tips (which no
    longer touch where the nominal ones did): exact cells are exact, the cell is another cell."""
    from contactjax.hands import Hand

    nominal = Hand.from_mjcf(SCENE, TIPS)
    joint = nominal.offset_joints[0][1]
    cal = {
        "schema": 1,
        "status": "converged",
        "tips": {
            "f1_tip": {"radius_scale": 1.04, "offset": [3e-4, 0.0, 0.0]},
            "f2_tip": {"radius_scale": 1.0, "offset": [0.0, -2e-4, 1e-4]},
            "f3_tip": {"radius_scale": 0.97},
        },
        "joints": {joint: {"offset": float(np.radians(0.5))}},
    }
    (tmp_path / "cal.json").write_text(json.dumps(cal))
    raw = {
        "study": {"source": "hand", "grasps": 16, "chunk": 16},
        "hand": {"model": SCENE, "tips": TIPS, "calibration": str(tmp_path / "cal.json")},
        "base": {"m": 8},
        "factors": {"qvel_noise": [0.0]},
    }
    cfg = study.parse_config(raw, "x.toml")
    plain = study.parse_config({**raw, "hand": {"model": SCENE, "tips": TIPS}}, "x.toml")
    cell = study.cells(cfg)[0]
    assert cfg.hash_of(cell) != plain.hash_of(cell)
    runner = study.Runner(cfg)
    r0 = float(nominal.surfaces[0].radius)
    assert np.isclose(float(runner.hand.surfaces[0].radius), 1.04 * r0, rtol=1e-6)
    assert len(runner.notes) == 1 and "re-closed onto the calibrated tips" in runner.notes[0], runner.notes
    _, dist = grasp_contacts(runner.hand, runner.setup.q)
    assert np.abs(dist).max() < 1e-6
    if SCALE >= 2:  # the cell itself: a second hand-source program (~50 s of compilation; full tier)
        logs = []
        rows = study.run_study(cfg, str(tmp_path / "o"), log=logs.append)
        assert any("note: [hand] calibration" in x for x in logs), logs
        assert rows[0]["point_err_p90_mm"] < 1e-6 and rows[0]["success_rate"] == 1.0


@pytest.mark.xdist_group("hand_study")
def test_hand_study_model_error_factors(tmp_path):
    """The model-error factors of the hand source: the truth is made with grown, moved tips and
    joint zeros off the log, the estimator gets the nominal hand.  Exact joints, so the error is the
    model's alone: a 0.3 mm size error costs about as much (the issue's table: 0.69 mm for 0.5 mm),
    and 0.2 deg of joint offsets costs tenths of a mm.  At level 0 a factor leaves the cell's identity
    as it was (its committed results stay valid)."""
    raw = {
        "study": {"source": "hand", "grasps": 16, "chunk": 16},
        "hand": {"model": SCENE, "tips": TIPS},
        "base": {"m": 8},
        "factors": {"tip_radius_error_mm": [0.0, 0.3], "joint_offset_deg": [0.0, 0.2]},
    }
    cfg = study.parse_config(raw, "x.toml")
    rows = study.run_study(cfg, str(tmp_path / "o"))
    by = {(r["tip_radius_error_mm"], r["joint_offset_deg"]): r for r in rows}
    assert by[(0.0, 0.0)]["point_err_p90_mm"] < 1e-6
    radius, joint = by[(0.3, 0.0)]["point_err_median_mm"], by[(0.0, 0.2)]["point_err_median_mm"]
    assert 0.1 < radius < 1.5 and 0.02 < joint < 2.0, (radius, joint)
    assert by[(0.3, 0.2)]["point_err_median_mm"] > 0.5 * max(radius, joint)
    # the CSV's sensitivity: mm of contact error per mm (per degree) of the one model error a cell has
    import csv

    with open(tmp_path / "o" / "results.csv") as f:
        got = {(float(r["tip_radius_error_mm"]), float(r["joint_offset_deg"])): r for r in csv.DictReader(f)}
    floor = by[(0.0, 0.0)]["point_err_median_mm"]
    assert float(got[(0.3, 0.0)]["model_sensitivity"]) == pytest.approx((radius - floor) / 0.3, rel=1e-5)
    assert float(got[(0.0, 0.2)]["model_sensitivity"]) == pytest.approx((joint - floor) / 0.2, rel=1e-5)
    assert all(np.isnan(float(got[k]["model_sensitivity"])) for k in ((0.3, 0.2), (0.0, 0.0)))
    plain = study.parse_config({**raw, "factors": {}}, "x.toml")
    assert plain.hash_of(study.cells(plain)[0]) == cfg.hash_of(study.cells(cfg)[0])
    with pytest.raises(ValueError, match="joint_offset_deg"):  # the synth source has no joints
        study.parse_config({"study": {"source": "synth"}, "factors": {"joint_offset_deg": [0.1]}}, "x.toml")


SHARD = r"""
import json, os, sys
os.environ["XLA_FLAGS"] = os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4"
import jax, numpy as np
jax.config.update("jax_enable_x64", True)
from contactjax.runtime import enable_compilation_cache, pin_to_one_core
pin_to_one_core(0); enable_compilation_cache(os.environ.get("CONTACTJAX_CACHE"))
import contactjax as cj
from contactjax import study
cfg = study.load_config(sys.argv[1])
c = study.cells(cfg)[1]
runner = study.Runner(cfg)
r = runner.run_cell(c)
print(json.dumps(dict(devices=len(jax.devices()), chunk=runner.chunk, hash=cfg.hash_of(c),
                      **{k: np.asarray(v, float).tolist() for k, v in r.items()})))
"""


def _free_port():
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@full_tier("two CLI processes, both cores; CI keeps test_sharded_over_four_host_devices_matches_one")
@pytest.mark.timeout(600)
def test_two_processes_through_jax_distributed_match_one(synth_study, tmp_path):
    """The multi-host path, run: two `contactjax study` processes on this machine (jax.distributed
    through --coordinator/--num-processes/--process-id, a coordinator on the loopback address, one
    CPU device each, gloo collectives) run the same study into one folder.  The cells equal the
    one-process CLI run's per grasp (to rounding), only process 0 writes and reports, and a second
    two-process run resumes every cell in both processes."""
    _, cfg, ref, _ = synth_study
    out = str(tmp_path / "mp")
    env = dict(os.environ, PYTHONPATH=ROOT, CONTACTJAX_NO_PIN="1")

    def run_pair():
        addr = f"127.0.0.1:{_free_port()}"
        cmd = [sys.executable, "-m", "contactjax.cli", "study", cfg, "--out", out, "--coordinator", addr]
        procs = [
            subprocess.Popen(
                [*cmd, "--num-processes", "2", "--process-id", str(i)],
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
                text=True,
                env=env,
            )
            for i in range(2)
        ]
        res = []
        for p in procs:
            o, e = p.communicate(timeout=280)
            assert p.returncode == 0, (o[-1000:], e[-2000:])
            res.append(o)
        return res

    first = run_pair()
    assert all("sharded over 2 cpu device(s)" in o for o in first), first
    assert "process 1 of 2: done" in first[1] and "wrote" in first[0] and "wrote" not in first[1]
    for name in os.listdir(os.path.join(ref, "cells")):
        with np.load(os.path.join(ref, "cells", name)) as a, np.load(os.path.join(out, "cells", name)) as b:
            differ = a["status"] != b["status"]
            assert differ.sum() <= 1  # an LM at a tolerance boundary, as in the sharding test
            assert np.abs(a["point_err"] - b["point_err"])[~differ].max() < 1e-10
    assert sorted(os.listdir(os.path.join(out, "cells"))) == sorted(os.listdir(os.path.join(ref, "cells")))
    rows = _rows(out)
    assert [r["twist_noise"] for r in rows] == [r["twist_noise"] for r in _rows(ref)]
    second = run_pair()
    n_cells = len(os.listdir(os.path.join(out, "cells")))
    assert second[0].count("loaded from") == n_cells and "loaded from" not in second[1]  # process 0 logs
    assert _rows(out) == [dict(r, seconds=r["seconds"]) for r in rows]  # the same table, seconds included


def test_sharded_over_four_host_devices_matches_one(synth_study):
    """The grasp axis sharded over 4 forced host devices (a fresh process: the flag must precede
    jax's start) gives the per-grasp results of the one-device CLI run, to rounding."""
    tmp, cfg, out, _ = synth_study
    env = dict(os.environ, PYTHONPATH=ROOT)
    p = subprocess.run([sys.executable, "-c", SHARD, cfg], capture_output=True, text=True, env=env, timeout=280)
    assert p.returncode == 0, p.stderr[-2000:]
    r = json.loads(p.stdout.strip().splitlines()[-1])
    assert r["devices"] == 4 and r["chunk"] == 28  # 7 grasps per device per step, 2 steps (padded) for 40
    with np.load(os.path.join(out, "cells", r["hash"] + ".npz")) as z:
        ref = {k: z[k] for k in ("point_err", "status", "iterations")}
    pe = np.asarray(r["point_err"])
    assert pe.shape == (40, 3) and np.isfinite(pe).all()
    st = np.asarray(r["status"]).astype(int)
    # an LM at a tolerance boundary may stop one step earlier or later under another device
    # layout: converged <-> max-iterations for at most one grasp (seen at XLA -O0), never more
    differ = st != ref["status"]
    assert (
        differ.sum() <= 1
        and np.isin(np.r_[st[differ], ref["status"][differ]], [cj.Status.CONVERGED, cj.Status.MAX_ITERATIONS]).all()
    )
    assert np.abs(pe - ref["point_err"])[~differ].max() < 1e-10 and np.abs(pe - ref["point_err"]).max() < 1e-7
    # an LM at a tolerance boundary may take another step under a different device layout
    assert abs(np.mean(r["iterations"]) - ref["iterations"].mean()) <= 0.25


@pytest.mark.parametrize(
    "extra,needle",
    [
        (["--coordinator", "127.0.0.1:1"], "go together"),
        (["--coordinator", "127.0.0.1:1", "--num-processes", "2", "--process-id", "2"], "--process-id must lie in"),
        (
            ["--coordinator", "nowhere", "--num-processes", "2", "--process-id", "0"],
            "--coordinator: expected HOST:PORT",
        ),
    ],
)
def test_multi_process_flags_are_checked(synth_study, tmp_path, capsys, extra, needle):
    _, cfg, _, _ = synth_study
    assert main(["study", cfg, "--out", str(tmp_path / "x"), *extra]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and needle in err, err
    assert not (tmp_path / "x").exists()


def test_model_errors_one_at_a_time_cells():
    """``model_errors = "one-at-a-time"``: the other factors crossed with the base and each model
    error's levels alone (the cells a sensitivity uses); a bad value names the key."""
    raw = {
        "study": {"source": "hand", "model_errors": "one-at-a-time"},
        "hand": {"model": SCENE, "tips": TIPS},
        "factors": {"m": [8, 12], "tip_radius_error_mm": [0.0, 0.1, 0.3], "joint_offset_deg": [0.0, 0.2]},
    }
    cfg = study.parse_config(raw, "x.toml")
    got = [(c["m"], c["tip_radius_error_mm"], c["joint_offset_deg"]) for c in study.cells(cfg)]
    assert got == [(m, r, j) for m in (8, 12) for r, j in ((0.0, 0.0), (0.1, 0.0), (0.3, 0.0), (0.0, 0.2))]
    crossed = study.parse_config({**raw, "study": {"source": "hand"}}, "x.toml")
    assert len(study.cells(crossed)) == 2 * 3 * 2
    # the same cell is the same cell (hash) whichever sweep made it
    assert {cfg.hash_of(c) for c in study.cells(cfg)} <= {crossed.hash_of(c) for c in study.cells(crossed)}
    with pytest.raises(ValueError, match="model_errors"):
        study.parse_config({**raw, "study": {"source": "hand", "model_errors": "each"}}, "x.toml")
