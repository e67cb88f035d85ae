"""The command line: `contactjax identify` end to end on exact logs made through MuJoCo C and its bad-input
errors; `track` on a simulated log; one-line errors of `study` and `design`.  (The studies and designs
themselves run through the CLI in test_study.py / test_design.py.)"""

import os

import numpy as np
import pytest
from conftest import compiled_programs, full_tier

from contactjax.cli import main
from contactjax.hands import Hand
from contactjax.sim import grasp_contacts, probing_log

ASSETS = os.path.join(os.path.dirname(__file__), "..", "assets")
DLR = os.path.join(ASSETS, "scenes/dlr3_sphere.xml")
DLR_TIPS = "f1_tip,f2_tip,f3_tip"


def make_log(path, scene, tips, m, seed=0, **kw):
    hand = Hand.from_mjcf(os.path.join(ASSETS, "scenes", scene), tips)
    q = hand.model.key_qpos[0]
    pts, _ = grasp_contacts(hand, q)
    log = probing_log(hand, q, pts, m, seed=seed)
    log.update(kw)
    np.savez(path, **{k: v for k, v in log.items() if k != "max_constraint_error"})
    return hand, log


def test_identify_dlr_windows(tmp_path, capsys):
    """Two windows of 12 exact samples each (different test motions, same grasp) and a leftover."""
    h, a = make_log(tmp_path / "a.npz", "dlr3_sphere.xml", DLR_TIPS, 12, seed=1)
    _, b = make_log(tmp_path / "b.npz", "dlr3_sphere.xml", DLR_TIPS, 17, seed=2)
    log = {k: np.concatenate([a[k], b[k]]) for k in ("qpos", "qvel", "time")}
    np.savez(tmp_path / "log.npz", **log)
    out = tmp_path / "out.npz"
    rc = main(["identify", DLR, str(tmp_path / "log.npz"), "--tips", DLR_TIPS, "--out", str(out), "--window", "12"])
    text = capsys.readouterr().out
    assert rc == 0
    assert "2 window(s) of 12" in text and "last 5 samples" in text
    # without --model-std: one line with what the model's error costs these contacts
    model = [ln for ln in text.splitlines() if ln.strip().startswith("model:")]
    assert len(model) == 1 and "tip-size" in model[0] and "joint zero offset" in model[0] and "--model-std" in model[0]
    r = np.load(out)
    assert r["point"].shape == (2, 3, 3) and r["point_cov"].shape == (2, 3, 3, 3) and r["u"].shape == (2, 3, 2)
    assert np.all(r["point_cov_model"] == 0)
    assert list(r["status"]) == [0, 0] and list(r["window_start"]) == [0, 12]
    for w in range(2):
        np.testing.assert_allclose(r["point"][w], a["true_point"], atol=1e-6)
        np.testing.assert_allclose(r["point_local"][w], a["true_point_local"], atol=1e-6)
        np.testing.assert_allclose(r["normal"][w], a["true_normal"], atol=1e-6)
    assert list(r["tips"]) == DLR_TIPS.split(",")
    # a log with a third window runs in the same window-count bucket (8): the windows' program
    # runs from memory and the sensitivity's from the persistent cache (a new Hand traces its
    # kinematics again, as a new process would), and the padding changes nothing (windows are
    # independent problems)
    from contactjax import timings

    _, c = make_log(tmp_path / "c.npz", "dlr3_sphere.xml", DLR_TIPS, 12, seed=3)
    log3 = {k: np.concatenate([a[k], b[k][:12], c[k]]) for k in ("qpos", "qvel", "time")}
    np.savez(tmp_path / "log3.npz", **log3)
    out3 = tmp_path / "out3.npz"
    argv = ["identify", DLR, str(tmp_path / "log3.npz"), "--tips", DLR_TIPS, "--window", "12"]
    with timings.record() as t:
        rc = main([*argv, "--out", str(out3)])
    assert rc == 0 and "3 window(s) of 12" in capsys.readouterr().out
    ident, sens = t.stages["identify"], t.stages["model sensitivity"]
    assert not compiled_programs(ident), t.report()
    assert ident.cache_misses == sens.cache_misses == 0, t.report()
    r3 = np.load(out3)
    for f in ("point", "point_cov", "u", "status"):
        np.testing.assert_array_equal(r3[f][:2], r[f])


def test_identify_model_std(tmp_path, capsys):
    """--model-std puts the hand model's error into the error bars (point_cov_model written, the
    bars wider than the noise's alone), and --timings prints the stages of that run; a spec
    without units, a negative std or an unknown key is one line naming --model-std, exit 2,
    nothing written."""
    make_log(tmp_path / "log.npz", "dlr3_sphere.xml", DLR_TIPS, 12, seed=1)
    base = ["identify", DLR, str(tmp_path / "log.npz"), "--tips", DLR_TIPS]
    for spec, needle in [("radius=0.5", "unit"), ("joint=-1deg", ">= 0"), ("length=1mm", "KEY one of")]:
        bad = tmp_path / "bad.npz"
        assert main([*base, "--out", str(bad), "--model-std", spec]) == 2
        err = capsys.readouterr().err
        assert "--model-std" in err and needle in err and len(err.strip().splitlines()) == 1, err
        assert not bad.exists()
    out = tmp_path / "out.npz"
    # with --timings (contactjax.timings): the run's stages, each with its compile seconds
    argv = [*base, "--out", str(out), "--model-std", "radius=0.2mm,offset=0.2mm,joint=0.2deg", "--timings"]
    assert main(argv) == 0
    text = capsys.readouterr().out
    assert "include --model-std" in text
    for name in ("load the model", "load the log", "MJX model", "kinematics", "identify", "model sensitivity", "write"):
        assert f"\n{name}" in text, (name, text)
    assert "total (stages)" in text and "wall of the whole run" in text
    r = np.load(out)
    sd_model = np.sqrt(np.trace(r["point_cov_model"][0], axis1=-2, axis2=-1))
    assert np.all(sd_model > 1e-4) and np.all(sd_model < 5e-3), sd_model  # 0.2 mm / 0.2 deg: about a mm
    assert np.all(np.linalg.eigvalsh(r["point_cov"][0] - r["point_cov_model"][0]) > -1e-15)


def test_identify_allegro_whole_log(tmp_path, capsys):
    """The four-finger hand (ellipsoid and capsule tips, shared wrist dofs): all T samples as one
    test configuration (eq. 9), ground truth printed beside the estimate."""
    scene = os.path.join(ASSETS, "scenes/allegro4_ellipsoid.xml")
    tips = "index_tip,middle_tip,ring_tip,thumb_tip"
    _, log = make_log(tmp_path / "log.npz", "allegro4_ellipsoid.xml", tips, 12, seed=5)
    out = tmp_path / "out.npz"
    assert main(["identify", scene, str(tmp_path / "log.npz"), "--tips", tips, "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "error vs log's truth" in text
    r = np.load(out)
    assert r["point"].shape == (1, 4, 3) and int(r["status"][0]) == 0
    np.testing.assert_allclose(r["point"][0], log["true_point"], atol=1e-6)
    np.testing.assert_allclose(r["point_local"][0], log["true_point_local"], atol=1e-6)


@pytest.fixture(scope="module")
def good_log(tmp_path_factory):
    d = tmp_path_factory.mktemp("log")
    make_log(d / "log.npz", "dlr3_sphere.xml", DLR_TIPS, 8)
    return d / "log.npz"


def _edit(good_log, tmp_path, **changes):
    z = dict(np.load(good_log))
    z.update(changes)
    p = tmp_path / "edited.npz"
    np.savez(p, **z)
    return str(p)


@pytest.mark.parametrize(
    "case,match",
    [
        ("missing_model", "MODEL: no such file"),
        ("missing_log", "LOG: no such file"),
        ("unknown_geom", "no geom or body named 'f9_tip'"),
        ("fixed_tip", "which no joint moves"),  # the palm: a cylinder, a tip type now, on no joint
        ("qpos_width", "qpos has 18 columns but the model has nq = 19"),
        ("qvel_width", "qvel has 17 columns"),
        ("nan", "non-finite values (first at sample 2, column 4)"),
        ("nan_time", "time has 1 non-finite values (first at sample 3)"),
        ("alpha_time", "LOG: time is not real numeric"),
        ("complex_log", "LOG: qpos is not real numeric"),
        ("too_short", "too few samples"),
        ("window_short", "--window 1: too few samples"),
        ("no_qvel", "has no 'qvel' and no 'time' to differentiate qpos by"),
        ("rate_and_time", "--rate: "),
        ("bad_rate", "--rate: expected a positive sample rate"),
        ("diff_window", "--diff-window must be an integer >= 4"),
        ("held_still", "qpos does not change (the hand holds one configuration)"),
        ("rate_short", "--diff-window: the log has 8 samples, fewer than the differentiation window of 9"),
        ("not_npz", "not a readable npz"),
        ("bad_contact", "--contact"),
        ("out_folder", "--out: folder does not exist"),
    ],
)
def test_identify_bad_input(case, match, good_log, tmp_path, capsys):
    z = np.load(good_log)
    log, model, tips, extra = str(good_log), DLR, DLR_TIPS, []
    out = tmp_path / "out.npz"
    if case == "missing_model":
        model = str(tmp_path / "nope.xml")
    elif case == "missing_log":
        log = str(tmp_path / "nope.npz")
    elif case == "unknown_geom":
        tips = "f1_tip,f9_tip"
    elif case == "fixed_tip":
        tips = "f1_tip,palm"
    elif case == "qpos_width":
        log = _edit(good_log, tmp_path, qpos=z["qpos"][:, :-1])
    elif case == "qvel_width":
        log = _edit(good_log, tmp_path, qvel=z["qvel"][:, :-1])
    elif case == "nan":
        q = z["qvel"].copy()
        q[2, 4] = np.nan
        log = _edit(good_log, tmp_path, qvel=q)
    elif case == "nan_time":
        t = z["time"].astype(float).copy()
        t[3] = np.nan
        log = _edit(good_log, tmp_path, time=t)
    elif case == "alpha_time":
        log = _edit(good_log, tmp_path, time=np.array(["a"] * len(z["time"])))
    elif case == "complex_log":
        log = _edit(good_log, tmp_path, qpos=z["qpos"] + 1e-3j)
    elif case == "too_short":
        log = _edit(good_log, tmp_path, qpos=z["qpos"][:1], qvel=z["qvel"][:1], time=z["time"][:1])
    elif case == "window_short":
        extra = ["--window", "1"]
    elif case == "no_qvel":
        p = tmp_path / "q.npz"
        np.savez(p, qpos=z["qpos"])
        log = str(p)
    elif case == "rate_and_time":
        extra = ["--rate", "40"]
    elif case == "bad_rate":
        p = tmp_path / "q.npz"
        np.savez(p, qpos=z["qpos"])
        log, extra = str(p), ["--rate", "-5"]
    elif case == "diff_window":
        extra = ["--diff-window", "2"]
    elif case == "held_still":
        p = tmp_path / "q.npz"
        np.savez(p, qpos=z["qpos"])
        log, extra = str(p), ["--rate", "40"]
    elif case == "rate_short":
        p = tmp_path / "q.npz"
        np.savez(p, qpos=z["qpos"] + 1e-3 * np.arange(len(z["qpos"]))[:, None])
        log, extra = str(p), ["--rate", "40"]
    elif case == "not_npz":
        p = tmp_path / "x.npz"
        p.write_text("hello")
        log = str(p)
    elif case == "bad_contact":
        extra = ["--contact", "glued"]
    elif case == "out_folder":
        out = tmp_path / "no" / "out.npz"
    rc = main(["identify", model, log, "--tips", tips, "--out", str(out), *extra])
    err = capsys.readouterr().err
    assert rc == 2
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("contactjax identify: error:"), err
    assert match in lines[0]
    assert "Traceback" not in err
    assert not out.exists()


def test_cli_exit_code_as_a_process(tmp_path):
    """The installed entry point: one readable line and exit status 2, no traceback."""
    import subprocess
    import sys

    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "contactjax.cli",
            "identify",
            str(tmp_path / "m.xml"),
            "x.npz",
            "--tips",
            "a,b",
            "--out",
            str(tmp_path / "o.npz"),
        ],
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, "CONTACTJAX_NO_PIN": "1"},
    )
    assert r.returncode == 2
    assert "Traceback" not in r.stderr and "MODEL: no such file" in r.stderr


@pytest.mark.parametrize("verb", ["identify", pytest.param("track", marks=full_tier("CI runs identify's"))])
def test_ctrl_c_exits_130_within_2_s_while_xla_works(tmp_path, verb):
    """SIGINT while XLA compiles (identify --window) or while one long observer program runs (track
    on a 1 600-sample log, where the main thread does not return to Python for tens of seconds and a
    Python signal handler alone ran only at the end: exit 0, the interrupt lost): exit 130 with one
    line within 2 s, and no output file.  (Reported: exit 139, a segfault 7-38 s after the signal, on
    other logs; not reproduced here.)"""
    import signal
    import subprocess
    import sys
    import time

    import numpy as np

    out = tmp_path / "o.npz"
    model, tips = "assets/scenes/dlr3_sphere.xml", ["--tips", "f1_tip,f2_tip,f3_tip", "--out", str(out)]
    if verb == "identify":
        cmd = ["identify", model, "assets/logs/dlr3_sphere_probe.npz", "--window", "4", *tips]
        marker, wait = "contactjax identify", 5.0  # the banner: arguments parsed, the handler is in place
    else:
        d = np.load("assets/logs/dlr3_sphere_probe.npz")
        reps = 100
        t = np.arange(d["qpos"].shape[0] * reps) * 0.025
        np.savez(tmp_path / "long.npz", qpos=np.tile(d["qpos"], (reps, 1)), qvel=np.tile(d["qvel"], (reps, 1)), time=t)
        cmd = ["track", model, str(tmp_path / "long.npz"), *tips]
        marker, wait = "  initial contacts", 1.0  # printed as the observer program starts
    env = {**os.environ, "CONTACTJAX_NO_PIN": "1", "CONTACTJAX_CACHE": str(tmp_path / "cache"), "PYTHONUNBUFFERED": "1"}
    p = subprocess.Popen(
        [sys.executable, "-m", "contactjax.cli", *cmd],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )
    try:
        deadline = time.time() + 300
        while not (line := p.stdout.readline()).startswith(marker):
            assert line and time.time() < deadline, line
        time.sleep(wait)
        assert p.poll() is None, "finished before the signal: the test proves nothing"
        p.send_signal(signal.SIGINT)
        t0 = time.time()
        rc = p.wait(timeout=20)
        took = time.time() - t0
        err = p.stderr.read()
    finally:
        p.kill()
    assert rc == 130 and took < 2.0, (rc, took, err)
    assert "interrupted" in err and "Traceback" not in err
    assert not out.exists()


def test_simulate_then_identify_the_log(tmp_path, capsys):
    """`contactjax simulate` (kinematic engine) writes a multi-grasp log that `identify` reads
    with --grasp; its ground truth lies on the tips and every contact is kept.  With
    --object-scale every grasp holds a resized object: the fingers close onto it (resize_grasp)
    and the contacts lie on the resized sphere."""
    out = tmp_path / "sim.npz"
    args = [
        "simulate",
        "--scene",
        DLR,
        "--tips",
        DLR_TIPS,
        "--seconds",
        "0.25",
        "--grasps",
        "2",
        "--motion",
        "rich",
        "--object-scale",
        "0.8,1.2",
        "--out",
        str(out),
    ]
    assert main(args) == 0
    text = capsys.readouterr().out
    assert "valid grasps (finite, every contact kept to 1e-6 m): 2/2" in text
    z = np.load(out)
    assert z["qpos"].shape == (2, 11, 19) and z["qvel"].shape == (2, 11, 18) and z["time"].shape == (11,)
    assert z["true_point"].shape == (2, 11, 3, 3) and z["valid"].all() and np.abs(z["gap"]).max() < 1e-9
    assert not np.allclose(z["qpos"][0], z["qpos"][1])  # different random motions
    k = z["object_scale"]
    assert k.shape == (2,) and np.all((0.8 <= k) & (k <= 1.2)) and abs(k[0] - k[1]) > 1e-6
    r = np.linalg.norm(z["true_point"] - z["object_pose"][:, :, None, :3, 3], axis=-1)  # (2, T, n)
    assert np.abs(r - 0.03 * k[:, None, None]).max() < 1e-9  # on the resized 30 mm sphere
    assert np.abs(z["initial_gap"]).max() < 1e-12
    rc = main(
        ["simulate", "--scene", DLR, "--tips", DLR_TIPS, "--object-scale", "1.2", "--out", str(tmp_path / "y.npz")]
    )
    assert rc == 2 and "--object-scale must be LO,HI" in capsys.readouterr().err
    # a multi-grasp log needs --grasp; with it, the log loads (bad-input path, no solve)
    rc = main(["identify", DLR, str(out), "--tips", DLR_TIPS, "--out", str(tmp_path / "id.npz")])
    assert rc == 2 and "holds 2 grasps" in capsys.readouterr().err
    rc = main(["identify", DLR, str(out), "--tips", DLR_TIPS, "--grasp", "5", "--out", str(tmp_path / "id.npz")])
    assert rc == 2 and "--grasp 5" in capsys.readouterr().err
    rc = main(["simulate", "--engine", "bullet", "--scene", DLR, "--tips", DLR_TIPS, "--out", str(tmp_path / "x.npz")])
    assert rc == 2 and "--engine must be kinematic or mjx" in capsys.readouterr().err


# --- every other command's argument errors and outputs ------------------------------------------


@pytest.mark.xdist_group("observer")  # the session's demo run (conftest)
def test_track_cli(demo, tmp_path, capsys):
    """`contactjax track` on a simulated log writes per-step estimates (leading axis T) with the
    identify arrays; bad arguments give one line and exit status 2."""
    sim = demo["paper"]["sim"]
    log = tmp_path / "log.npz"
    np.savez(log, qpos=sim["qpos"], qvel=sim["qvel"], time=sim["time"], true_point_local=sim["true_point_local"])
    init = ",".join(f"{x:.6f}" for x in demo["paper"]["u0"].ravel())
    out = tmp_path / "track.npz"
    assert main(["track", DLR, str(log), "--tips", DLR_TIPS, f"--init={init}", "--out", str(out)]) == 0
    r = np.load(out)
    T = sim["qpos"].shape[0]
    for k in ("u", "point", "point_local", "normal", "status", "cost", "point_cov", "object_twist", "curvature"):
        assert r[k].shape[0] == T, k
    assert np.max(np.linalg.norm(r["point_local"][-1] - sim["true_point_local"][-1], axis=-1)) < 2e-4
    assert "error vs log's truth" in capsys.readouterr().out
    # the same log without qvel (and without time: --rate): velocities differentiated from qpos
    np.savez(tmp_path / "noqvel.npz", qpos=sim["qpos"], true_point_local=sim["true_point_local"])
    out2 = tmp_path / "track2.npz"
    rc = main(["track", DLR, str(tmp_path / "noqvel.npz"), "--tips", DLR_TIPS, f"--init={init}", "--rate", "40"])
    assert rc == 2  # --out is required (argparse)
    capsys.readouterr()
    argv = ["track", DLR, str(tmp_path / "noqvel.npz"), "--tips", DLR_TIPS, f"--init={init}", "--rate", "40"]
    assert main([*argv, "--out", str(out2)]) == 0
    assert "qvel differentiated from qpos" in capsys.readouterr().out
    r2 = np.load(out2)
    np.testing.assert_allclose(r2["time"], np.arange(T) / 40.0)
    err2 = np.linalg.norm(r2["point_local"][-1] - sim["true_point_local"][-1], axis=-1)
    assert np.max(err2) < 1e-3, err2  # exact qpos: the differentiator's truncation error only
    for extra, match in [
        (["--init", "1,2,3"], "--init"),
        (["--max-iter", "0"], "--max-iter"),
        (["--iterations", "0"], "--iterations"),  # the old name, named as typed
        (["--dt", "-1"], "--dt"),
        (["--meas-std", "0"], "--meas-std"),
        (["--init-window", "100000"], "--init-window"),
        (["--object-curvature", "nan"], "--object-curvature"),
    ]:
        capsys.readouterr()
        rc = main(["track", DLR, str(log), "--tips", DLR_TIPS, "--out", str(tmp_path / "x.npz"), *extra])
        err = capsys.readouterr().err
        assert rc == 2 and match in err and len(err.strip().splitlines()) == 1, (extra, err)
    z = dict(np.load(log))
    t = z["time"].astype(float).copy()
    t[5] = t[4]  # a repeated timestamp: the observer would integrate over dt = 0
    np.savez(tmp_path / "badtime.npz", **{**z, "time": t})
    rc = main(["track", DLR, str(tmp_path / "badtime.npz"), "--tips", DLR_TIPS, "--out", str(tmp_path / "x.npz")])
    err = capsys.readouterr().err
    assert rc == 2 and "the log's time: sample times must increase strictly" in err, err
    assert not (tmp_path / "x.npz").exists()


def test_cli_bad_config_is_one_line(tmp_path, capsys):
    p = tmp_path / "bad.toml"
    p.write_text("[factors]\nm = [3, 'many']\n")
    assert main(["study", str(p), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "m = 'many'" in err
    p.write_text("[factors\n")
    assert main(["study", str(p)]) == 2
    assert "not valid TOML" in capsys.readouterr().err
    p.write_text("[base]\nspeed = 0.0\n[factors]\nomega = [0.0, 0.5]\n")
    assert main(["study", str(p), "--out", str(tmp_path / "o")]) == 2
    assert "omega = speed = 0" in capsys.readouterr().err
    p.write_bytes(b"\xff\xfe\x00binary")
    assert main(["study", str(p)]) == 2
    assert "CONFIG:" in capsys.readouterr().err
    # a [hand] that does not load is refused before the output folder is made
    hand = tmp_path / "hand.toml"
    hand.write_text(
        f'[study]\nsource = "hand"\ngrasps = 2\n[hand]\nmodel = "{os.path.abspath(DLR)}"\ntips = "f1_tip,f9_tip"\n'
    )
    assert main(["study", str(hand), "--out", str(tmp_path / "res")]) == 2
    assert "f9_tip" in capsys.readouterr().err
    assert not (tmp_path / "res").exists()


@pytest.mark.parametrize(
    "extra, needle",
    [(["--seconds", "0.001"], "--seconds"), (["--seed", "-1"], "--seed"), (["--substeps", "0"], "--substeps")],
)
def test_simulate_cli_bad_arguments(tmp_path, capsys, extra, needle):
    out = tmp_path / "s.npz"
    assert main(["simulate", "--scene", DLR, "--tips", DLR_TIPS, "--out", str(out), *extra]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and needle in err, err
    assert not out.exists()


@pytest.mark.parametrize(
    "extra, needle",
    [
        (["--m", "1"], "--m"),
        (["--joint-speed", "0"], "--joint-speed"),
        (["--criterion", "e"], "--criterion"),
        (["--keyframe", "nope"], "keyframe"),
        (["--max-joint-speed", "0.1"], "--max-joint-speed"),
        (["--lr", "inf"], "--lr"),
        (["--qpos-jitter", "nan"], "--qpos-jitter"),
        (["--tips", "f1_tip,f2_tip,object"], "--tips"),
    ],
)
def test_design_cli_bad_arguments(tmp_path, capsys, extra, needle):
    tips = [] if "--tips" in extra else ["--tips", DLR_TIPS]
    assert main(["design", "--scene", DLR, *tips, "--out", str(tmp_path / "d.npz"), *extra]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and needle in err


@pytest.mark.parametrize(
    "extra, needle",
    [
        (["--qvel-std", "-1"], "--qvel-std"),
        (["--meas-std", "nan"], "--meas-std"),
        (["--object-curvature", "inf"], "--object-curvature"),
        (["--dtype", "float16"], "--dtype"),
        (["--max-iter", "0"], "--max-iter"),
        (["--iterations", "0"], "--iterations"),  # the old name, named as typed
        (["--qpos-std", "-1"], "--qpos-std"),
        (["--rate", "40"], "--rate: "),
        (["--diff-window", "3"], "--diff-window must be an integer >= 4"),
        (["--model-std", "radius=0.5"], "--model-std"),
        (["--model-std", "radius=0.5mm", "--lag", "4"], "--model-std: the fixed-lag"),
        (["--calibration", "/nonexistent/cal.json"], "--calibration: no such file"),
    ],
)
def test_smooth_cli_bad_arguments(good_log, tmp_path, capsys, extra, needle):
    out = tmp_path / "s.npz"
    assert main(["smooth", DLR, str(good_log), "--tips", DLR_TIPS, "--out", str(out), *extra]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and needle in err, err
    assert not out.exists()


def test_out_is_checked_before_any_work(good_log, tmp_path, capsys):
    """--out equal to the input log, or a folder, is refused in one line before any computation
    (the log is left as it was)."""
    import shutil

    log = tmp_path / "log.npz"
    shutil.copy(good_log, log)
    before = log.read_bytes()
    for out in (str(log), str(tmp_path)):
        rc = main(["identify", DLR, str(log), "--tips", DLR_TIPS, "--out", out])
        err = capsys.readouterr().err.strip()
        assert rc == 2 and "--out" in err and "\n" not in err, err
    assert log.read_bytes() == before


def test_outputs_get_the_umask_mode(tmp_path):
    from contactjax.io import save_npz

    old = os.umask(0o022)
    try:
        save_npz(tmp_path / "a.npz", {"x": np.zeros(2)})
    finally:
        os.umask(old)
    assert (os.stat(tmp_path / "a.npz").st_mode & 0o777) == 0o644


def test_calibration_file_errors_are_one_line(good_log, tmp_path, capsys):
    """A calibration file for another hand (a tip it does not have, a tip missing, a joint it does
    not have), a NaN value, another schema or not JSON: one line naming the problem, exit 2,
    nothing written."""
    import json

    ok_tips = {t: {"radius_scale": 1.0, "offset": [0.0, 0.0, 0.0]} for t in DLR_TIPS.split(",")}
    cases = [
        ({"schema": 1, "tips": {**ok_tips, "thumb_tip": {}}, "joints": {}}, "another hand: tips ['thumb_tip']"),
        ({"schema": 1, "tips": dict(list(ok_tips.items())[:2]), "joints": {}}, "missing from the file"),
        ({"schema": 1, "tips": ok_tips, "joints": {"elbow": {"offset": 0.1}}}, "joints ['elbow']"),
        ({"schema": 2, "tips": ok_tips, "joints": {}}, "not a contactjax calibration file"),
        ({"schema": 1, "tips": ok_tips, "joints": {}, "status": "max_iterations"}, "did not converge"),
        ("not json", "not a readable JSON"),
    ]
    nan_tips = json.loads(json.dumps(ok_tips))
    nan_tips["f1_tip"]["offset"][1] = "NaN"
    cases.append((json.dumps({"schema": 1, "tips": nan_tips, "joints": {}}).replace('"NaN"', "NaN"), "finite number"))
    out = tmp_path / "s.npz"
    for content, needle in cases:
        f = tmp_path / "cal.json"
        f.write_text(content if isinstance(content, str) else json.dumps(content))
        argv = ["smooth", DLR, str(good_log), "--tips", DLR_TIPS, "--out", str(out), "--calibration", str(f)]
        assert main(argv) == 2, needle
        err = capsys.readouterr().err.strip()
        assert "\n" not in err and "--calibration" in err and needle in err, err
        assert not out.exists()
