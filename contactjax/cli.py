"""Command-line front end (thin: parse, call the library, write files).

``contactjax identify MODEL.xml LOG.npz --tips G1,G2,... --out OUT.npz`` identifies the contact
points of a hand's fingertips from a joint log (README: "Identify contacts from a joint log").

``contactjax demo [--out DIR] [--seeds N] [--rich]`` reproduces the paper's section-5 simulation
end to end (:mod:`contactjax.reproduce`): table beside the paper's figures, figures 7-9.

``contactjax track MODEL.xml LOG.npz --tips ... --out OUT.npz`` runs the online observer
(:mod:`contactjax.observer`) over a joint log.

``contactjax study CONFIG.toml [--out DIR]`` runs a Monte-Carlo sensitivity study
(:mod:`contactjax.study`): CSV, figures, resumable.

``contactjax design --scene SCENE.xml --tips ... --out OUT.npz`` optimises probing motions
(:mod:`contactjax.design`) and checks them against random motions of the same budget.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time


class CLIError(Exception):
    """A user error: printed as one line, exit status 2."""


class _Progress:
    """A progress bar (tqdm: rate and ETA) fed by the library's ``progress(done, total[, label])``
    callbacks.  Off a terminal (a pipe, a log file) a bar would be noise, so it prints one plain
    line per new label instead (e.g. each study cell as it starts), with the work done so far."""

    def __init__(self, label):
        self.label, self.bar = label, None
        self.plain = not sys.stdout.isatty()
        self.last, self.t0 = None, time.time()

    def __call__(self, done, total, label=None):
        if self.plain:
            if label is not None and label != self.last:
                self.last = label
                print(f"  {label}: {done}/{total} done, {time.time() - self.t0:.0f} s", flush=True)
            return
        from tqdm import tqdm

        if self.bar is None:
            self.bar = tqdm(
                total=total, desc=f"  {self.label}", leave=True, disable=None, file=sys.stdout, dynamic_ncols=True
            )
        if label is not None:
            self.bar.set_description_str(f"  {label}", refresh=False)
        self.bar.update(done - self.bar.n)
        if done >= total:
            self.close()

    def close(self):
        if self.bar is not None:
            self.bar.close()
            self.bar = None


def _start(x64: bool, pin: bool = True, core: int = 0):
    """The process preamble of every command: pin to one core (the known XLA-CPU stall hazard on
    small machines, DEVELOPMENT.md) before XLA starts its thread pools, the persistent compilation
    cache, and float64 where asked (never switched off here: a host program may need it).
    ``core``: which of the allowed cores (modulo their number): a multi-process study pins process
    K to core K, so that N processes on one machine use N cores, each pinned."""
    from .runtime import enable_compilation_cache, pin_to_one_core

    if pin:
        pin_to_one_core(core)
    import jax

    enable_compilation_cache()
    if x64:
        jax.config.update("jax_enable_x64", True)


def _dtype(args):
    if args.dtype not in ("float32", "float64"):
        raise CLIError(f"--dtype must be float32 or float64, got {args.dtype!r}")
    return args.dtype


def _out_file(path, *inputs):
    """--out: writable, not a folder, not one of the command's inputs (checked before any computation)."""
    from .io import check_writable

    try:
        check_writable(path, "--out", inputs)
    except ValueError as e:
        raise CLIError(str(e)) from None


def _non_negative(args, *names):
    """Each named option, where given, must be a finite number >= 0."""
    import math

    for name in names:
        v = getattr(args, name)
        if v is not None and not (math.isfinite(v) and v >= 0):
            raise CLIError(f"--{name.replace('_', '-')} must be a finite number >= 0, got {v}")


def _load_log(args, hand):
    """The command's log; qvel differentiated from qpos (``--diff-window``) where the log has none,
    with its time or ``--rate`` (then ``log["qvel_note"]`` is the line the command prints under its
    header)."""
    from . import velocity
    from .io import load_log

    if args.diff_window is not None and args.diff_window < velocity.DEFAULT_DEGREE + 1:
        raise CLIError(f"--diff-window must be an integer >= {velocity.DEFAULT_DEGREE + 1} (samples)")
    window = args.diff_window or velocity.DEFAULT_WINDOW
    log = load_log(
        args.log,
        hand.nq,
        hand.nv,
        grasp=args.grasp,
        velocities=lambda q, t: hand.joint_velocities(q, t, window=window),
        rate=args.rate,
    )
    if "qvel_source" in log:
        import numpy as np

        gain = velocity.noise_gain(log["time"], window)
        log["qvel_gain"] = float(np.median(gain))
        log["qvel_note"] = (
            f"  qvel differentiated from qpos (Savitzky-Golay, window {window}, degree {velocity.DEFAULT_DEGREE}): "
            f"qvel noise = {log['qvel_gain']:.3g}/s x qpos noise (median over samples)"
        )
    return log


def _hand(args, path):
    """The hand of a verb's MODEL and --tips (--strict-mesh), its notes printed a line each."""
    from .hands import Hand

    hand = Hand.from_mjcf(path, args.tips, strict_mesh=bool(getattr(args, "strict_mesh", False)))
    for line in hand.notes:
        print(f"note: {line}")
    return hand


def _strict_mesh_argument(p):
    p.add_argument(
        "--strict-mesh",
        action="store_true",
        help="refuse a concave mesh tip (default: use its convex hull, as MuJoCo does, and print its deepest dent)",
    )


def _log_arguments(p):
    """--rate and --diff-window: logs without qvel (or without time); --calibration."""
    p.add_argument(
        "--calibration",
        default=None,
        metavar="FILE.json",
        help="apply a calibration of this hand (contactjax calibrate): tip sizes and centres, joint zeros",
    )
    p.add_argument(
        "--rate", type=float, default=None, metavar="HZ", help="sample rate of a log without 'time' (samples/s)"
    )
    p.add_argument(
        "--diff-window",
        type=int,
        default=None,
        metavar="K",
        help="for a log without qvel: samples per Savitzky-Golay fit of qpos (default 9, cubic)",
    )


def _calibrated(args, hand, log):
    """(hand, log) with ``--calibration`` applied: the tips grown and moved, the joint offsets
    added to the logged angles (true = logged + offset).  One line says what was applied."""
    if getattr(args, "calibration", None) is None:
        return hand, log
    import dataclasses

    import jax.numpy as jnp
    import numpy as np

    from .io import calibration_summary, load_calibration
    from .model_error import perturb_tips

    theta = load_calibration(args.calibration, hand)
    n = hand.n
    _, adr = hand.offset_joints
    tips = tuple(perturb_tips(hand.surfaces, jnp.asarray(theta)))
    hand = dataclasses.replace(hand, surfaces=tips)
    log = dict(log)
    q = np.array(log["qpos"], float)
    q[..., adr] += theta[4 * n :]
    log["qpos"] = q
    log["calibration_note"] = f"  calibration {args.calibration}: {calibration_summary(theta, n)}"
    return hand, log


def _as_typed(args, name: str, old: str) -> str:
    """The option as the user spelled it: ``old`` (a kept old name of ``name``) where the command
    line used it, so that a message names what was typed."""
    argv = getattr(args, "argv", None) or []
    return old if any(a == old or a.startswith(old + "=") for a in argv) else name


def _library_error(e: ValueError, flags: dict):
    """A library ValueError 'name: ...' as a CLI error naming the flag."""
    msg = str(e)
    for name, flag in flags.items():
        if msg.startswith(name) and msg[len(name) : len(name) + 1] in (":", " "):
            return CLIError(flag + msg[len(name) :])
    return CLIError(msg)


def cmd_calibrate(args):
    dtype = _dtype(args)
    _start(x64=dtype == "float64")
    import numpy as np

    from .io import calibration_dict, check_writable, load_log, save_calibration
    from .logs import calibrate_logs
    from .model_error import ModelUncertainty

    if not str(args.out).endswith(".json"):
        raise CLIError(f"--out: expected a .json file name, got {args.out}")
    check_writable(args.out, "--out", inputs=[args.model, *args.logs])
    if args.out_model is not None:
        if not str(args.out_model).endswith(".xml"):
            raise CLIError(f"--out-model: expected an .xml file name, got {args.out_model}")
        check_writable(args.out_model, "--out-model", inputs=[args.model, *args.logs])
        if not os.path.isfile(args.model):
            raise CLIError("--out-model: needs MODEL.xml as a file (the corrected model is written from it)")
    params = tuple(p.strip() for p in args.params.split(",") if p.strip())
    spec = _model_std(args)
    if spec is None:
        spec = ModelUncertainty(1e-3, 1e-3, np.radians(1.0))
    if not (np.isfinite(args.qvel_std) and args.qvel_std > 0):
        raise CLIError(f"--qvel-std must be a positive number (rad/s), got {args.qvel_std}")
    hand = _hand(args, args.model)
    if args.out_model is not None and "radius" in params:
        # MJCF grows spheres, capsules, ellipsoids, boxes and cylinders; a mesh's growth has no MJCF
        # form: refuse now, not after the calibration has run
        meshes = [t for t, g in zip(hand.tip_names, hand.tip_geoms) if int(hand.model.geom_type[g]) == 7]
        if meshes:
            raise CLIError(
                f"--out-model: tips {', '.join(meshes)} are meshes, whose size MJCF cannot change; "
                f"drop radius from --params, or use --calibration with the original model"
            )
    logs = []
    for path in args.logs:
        log = load_log(path, hand.nq, hand.nv, name=path, grasp=args.grasp)
        logs.append((log["qpos"], log["qvel"], log.get("time")))
    print(
        f"contactjax calibrate: {hand.n} tips ({', '.join(hand.tip_names)}), {len(logs)} "
        f"{'probing' if args.probing else 'rolling'} log(s), "
        f"estimating {', '.join(params)}; prior std radius {spec[0] * 1e3:g} mm, offset {spec[1] * 1e3:g} mm, "
        f"joint {np.degrees(spec[2]):g} deg; {dtype}"
    )
    t0 = time.time()
    try:
        cal = calibrate_logs(
            hand,
            logs,
            params=params,
            model_std=spec,
            qvel_std=args.qvel_std,
            segment=args.segment,
            dtype=dtype,
            probing=args.probing,
        )
    except ValueError as e:
        raise _library_error(
            e, {"params": "--params", "model_std": "--model-std", "segment": "--segment", "qvel_std": "--qvel-std"}
        ) from None
    seg = cal.segments[0][2] - cal.segments[0][1]
    what = "probing window(s)" if args.probing else "piece(s)"
    print(f"  {len(cal.segments)} {what} of {seg} samples, {time.time() - t0:.1f} s (compilation included)")
    r = cal.result
    th, sd, est = (np.asarray(x) for x in (r.theta, r.std, r.estimated))
    n = hand.n
    for i, name in enumerate(hand.tip_names):
        o = th[n + 3 * i : n + 3 * i + 3] * 1e3
        so = sd[n + 3 * i : n + 3 * i + 3] * 1e3
        print(
            f"    {name:<14} size {th[i] * 1e3:+.4f} +- {sd[i] * 1e3:.4f} mm, centre offset "
            f"[{o[0]:+.4f} {o[1]:+.4f} {o[2]:+.4f}] +- [{so[0]:.4f} {so[1]:.4f} {so[2]:.4f}] mm"
        )
    names_j, _ = hand.offset_joints
    shown = [(j, nm) for j, nm in enumerate(names_j) if est[4 * n + j]]
    if shown:
        print(
            "    joint zeros (deg): "
            + ", ".join(f"{nm} {np.degrees(th[4 * n + j]):+.4f} +- {np.degrees(sd[4 * n + j]):.4f}" for j, nm in shown)
        )
    lost = cal.unidentified()
    if lost:
        why = cal.reasons()
        print("  unidentified (the logs do not inform them; values are the prior's split of what the logs fix):")
        for key in lost:
            print(f"    {key}: {why.get(key, '')}")
    status = "converged" if int(r.status) == 0 else "max_iterations"
    print(f"  status {status}, cost {float(r.cost):.1f}, dof {float(r.dof):.0f}")
    save_calibration(args.out, calibration_dict(cal, hand, args.logs, args.model))
    print(f"wrote {args.out}")
    if status != "converged":
        print(
            f"contactjax calibrate: did not converge in {int(r.iterations)} iterations (cost {float(r.cost):.1f}, "
            f"dof {float(r.dof):.0f}): {args.out} is kept for inspection, --calibration refuses it"
            + (", and --out-model was not written" if args.out_model is not None else ""),
            file=sys.stderr,
        )
        return 1
    if args.out_model is not None:
        from .hands import calibrated_mjcf
        from .io import load_calibration, write_text

        # through the file just written: the model carries exactly what --calibration would apply
        theta = load_calibration(args.out, hand, "--out")
        write_text(args.out_model, calibrated_mjcf(args.model, hand, theta), "--out-model")
        print(f"wrote {args.out_model} (the model with the calibration applied; it reads the logged angles)")
    return 0


def cmd_demo(args):
    _start(x64=True)
    from . import reproduce

    if args.seeds < 1:
        raise CLIError("--seeds must be a positive integer")
    out_dir = os.path.abspath(args.out)
    print("contactjax demo: the paper's section-5 simulation (Haidacher & Hirzinger 2002) reproduced.")
    print("DLR-Hand-II-like hand, 12 mm spherical tips on a 30 mm sphere moved for 30 s (four 7.5 s sine")
    print("segments), 25 ms sampling; the online observer sees joint angles and velocities only (object size")
    print("unknown), finger 2's latitude starts at 33 deg.  Ground truth: the exact rolling simulator.\n")
    t0 = time.time()
    stages = ["simulating", "fingertip", "observer"] + ([] if args.no_smoother else ["smoother"]) + ["error landscapes"]
    if args.rich:
        stages = stages[:-1] + stages[:3] + stages[-1:]  # paper (and its smoother), rich, landscapes
    state = {"i": 0}

    def progress(label):
        state["i"] += 1
        sys.stdout.write(f"  [{state['i']}/{len(stages)}] {time.time() - t0:6.1f} s  {label}\n")
        sys.stdout.flush()

    res = reproduce.run(noise_seeds=args.seeds, rich=args.rich, progress=progress, smoother=not args.no_smoother)
    paths = reproduce.figures(res, out_dir)
    print(f"  done in {time.time() - t0:.1f} s (compilation included; a second run reuses the compilation cache)\n")
    print(reproduce.table(res))
    print(f"\nfigures in {out_dir}: " + ", ".join(os.path.basename(p) for p in paths))
    return 0


def cmd_track(args):
    dtype = _dtype(args)
    _start(x64=dtype == "float64")
    import numpy as np

    from .io import save_npz
    from .logs import status_names, track_log
    from .observer import ObserverWeights
    from .solution import Status

    _out_file(args.out, args.log, args.model)
    _non_negative(args, "meas_std", "init_std", "process_std", "curvature_std")
    if args.meas_std is not None and args.meas_std <= 0:
        raise CLIError("--meas-std must be > 0")
    spec = _model_std(args)
    hand = _hand(args, args.model)
    hand, log = _calibrated(args, hand, _load_log(args, hand))
    T, n = log["qpos"].shape[0], hand.n
    init = None
    if args.init is not None:
        try:
            init = np.asarray([float(x) for x in args.init.split(",")], float).reshape(n, 2)
        except ValueError:
            raise CLIError(
                f"--init: expected {2 * n} comma-separated numbers (u1,u2 per tip, radians), got {args.init!r}"
            ) from None
    kw = {
        k: getattr(args, k)
        for k in ("meas_std", "init_std", "process_std", "curvature_std")
        if getattr(args, k) is not None
    }
    if args.object_curvature is not None and not np.isfinite(args.object_curvature):
        raise CLIError(f"--object-curvature must be a finite number, got {args.object_curvature}")
    if args.object_curvature is not None:
        kw["object_curvature"] = args.object_curvature
    print(f"contactjax track: {n} tips ({', '.join(hand.tip_names)}), {T} samples, {dtype}")
    for note in ("qvel_note", "calibration_note"):
        if note in log:
            print(log[note])
    t0 = time.time()
    flags = {
        "init": "--init",
        "init_window": "--init-window",
        "max_iter": _as_typed(args, "--max-iter", "--iterations"),
        "dt": "--dt",
        "times": "the log's time",
        "model_std": "--model-std",
        "joint_tangents": "--model-std",
    }
    try:
        est, _, how = track_log(
            hand,
            log["qpos"],
            log["qvel"],
            log.get("time"),
            init=init,
            init_window=args.init_window,
            dt=args.dt,
            weights=ObserverWeights(**kw),
            max_iter=args.max_iter,
            dtype=dtype,
            on_init=lambda how: print(f"  initial contacts: {'--init' if init is not None else how}; observer running"),
            model_std=spec,
        )
    except ValueError as e:
        raise _library_error(e, flags) from None
    print(f"  kinematics, initial identification and observer: {time.time() - t0:.1f} s (compilation included)")
    out = dict(
        est._asdict(), tips=np.asarray(hand.tip_names), contact=np.asarray("rolling-twist"), status_names=status_names()
    )
    if "time" in log:
        out["time"] = log["time"]
    save_npz(args.out, out)
    counts = np.bincount(est.status.ravel(), minlength=len(Status))
    print("  status per step: " + ", ".join(f"{s.name.lower()} {counts[s]}" for s in Status if counts[s]))
    true = log.get("true_point_local")
    for i, name in enumerate(hand.tip_names):
        p = est.point_local[-1, i] * 1e3
        line = (
            f"    {name:<14} last point in tip frame [{p[0]:8.3f} {p[1]:8.3f} {p[2]:8.3f}] mm, "
            f"object curvature {est.curvature[-1, i]:.1f} 1/m"
        )
        if spec is not None:
            sd = np.sqrt(max(float(np.trace(est.point_cov[-1, i])), 0.0)) * 1e3
            sdm = np.sqrt(max(float(np.trace(est.point_cov_model[-1, i])), 0.0)) * 1e3
            line += f", last 1-sigma {sd:.3f} mm (model {sdm:.3f} mm)"
        if true is not None and np.shape(true) == (T, n, 3):
            line += f"  (error vs log's truth {np.linalg.norm(est.point_local[-1, i] - true[-1, i]) * 1e3:.3f} mm)"
        print(line)
    print(f"wrote {args.out}")
    return 0


def cmd_smooth(args):
    dtype = _dtype(args)
    _start(x64=dtype == "float64")
    import numpy as np

    from .io import save_npz
    from .logs import fit_qvel_std, smooth_log, status_names
    from .smoother import SmootherWeights

    _out_file(args.out, args.log, args.model)
    _non_negative(args, "qvel_std", "qpos_std", "meas_std", "process_std", "curvature_std")
    spec = _model_std(args)
    if spec is not None and args.lag is not None:
        raise CLIError("--model-std: the fixed-lag smoother (--lag) does not take a model uncertainty yet")
    if args.object_curvature is not None and not np.isfinite(args.object_curvature):
        raise CLIError(f"--object-curvature must be a finite number, got {args.object_curvature}")
    hand = _hand(args, args.model)
    hand, log = _calibrated(args, hand, _load_log(args, hand))
    T, n = log["qpos"].shape[0], hand.n
    stated = args.qvel_std is not None or "qvel_gain" in log
    if args.qvel_std is None:
        args.qvel_std = args.qpos_std * log["qvel_gain"] if "qvel_gain" in log else 2e-3
    kw = {k: getattr(args, k) for k in ("meas_std", "process_std", "curvature_std") if getattr(args, k) is not None}
    if args.object_curvature is not None:
        kw["object_curvature"] = args.object_curvature
    noise = f"qvel noise {args.qvel_std:g} rad/s" if stated else "qvel noise not given (estimated from the log)"
    print(f"contactjax smooth: {n} tips ({', '.join(hand.tip_names)}), {T} samples, {noise}, {dtype}")
    for note in ("qvel_note", "calibration_note"):
        if note in log:
            print(log[note])
    t0 = time.time()
    try:
        opts = dict(dt=args.dt, weights=SmootherWeights(**kw), dtype=dtype, max_iter=args.max_iter, lag=args.lag)
        if spec is not None:
            opts["model_std"] = spec
        data = (hand, log["qpos"], log["qvel"], log.get("time"))
        fit = None if stated else fit_qvel_std(*data, qvel_std=args.qvel_std, **opts)
        est = smooth_log(*data, qvel_std=args.qvel_std, **opts) if stated else fit.smoothed
    except ValueError as e:
        raise _library_error(
            e,
            {
                "lag": "--lag",
                "qvel_std": "--qvel-std",
                "dt": "--dt",
                "max_iter": _as_typed(args, "--max-iter", "--iterations"),
                "times": "the log's time",
                "poses": "the log",
                "model_std": "--model-std",
                "joint_tangents": "--model-std",
            },
        ) from None
    print(
        f"  initial trajectory (multi-start observer, forward and back) and smoother: {time.time() - t0:.1f} s "
        f"(compilation included)"
    )
    out = dict(
        est._asdict(), tips=np.asarray(hand.tip_names), contact=np.asarray("rolling-twist"), status_names=status_names()
    )
    if "time" in log:
        out["time"] = log["time"]
    save_npz(args.out, out)
    sd = np.sqrt(np.maximum(np.trace(est.point_cov, axis1=-2, axis2=-1), 0.0)) * 1e3  # (T, n) mm
    print(
        f"  status {status_names()[int(est.status)]}, {int(est.iterations)} iterations, cost {float(est.cost):.1f} "
        f"(chi-square: about {float(est.dof):.0f} +- {np.sqrt(2 * float(est.dof)):.0f} where the noise model holds)"
    )
    if fit is not None:
        print(
            f"  noise: no --qvel-std given; estimated from the fit's variance factor: {fit.qvel_std:.2g} rad/s "
            f"({fit.refits} smoother run{'s' if fit.refits > 1 else ''} from {args.qvel_std:g}); error bars scaled by "
            f"a remaining {np.sqrt(fit.factor):.2f} (give --qvel-std when the noise is known)"
        )
    sdm = np.sqrt(np.maximum(np.trace(est.point_cov_model, axis1=-2, axis2=-1), 0.0)) * 1e3
    if spec is not None:
        print(f"  model: the error bars include --model-std {args.model_std} (its part per tip below)")
    true = log.get("true_point_local")
    for i, name in enumerate(hand.tip_names):
        line = f"    {name:<14} median 1-sigma {np.median(sd[:, i]):.3f} mm"
        if spec is not None:
            line += f" (model {np.median(sdm[:, i]):.3f} mm)"
        line += f", last curvature {est.curvature[-1, i]:.1f} 1/m"
        if true is not None and np.shape(true) == (T, n, 3):
            err = np.linalg.norm(est.point_local[:, i] - true[:, i], axis=-1) * 1e3
            line += f"  (error vs log's truth: median {np.median(err):.3f} mm, max {err.max():.3f} mm)"
        print(line)
    print(f"wrote {args.out}")
    return 0


def _model_std_argument(p, prior=False, note=""):
    """--model-std SPEC: the hand model's error (the error bars' model part, or calibrate's prior)."""
    what = (
        "the prior: radius=1mm,offset=1mm,joint=1deg (the default"
        if prior
        else ("the hand model's error, in the error bars: radius=0.5mm,offset=0.5mm,joint=0.5deg (each key optional")
    )
    p.add_argument(
        "--model-std", default=None, metavar="SPEC", help=f"{what}; units required: m/mm/um, rad/mrad/deg{note})"
    )


def _model_std(args):
    """``--model-std`` as a ModelUncertainty (None when absent); a CLIError naming it otherwise."""
    if getattr(args, "model_std", None) is None:
        return None
    from .model_error import parse_model_std

    try:
        return parse_model_std(args.model_std)
    except ValueError as e:
        raise CLIError(str(e)) from None


def _print_model_cost(res, hand, spec):
    """One line: what the hand model's error costs these contacts (and whether the error bars
    include it)."""
    s = res.sensitivity_summary(hand.tip_names)
    if s is None:
        return
    parts = [
        f"0.1 mm of tip-size error moves these contacts by up to {0.1 * s['radius']:.3f} mm",
        f"0.1 mm of tip-centre offset by {0.1 * s['offset']:.3f} mm",
    ]
    if "joint" in s:
        parts.append(f"0.1 deg of joint zero offset by {s['joint'] * 1e3 * 0.1 * 3.141592653589793 / 180:.3f} mm")
        parts[-1] += f" (worst: {s['joint_name']})"
    if spec is None or not spec.any:
        tail = "; the error bars above are the noise's alone (give --model-std to include the model)"
    else:
        tail = "; the error bars above include --model-std"
    print("  model: " + ", ".join(parts) + tail)


def cmd_identify(args):
    dtype = _dtype(args)
    _start(x64=dtype == "float64")
    import numpy as np

    from .contact import get_model
    from .io import save_npz
    from .logs import identify_log
    from .solution import Status

    try:
        model = get_model(args.contact)
    except ValueError as e:
        raise CLIError(f"--contact: {e}") from None
    if args.starts < 1:
        raise CLIError("--starts must be a positive integer")
    if args.window is not None and args.window < 1:
        raise CLIError("--window must be a positive integer")
    spec = _model_std(args)
    _out_file(args.out, args.log, args.model)
    hand = _hand(args, args.model)
    hand, log = _calibrated(args, hand, _load_log(args, hand))
    T, n = log["qpos"].shape[0], hand.n
    K = T if args.window is None else args.window
    W = T // K if K else 0
    print(
        f"contactjax identify: {n} tips ({', '.join(hand.tip_names)}), {T} samples -> {W} window(s) of {K}, "
        f"contact {model.name!r}, {dtype}"
    )
    for note in ("qvel_note", "calibration_note"):
        if note in log:
            print(log[note])
    print("  fingertip kinematics through MJX, then identification (compiled on first use, then cached)")
    t0 = time.time()
    try:
        res = identify_log(
            hand,
            log["qpos"],
            log["qvel"],
            window=args.window,
            contact=args.contact,
            dtype=dtype,
            n_starts=args.starts,
            model_std=spec,
            sensitivity=True,
        )
    except ValueError as e:
        raise _library_error(e, {"window": "--window", "n_starts": "--starts", "model_std": "--model-std"}) from None
    print(f"  kinematics and identification: {time.time() - t0:.1f} s (compilation included)")
    save_npz(args.out, res.arrays(hand.tip_names, log.get("time")))

    sol, starts, W = res.solution, res.window_start, len(res.window_start)
    counts = np.bincount(sol.status, minlength=len(Status))
    print("  status: " + ", ".join(f"{s.name.lower()} {counts[s]}" for s in Status if counts[s]))
    sd = np.sqrt(np.maximum(np.trace(sol.point_cov, axis1=-2, axis2=-1), 0.0)) * 1e3  # (W, n) mm
    true = log.get("true_point_local")
    for w in range(W) if W <= 4 else ():
        print(
            f"  window {w} (samples {starts[w]}..{starts[w] + K - 1}), cost {sol.cost[w]:.2e}, "
            f"status {Status(int(sol.status[w])).name.lower()}"
        )
        for i, name in enumerate(hand.tip_names):
            p = sol.point_local[w, i] * 1e3
            known = int(sol.status[w]) in (Status.CONVERGED, Status.MAX_ITERATIONS, Status.AMBIGUOUS, Status.NONCONVEX)
            known = known and np.isfinite(sd[w, i])
            spread = f"+- {sd[w, i]:.2e} mm" if known else f"(no error bar: {Status(int(sol.status[w])).name.lower()})"
            line = f"    {name:<14} point in tip frame [{p[0]:8.3f} {p[1]:8.3f} {p[2]:8.3f}] mm  {spread}"
            if true is not None and np.shape(true)[-2:] == (n, 3):
                tl = np.asarray(true).reshape(-1, n, 3)
                ref = tl[min(starts[w], tl.shape[0] - 1)] if tl.shape[0] > 1 else tl[0]
                line += f"  (error vs log's truth {np.linalg.norm(sol.point_local[w, i] - ref[i]) * 1e3:.1e} mm)"
            print(line)
        if int(sol.status[w]) == Status.NONCONVEX:
            r = sol.runner_up_point_local[w] * 1e3
            print(
                "    nonconvex: these contacts fit the data, and no convex object touches them all (a non-convex or "
                "several objects, or a tip model that is off); every convex answer the search saw fits far worse"
                + (
                    f"; the best, cost {sol.runner_up_cost[w]:.2e}, has its points in the tip frames [mm] at "
                    + ", ".join(f"{nm} [{q[0]:.3f} {q[1]:.3f} {q[2]:.3f}]" for nm, q in zip(hand.tip_names, r))
                    if np.isfinite(sol.runner_up_cost[w])
                    else ""
                )
            )
        if int(sol.status[w]) == Status.AMBIGUOUS:
            r = sol.runner_up_point_local[w] * 1e3
            print(
                f"    ambiguous: a distinct minimum of cost {sol.runner_up_cost[w]:.2e} explains the data about as well"
                " (the error bars above hold within the winner's basin only); its points in the tip frames [mm]: "
                + ", ".join(f"{nm} [{q[0]:.3f} {q[1]:.3f} {q[2]:.3f}]" for nm, q in zip(hand.tip_names, r))
            )
    if W > 4:
        med = np.nanmedian(sd, axis=0)
        print(
            "  median 1-sigma point uncertainty per tip [mm]: "
            + ", ".join(f"{nm} {v:.2e}" for nm, v in zip(hand.tip_names, med))
        )
    _print_model_cost(res, hand, spec)
    if res.unused:
        print(f"  note: the last {res.unused} samples do not fill a window and were not used")
    codes = "; ".join(f"{s.value} {s.name.lower()}" for s in Status)
    print(f"wrote {args.out} ({W} windows; status codes: {codes})")
    return 0


def cmd_grasp(args):
    """A grasp for a scene without one: keyframe 0 with every named tip touching a placed object."""
    import re

    import numpy as np

    from .io import check_writable
    from .sim.grasp_scene import make_grasp, parse_object

    obj = parse_object(args.object)
    at = None
    if args.at is not None:
        try:
            at = [float(v) for v in args.at.split(",")]
        except ValueError:
            raise CLIError(f"--at: expected x,y,z in metres, got {args.at!r}") from None
        if len(at) != 3 or not all(np.isfinite(at)):
            raise CLIError(f"--at: expected three finite numbers x,y,z (metres), got {args.at!r}")
    if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_.-]*", args.name):
        raise CLIError(
            f"--name: expected a MuJoCo name (letters, digits, _ . -; not starting with a digit), got {args.name!r}"
        )
    check_writable(args.out, "--out", inputs=[args.scene])  # the hand file is never changed
    r = make_grasp(args.scene, args.tips, obj, args.out, at=at, name=args.name)
    x = r["at"]
    print(f"object {r['name']!r} ({args.object}) at [{x[0]:.4f} {x[1]:.4f} {x[2]:.4f}] m")
    for t, dist, p in zip(args.tips.split(","), r["distance"], r["points"]):
        print(f"  {t.strip():<16} touches at [{p[0]:.4f} {p[1]:.4f} {p[2]:.4f}] m (distance {dist:.1e} m)")
    for line in r["notes"]:
        print(f"  note: {line}")
    print(
        f"wrote {r['out']} (keyframe 0 'grasp'; the hand by reference). Next: contactjax simulate --scene {args.out} "
        f"--tips {args.tips} --object {r['name']} --out log.npz"
    )
    return 0


def cmd_simulate(args):
    _start(x64=True)
    import jax
    import numpy as np

    from .io import save_npz
    from .runtime import chunked_vmap
    from .sim.kinematic import RollingScene, paper_motion, resize_grasp, rich_motion, scaled_object, simulate

    if args.engine not in ("kinematic", "mjx"):
        raise CLIError(f"--engine must be kinematic or mjx, got {args.engine!r}")
    if args.grasps < 1:
        raise CLIError("--grasps must be a positive integer")
    import math

    if not (math.isfinite(args.seconds) and args.seconds > 0):
        raise CLIError(f"--seconds must be a positive finite number, got {args.seconds}")
    if args.seconds < 0.025:
        raise CLIError(
            f"--seconds {args.seconds:g} is shorter than one 25 ms log interval (a log needs at least 2 samples)"
        )
    if args.seed < 0:
        raise CLIError(f"--seed must be a non-negative integer, got {args.seed}")
    if args.substeps < 1:
        raise CLIError(f"--substeps must be a positive integer, got {args.substeps}")
    for name in ("qpos_noise", "qvel_noise"):
        v = getattr(args, name)
        if not (math.isfinite(v) and v >= 0):
            raise CLIError(f"--{name.replace('_', '-')} must be a finite number >= 0, got {v}")
    if args.motion not in ("paper", "rich"):
        raise CLIError(f"--motion must be paper or rich, got {args.motion!r}")
    out_dir = os.path.dirname(os.path.abspath(args.out))
    if not os.path.isdir(out_dir):
        raise CLIError(f"--out: folder does not exist: {out_dir}")
    hand = _hand(args, args.scene)
    if hand.model.nkey < 1:
        raise CLIError(
            f"--scene: {args.scene} has no keyframe (key 0 must be a grasp with every tip touching the object)"
        )
    if args.engine == "mjx":
        return _simulate_mjx(args, hand)
    scene = RollingScene.from_hand(hand, args.object)
    q0 = np.asarray(hand.model.key_qpos[0])
    from .sim.probing import grasp_contacts

    _, dist = grasp_contacts(hand, q0, args.object)
    if np.abs(dist).max() > 1e-6:
        raise CLIError(
            f"--scene: in keyframe 0 not every tip touches {args.object!r} (distances {np.round(dist, 6).tolist()} m)"
        )

    def motion(k):
        if args.motion == "paper":
            return paper_motion(seed=args.seed + k)
        return rich_motion(args.seconds, seed=args.seed + k)

    motions = [motion(k) for k in range(args.grasps)]
    batch = jax.tree_util.tree_map(lambda *xs: np.stack(xs), *motions)
    rng = np.random.default_rng(args.seed)
    scales = None
    if args.object_scale is not None:
        try:
            lo, hi = (float(x) for x in args.object_scale.split(","))
        except ValueError:
            raise CLIError(f"--object-scale must be LO,HI (e.g. 0.8,1.2), got {args.object_scale!r}") from None
        if not 0 < lo <= hi:
            raise CLIError(f"--object-scale: need 0 < LO <= HI, got {args.object_scale!r}")
        try:
            scaled_object(scene.obj, 1.0)
        except ValueError as e:
            raise CLIError(f"--object-scale: {e}") from None
        scales = rng.uniform(lo, hi, size=args.grasps)
    sized = "" if scales is None else f", object scaled by {args.object_scale.replace(',', '..')}"
    print(
        f"contactjax simulate: {args.grasps} grasp(s), {args.seconds:g} s of {args.motion!r} motion, {hand.n} rolling "
        f"contacts, kinematic engine{sized}"
    )
    t0 = time.time()

    def one(mo, k):
        if scales is None:
            return simulate(scene, q0, mo, args.seconds, substeps=args.substeps)
        obj = scaled_object(scene.obj, k)
        q, g = resize_grasp(scene, q0, obj)  # close (or open) every finger onto the resized object
        out = simulate(scene, q, mo, args.seconds, substeps=args.substeps, obj=obj)
        return dict(out, initial_gap=g)

    sim = chunked_vmap(one, chunk=min(args.grasps, 64), on_chunk=_Progress("simulating"))
    res = {k: np.asarray(v) for k, v in sim(batch, np.ones(args.grasps) if scales is None else scales).items()}
    el = time.time() - t0
    if scales is not None:
        res["object_scale"] = scales
    gap = np.abs(res["gap"]).max(axis=(1, 2))
    # a mesh tip's keyframe touches MuJoCo's hull, which its rounded surface lies up to deviation()
    # inside: the first sample may open that gap (the stabilization closes it within one interval)
    gap_tol = max([1e-6] + [1.5 * float(t.deviation()) for t in hand.surfaces if hasattr(t, "deviation")])
    valid = np.isfinite(res["qvel"]).all(axis=(1, 2)) & (gap < gap_tol)
    if "initial_gap" in res:  # a finger that could not reach the resized object
        valid &= np.abs(res["initial_gap"]).max(axis=1) < 1e-9
    clean_qpos, clean_qvel = res["qpos"], res["qvel"]
    if args.qpos_noise:
        res["qpos"] = clean_qpos + args.qpos_noise * rng.normal(size=clean_qpos.shape)
    if args.qvel_noise:
        res["qvel"] = clean_qvel + args.qvel_noise * rng.normal(size=clean_qvel.shape)
    res["time"] = res["time"][0]
    res["valid"] = valid
    res["tips"] = np.asarray(hand.tip_names)
    if args.grasps == 1:
        res = {k: (v[0] if k not in ("time", "tips") else v) for k, v in res.items()}
    save_npz(args.out, res)
    T = res["time"].shape[0]
    steps = args.grasps * (T - 1)
    print(
        f"  {steps} grasp-steps in {el:.1f} s ({steps / el:,.0f}/s including compilation); max |gap| {gap.max():.1e} m"
    )
    tol = f"{gap_tol:.2g}".replace("e-0", "e-")
    print(f"  valid grasps (finite, every contact kept to {tol} m): {int(valid.sum())}/{args.grasps}")
    shape = "(T, ...)" if args.grasps == 1 else "(N, T, ...): pick one grasp with contactjax identify --grasp K"
    print(f"wrote {args.out}: qpos, qvel, time, true_point, true_normal, true_point_local, true_u, ... {shape}")
    return 0


def _simulate_mjx(args, hand):
    import jax
    import numpy as np

    from .io import save_npz
    from .runtime import chunked_vmap
    from .sim.physics import PhysicsScene, random_disturbance, rollout

    for name in ("force", "torque"):
        v = getattr(args, name)
        if not (np.isfinite(v) and v >= 0):
            raise CLIError(f"--{name} must be a finite number >= 0, got {v}")
    scene = PhysicsScene.from_hand(hand, args.object)
    keys = jax.random.split(jax.random.PRNGKey(args.seed), args.grasps)
    dist = jax.vmap(lambda k: random_disturbance(k, force=args.force, torque=args.torque))(keys)
    print(
        f"contactjax simulate: {args.grasps} grasp(s), {args.seconds:g} s, MJX physics (random wrench up to "
        f"{args.force:g} N / {args.torque:g} N m, "
        f"random squeeze and object size)"
    )
    t0 = time.time()
    sim = chunked_vmap(
        lambda d: rollout(scene, d, args.seconds), chunk=min(args.grasps, 32), on_chunk=_Progress("simulating")
    )
    res = {k: np.asarray(v) for k, v in sim(dist).items()}
    el = time.time() - t0
    rng = np.random.default_rng(args.seed)
    if args.qpos_noise:
        res["qpos"] = res["qpos"] + args.qpos_noise * rng.normal(size=res["qpos"].shape)
    if args.qvel_noise:
        res["qvel"] = res["qvel"] + args.qvel_noise * rng.normal(size=res["qvel"].shape)
    res["time"] = res["time"][0]
    res["tips"] = np.asarray(hand.tip_names)
    for k, v in dist._asdict().items():
        res[f"disturbance_{k}"] = np.asarray(v)
    valid = res["valid"]
    T = res["time"].shape[0]
    steps = args.grasps * (T - 1)
    if args.grasps == 1:
        res = {k: (v[0] if k not in ("time", "tips") else v) for k, v in res.items()}
    save_npz(args.out, res)
    print(f"  {steps} grasp-steps in {el:.1f} s ({steps / el:,.0f}/s including compilation)")
    slip = np.asarray(res["slip"]).reshape(-1)
    print(
        f"  slip at the contacts: median {np.median(slip) * 1e3:.2f} mm/s, max {slip.max() * 1e3:.2f} mm/s "
        f"(tangential, tip vs object)"
    )
    print(
        f"  valid grasps: {int(np.sum(valid))}/{args.grasps} (flagged: lost contact "
        f"{int(np.sum(res['lost_contact']))}, "
        f"dropped {int(np.sum(res['dropped']))}, non-finite {int(np.sum(res['nonfinite']))})"
    )
    shape = "(T, ...)" if args.grasps == 1 else "(N, T, ...): pick one grasp with --grasp K"
    print(
        f"wrote {args.out}: qpos, qvel, time, true_point, true_normal, true_point_local, true_u, slip, dist, valid, "
        f"... {shape}"
    )
    return 0


def _distributed(args):
    """--coordinator/--num-processes/--process-id: join a multi-process study (jax.distributed;
    before any JAX computation).  All three or none."""
    given = [args.coordinator is not None, args.num_processes is not None, args.process_id is not None]
    if not any(given):
        return
    if not all(given):
        raise CLIError("--coordinator, --num-processes and --process-id go together (a multi-process study)")
    if args.num_processes < 1 or not 0 <= args.process_id < args.num_processes:
        raise CLIError(
            f"--process-id must lie in 0 .. --num-processes - 1 (got {args.process_id} of {args.num_processes})"
        )
    host, _, port = args.coordinator.rpartition(":")
    if not host or not port.isdigit():
        raise CLIError(f"--coordinator: expected HOST:PORT, got {args.coordinator!r}")
    import jax

    from .hands import _first_line

    try:  # CPU devices of several processes need a collectives backend (ignored by GPU clients)
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
    except Exception:  # noqa: BLE001 - an older jax without the option: its default is used
        pass
    try:
        jax.distributed.initialize(args.coordinator, num_processes=args.num_processes, process_id=args.process_id)
    except Exception as e:  # noqa: BLE001 - e.g. no coordinator at that address
        raise CLIError(f"--coordinator: could not join {args.coordinator} ({_first_line(e)})") from None


def cmd_study(args):
    _start(x64=False, pin=not args.no_pin, core=args.process_id if isinstance(args.process_id, int) else 0)
    _distributed(args)
    import jax

    from . import study

    cfg = study.load_config(args.config)
    if cfg.dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    out_dir = os.path.abspath(args.out or os.path.splitext(os.path.basename(args.config))[0] + "_out")
    parent = os.path.dirname(out_dir)
    if not os.path.isdir(parent):
        raise CLIError(f"--out: folder does not exist: {parent}")
    ncells = len(study.cells(cfg))
    devs = jax.devices()
    swept = ", ".join(f"{k} ({len(v)})" for k, v in cfg.factors.items()) or "none"
    print(
        f"contactjax study {cfg.name!r}: {ncells} cell(s) x {cfg.grasps} grasps, source {cfg.source}, {cfg.dtype}; "
        f"factors: {swept}"
    )
    print(
        f"  grasp axis sharded over {len(devs)} {devs[0].platform} device(s), chunks of {cfg.chunk}; results in "
        f"{out_dir}"
    )
    try:
        rows = study.run_study(cfg, out_dir, progress=_Progress("study"))
    except KeyboardInterrupt:
        sys.stdout.write("\n")
        raise CLIError(
            f"interrupted: finished cells are kept in {out_dir}/cells; re-run the same command to resume"
        ) from None
    if jax.process_index() != 0:  # process 0 reports and writes (run_study wrote only there)
        print(f"  process {jax.process_index()} of {jax.process_count()}: done")
        return 0
    names = list(cfg.factors)
    rolling = cfg.source in ("rolling", "physics")  # per-log RMS errors, and the Cramér-Rao bound beside them
    physics = cfg.source == "physics"  # and how far the physics is from rolling, and its lost grasps
    head = [*names, "median mm", "p90 mm", "normal deg", "success", "iters"]
    head += ["RMSE mm", "sqrtCRB mm", "efficiency"] if rolling else []
    head += ["slip %", "lost", "dropped"] if physics else []
    print("  " + "  ".join(f"{h:>12}" for h in head))
    for r in rows:
        vals = [str(r[k]) for k in names] + [
            f"{r['point_err_median_mm']:.3g}",
            f"{r['point_err_p90_mm']:.3g}",
            f"{r['normal_err_median_deg']:.3g}",
            f"{r['success_rate']:.3f}",
            f"{r['mean_iterations']:.1f}",
        ]
        vals += [f"{r[k]:.3g}" for k in ("rmse_mm", "crb_rms_mm", "efficiency")] if rolling else []
        vals += [f"{r['slip_pct']:.3g}", str(r["n_lost_contact"]), str(r["n_dropped"])] if physics else []
        print("  " + "  ".join(f"{v:>12}" for v in vals))
    bad = sum(r["infeasible"] for r in rows)
    if bad and physics:
        print(
            f"  note: {bad} grasp(s) lost a contact, dropped the object or went non-finite (counted as failures, "
            f"left out of the errors)"
        )
    elif bad:
        print(f"  note: {bad} grasp(s) could not follow their motion (counted as failures)")
    figs = study.plots(rows, cfg, out_dir)
    print(
        f"wrote {os.path.join(out_dir, 'results.csv')}"
        + (f" and {len(figs)} figure(s): " + ", ".join(os.path.basename(f) for f in figs) if figs else "")
    )
    return 0


def cmd_design(args):
    _start(x64=True)
    import numpy as np

    from . import design
    from .io import save_npz
    from .sim.grasps import load_hand_grasp

    checks = [
        ("--m", args.m, 2),
        ("--grasps", args.grasps, 1),
        (_as_typed(args, "--max-iter", "--steps"), args.max_iter, 1),
        ("--restarts", args.restarts, 1),
        ("--eval-grasps", args.eval_grasps, 0),
    ]
    if args.target not in ("contacts", "calibration"):
        raise CLIError(f"--target must be contacts or calibration, got {args.target!r}")
    calibration = args.target == "calibration"
    checks += [
        ("--logs", args.logs, 1),
        ("--eval-trials", args.eval_trials, 0),
        ("--choose-grasps", args.choose_grasps, 0),
    ]
    if args.choose_grasps and not calibration:
        raise CLIError("--choose-grasps: only with --target calibration (the probing logs' grasps)")
    if calibration and 0 < args.choose_grasps < args.logs:
        raise CLIError(f"--choose-grasps must be at least --logs ({args.logs}) candidates, got {args.choose_grasps}")
    for name, v, lo in checks:
        if v < lo:
            raise CLIError(f"{name} must be an integer >= {lo}, got {v}")
    if args.qvel_noise is None:
        args.qvel_noise = 2e-3 if calibration else 3e-3
    if calibration and not args.qvel_noise > 0:
        raise CLIError(f"--qvel-noise must be > 0 for --target calibration (its noise model), got {args.qvel_noise}")
    for name, v in (("--joint-speed", args.joint_speed), ("--lr", args.lr)):
        if not (v > 0 and math.isfinite(v)):
            raise CLIError(f"{name} must be a finite positive number, got {v}")
    for name in ("max_joint_speed", "qpos_noise", "qvel_noise", "qpos_jitter", "init_error_deg"):
        v = getattr(args, name, 0.0)
        if v is not None and not (v >= 0 and math.isfinite(v)):
            raise CLIError(f"--{name.replace('_', '-')} must be a finite number >= 0, got {v}")
    if args.criterion not in ("a", "d"):
        raise CLIError(
            f"--criterion must be a (A-optimal: expected squared error) or d (log-det), got {args.criterion!r}"
        )
    out_dir = os.path.dirname(os.path.abspath(args.out))
    if not os.path.isdir(out_dir):
        raise CLIError(f"--out: folder does not exist: {out_dir}")
    if args.max_joint_speed and args.max_joint_speed < args.joint_speed:
        raise CLIError("--max-joint-speed must be at least --joint-speed (the RMS budget)")
    try:
        hand, setup, s0 = load_hand_grasp(args.scene, args.tips, args.keyframe, args.object, ("--keyframe", "--tips"))
    except ValueError as e:
        raise _library_error(e, {"tips": "--tips", "keyframe": "--keyframe"}) from None
    extra = {}
    if calibration:
        if args.criterion != "a":
            raise CLIError("--criterion: --target calibration is A-optimal only (leave --criterion at a)")
        ms = _model_std(args)
        if ms is None:
            ms = design.DesignSpec().model_std
        extra = dict(
            target="calibration",
            logs=args.logs,
            params=tuple(p.strip() for p in args.params.split(",") if p.strip()),
            model_std=tuple(ms),
            qvel_std=args.qvel_noise,
        )
    spec = design.DesignSpec(
        m=args.m,
        joint_speed=args.joint_speed,
        max_joint_speed=args.max_joint_speed,
        qpos_jitter=args.qpos_jitter,
        point_jitter_deg=args.point_jitter_deg,
        criterion=args.criterion,
        **extra,
    )
    if calibration:
        try:
            design.calibration_prior(hand, spec)
        except ValueError as e:
            raise _library_error(e, {"params": "--params", "model_std": "--model-std", "logs": "--logs"}) from None
    print(
        f"contactjax design: {args.m} probing motions for {hand.n} tips ({', '.join(hand.tip_names)}), RMS joint speed "
        f"{args.joint_speed:g} rad/s, criterion {'A-optimal' if args.criterion == 'a' else 'D-optimal'}, "
        f"{args.grasps} design grasps"
        + (
            f"; for calibration of {','.join(spec.params)} from {spec.logs} probing logs (prior std radius "
            f"{spec.model_std[0] * 1e3:g} mm, offset {spec.model_std[1] * 1e3:g} mm, joint "
            f"{math.degrees(spec.model_std[2]):g} deg; qvel noise {spec.qvel_std:g} rad/s)"
            if calibration
            else ""
        )
    )
    t0 = time.time()
    res = design.design(
        hand,
        setup,
        s0,
        spec,
        grasps=args.grasps,
        max_iter=args.max_iter,
        restarts=args.restarts,
        lr=args.lr,
        seed=args.seed,
        progress=_Progress("optimising"),
    )
    h = res["history"]
    print(
        f"  criterion: random motions {np.array2string(res['criterion_random'], precision=2)} -> designed "
        f"{h[res['best_restart'], -1]:.2f}"
        f" (restart {res['best_restart']}; {time.time() - t0:.0f} s)"
    )
    chosen = None
    if calibration and args.choose_grasps:
        t1 = time.time()
        ch = design.choose_calibration_grasps(
            hand, setup, s0, spec, res["x"], pool=args.choose_grasps, max_iter=args.max_iter, lr=args.lr,
            seed=args.seed, progress=_Progress("choosing grasps"),
        )  # fmt: skip
        res["x"], chosen = ch["x"], ch["grasps"]
        print(
            f"  grasps: {spec.logs} chosen of {args.choose_grasps} candidates, criterion {ch['criterion_pool']:.2f} "
            f"(the candidates' mean) -> {ch['criterion'][-1]:.2f} ({time.time() - t1:.0f} s)"
        )
    out = dict(
        motion=res["x"],
        history=h,
        criterion_random=res["criterion_random"],
        tips=np.asarray(hand.tip_names),
        target=np.asarray(args.target),
        joint_speed=np.asarray(args.joint_speed),
        **design.keyframe_motion(hand, setup, s0, res["x"], args.joint_speed),
    )
    if chosen is not None:
        out.update(grasp_qpos=np.asarray(chosen.q), grasp_points_local=np.asarray(chosen.s_true))
    if calibration and args.eval_trials:
        _design_calibration_check(args, hand, setup, s0, spec, res["x"], out, chosen)
    elif args.eval_grasps and not calibration:
        t1 = time.time()
        print(
            f"  Monte-Carlo check: {args.eval_grasps} held-out grasps, qpos noise {args.qpos_noise:g} rad, qvel noise "
            f"{args.qvel_noise:g} rad/s, "
            f"identify started {args.init_error_deg:g} deg off"
        )
        ev = design.evaluate(
            hand,
            setup,
            s0,
            spec,
            res["x"],
            grasps=args.eval_grasps,
            qpos_noise=args.qpos_noise,
            qvel_noise=args.qvel_noise,
            init_error_deg=args.init_error_deg,
            seed=args.seed + 1,
        )
        rows = []
        for name in design.ARMS:
            e = ev[f"err_{name}"] * 1e3
            conv = float(np.mean(ev[f"status_{name}"] == 0))
            rows.append((name, np.median(e), np.percentile(e, 90), conv, float(np.median(ev[f"max_qvel_{name}"]))))
            out[f"eval_err_{name}"] = ev[f"err_{name}"]
            out[f"eval_status_{name}"] = ev[f"status_{name}"]
        print(f"  {'motions':<19} {'median mm':>10} {'p90 mm':>10} {'converged':>10} {'max |qdot|':>11}")
        for r in rows:
            print(f"  {r[0]:<19} {r[1]:>10.3f} {r[2]:>10.3f} {r[3]:>10.3f} {r[4]:>11.3f}")
        print(
            f"  median error ratio random / designed: {rows[1][1] / rows[0][1]:.2f}x; random translations / designed: "
            f"{rows[2][1] / rows[0][1]:.2f}x ({time.time() - t1:.0f} s)"
        )
        out["ratio"] = np.asarray(rows[1][1] / rows[0][1])
        out["ratio_translation"] = np.asarray(rows[2][1] / rows[0][1])
    save_npz(args.out, out)
    fig = os.path.splitext(args.out)[0] + "_report.png"
    design.report_figure(
        out, fig, title=f"{hand.n}-finger hand, m = {args.m}, RMS joint speed {args.joint_speed:g} rad/s"
    )
    print(f"wrote {args.out} (motion, object_twist, qvel at the keyframe, history, eval_*) and {fig}")
    return 0


def _design_calibration_check(args, hand, setup, s0, spec, x, out, chosen=None):
    """``contactjax design --target calibration``'s Monte-Carlo check: self-calibration from
    probing logs with the designed and with random motions (:func:`contactjax.design.evaluate_calibration`);
    prints a table per parameter kind and adds ``eval_*`` to ``out``."""
    import numpy as np

    from . import design

    t1 = time.time()
    print(
        f"  Monte-Carlo check: {args.eval_trials} true hands drawn from the prior, {spec.logs} held-out probing logs "
        f"each, qpos noise {args.qpos_noise:g} rad, qvel noise {args.qvel_noise:g} rad/s"
    )
    ev = design.evaluate_calibration(
        hand, setup, s0, spec, x, trials=args.eval_trials, grasps=chosen, qpos_noise=args.qpos_noise,
        qvel_noise=args.qvel_noise, seed=args.seed + 1, progress=_Progress("calibrating"),
    )  # fmt: skip
    free, prior, n = ev["free"], ev["prior"], hand.n
    kinds = [("radius", slice(0, n), 1e3, "mm"), ("offset", slice(n, 4 * n), 1e3, "mm"),
             ("joint", slice(4 * n, prior.size), math.degrees(1.0), "deg")]  # fmt: skip
    print(f"  {'motions':<10} {'median |err| / prior':>21} " + " ".join(f"{k + ' ' + u:>12}" for k, _, _, u in kinds)
          + f" {'identified':>11}")  # fmt: skip
    med = {}
    for arm in ("designed", "random"):
        e = ev[f"err_{arm}"]
        med[arm] = float(np.median((e / prior)[:, free]))
        cols = []
        for _, sl, unit, _ in kinds:
            f = free[sl]
            cols.append(f"{np.median(e[:, sl][:, f]) * unit:>12.4f}" if f.any() else f"{'-':>12}")
        ident = float(np.mean(ev[f"estimated_{arm}"][:, free].sum(1)))
        print(f"  {arm:<10} {med[arm]:>21.3f} " + " ".join(cols) + f" {ident:>11.1f}")
        for k in ("err", "std", "estimated", "status"):
            out[f"eval_{k}_{arm}"] = ev[f"{k}_{arm}"]
    out.update(eval_prior=prior, eval_free=free, eval_theta=ev["theta"])
    out["ratio"] = np.asarray(med["random"] / med["designed"])
    print(
        f"  median parameter error ratio random / designed: {out['ratio']:.2f}x ({time.time() - t1:.0f} s; "
        f"'identified': posterior std below {_identified_fraction()} of the prior's)"
    )


def _identified_fraction():
    from .calibration import IDENTIFIED

    return f"{IDENTIFIED:g}"


def build_parser():
    p = argparse.ArgumentParser(prog="contactjax", description="contact point identification from joint data")
    sub = p.add_subparsers(dest="command", required=True)
    d = sub.add_parser("demo", help="the paper's section-5 simulation reproduced: table and figures 7-9")
    d.add_argument("--out", default="demo_out", help="folder for the figures (default: demo_out)")
    d.add_argument("--seeds", type=int, default=8, help="noisy logs per joint-noise level (default: 8)")
    d.add_argument(
        "--no-smoother",
        action="store_true",
        help="leave out the whole-log smoother's rows (its own compilation, minutes on a CPU: docs/compile-time.md)",
    )
    d.add_argument("--rich", action="store_true", help="also run a richer probing motion (its own compilation)")
    d.set_defaults(func=cmd_demo)

    tr = sub.add_parser("track", help="online observer (sec. 4): contact estimates at every sample of a joint log")
    tr.add_argument("model", metavar="MODEL.xml", help="MJCF model of the hand (and scene)")
    tr.add_argument(
        "log",
        metavar="LOG.npz",
        help="joint log: qpos (T, nq), qvel (T, nv) (or none: differentiated), optional time (T,)",
    )
    tr.add_argument(
        "--tips",
        required=True,
        help="comma-separated fingertips: geom names, body names (their collision geom) or #K (geom id)",
    )
    tr.add_argument("--out", required=True, metavar="OUT.npz")
    tr.add_argument(
        "--init",
        default=None,
        help="initial u (radians), u1,u2 per tip, as --init=...; default: identify on the first samples",
    )
    tr.add_argument("--init-window", type=int, default=40, help="samples for the initial identification (default: 40)")
    tr.add_argument(
        "--dt", type=float, default=0.025, help="sample interval when the log has no time (default: 0.025 s)"
    )
    tr.add_argument(
        "--max-iter",
        "--iterations",
        dest="max_iter",
        type=int,
        default=1,
        help="Levenberg-Marquardt iterations per cycle (default: 1; --iterations is the old name)",
    )
    tr.add_argument("--meas-std", type=float, default=None, help="data-term std (rad/s, weighted twist; default 3e-4)")
    tr.add_argument("--init-std", type=float, default=None, help="initial contact std along the tip (m; default 5e-3)")
    tr.add_argument("--process-std", type=float, default=None, help="contact random walk (m/sqrt(s); default 2e-4)")
    tr.add_argument(
        "--object-curvature", type=float, default=None, help="prior object curvature at the contacts (1/m; default 0)"
    )
    tr.add_argument("--curvature-std", type=float, default=None, help="its prior std (1/m; 0 = known; default 50)")
    tr.add_argument("--dtype", default="float64")
    tr.add_argument(
        "--grasp", type=int, default=None, help="grasp index of a batched log (from contactjax simulate --grasps)"
    )
    _model_std_argument(tr)
    _log_arguments(tr)
    _strict_mesh_argument(tr)
    tr.set_defaults(func=cmd_track)

    so = sub.add_parser(
        "smooth", help="whole-log smoother: the MAP contact trajectory of a rolling log, no guess needed"
    )
    so.add_argument("model", metavar="MODEL.xml", help="MJCF model of the hand (and scene)")
    so.add_argument(
        "log",
        metavar="LOG.npz",
        help="joint log: qpos (T, nq), qvel (T, nv) (or none: differentiated), optional time (T,)",
    )
    so.add_argument(
        "--tips",
        required=True,
        help="comma-separated fingertips: geom names, body names (their collision geom) or #K (geom id)",
    )
    so.add_argument("--out", required=True, metavar="OUT.npz")
    so.add_argument(
        "--qvel-std",
        type=float,
        default=None,
        help="joint-velocity noise (rad/s; default 2e-3, or --qpos-std times the differentiator's gain for a log "
        "without qvel)",
    )
    so.add_argument(
        "--qpos-std", type=float, default=5e-5, help="joint-angle noise of a log without qvel (rad; default 5e-5)"
    )
    so.add_argument(
        "--meas-std", type=float, default=None, help="data-term floor (rad/s, weighted twist; default 1e-5)"
    )
    so.add_argument("--process-std", type=float, default=None, help="contact random walk (m/sqrt(s); default 2e-4)")
    so.add_argument("--object-curvature", type=float, default=None, help="prior object curvature (1/m; default 0)")
    so.add_argument("--curvature-std", type=float, default=None, help="its prior std (1/m; default 1000: weak)")
    so.add_argument(
        "--max-iter",
        "--iterations",
        dest="max_iter",
        type=int,
        default=60,
        help="Levenberg-Marquardt iterations (default 60; --iterations is the old name)",
    )
    so.add_argument(
        "--lag",
        type=int,
        default=None,
        help="online fixed-lag smoothing: sample k uses the samples up to k + LAG only (default: the whole log)",
    )
    so.add_argument(
        "--dt", type=float, default=0.025, help="sample interval when the log has no time (default 0.025 s)"
    )
    so.add_argument("--dtype", default="float64")
    so.add_argument("--grasp", type=int, default=None, help="grasp index of a batched log")
    _model_std_argument(so, note="; not with --lag")
    _log_arguments(so)
    _strict_mesh_argument(so)
    so.set_defaults(func=cmd_smooth)

    ca = sub.add_parser(
        "calibrate",
        help="the hand's tip sizes, tip centres and joint zeros from rolling or probing logs (self-calibration)",
    )
    ca.add_argument("model", metavar="MODEL.xml", help="MJCF model of the hand (and scene)")
    ca.add_argument("logs", metavar="LOG.npz", nargs="+", help="joint logs: qpos (T, nq), qvel (T, nv), time")
    ca.add_argument(
        "--probing",
        action="store_true",
        help="the logs are probing windows (one grasp held, test motions about it; each --segment piece one "
        "window), identified as identify does; default: rolling logs through the smoother",
    )
    ca.add_argument("--tips", required=True, help="comma-separated fingertips: geom names, body names or #K")
    ca.add_argument("--out", required=True, metavar="calibration.json")
    ca.add_argument(
        "--out-model",
        default=None,
        metavar="corrected.xml",
        help="also write the MJCF with the calibration applied (tips moved and grown, joint refs; reads logged angles)",
    )
    ca.add_argument("--params", default="radius,offset,joint", help="what to estimate (default radius,offset,joint)")
    _model_std_argument(ca, prior=True)
    ca.add_argument("--qvel-std", type=float, default=2e-3, help="joint-velocity noise (rad/s; default 2e-3)")
    ca.add_argument(
        "--segment", type=int, default=None, metavar="K", help="samples per piece (default: the shortest log)"
    )
    ca.add_argument("--grasp", type=int, default=None, help="grasp index of batched logs")
    ca.add_argument("--dtype", default="float64")
    _strict_mesh_argument(ca)
    ca.set_defaults(func=cmd_calibrate)

    i = sub.add_parser("identify", help="contact points of a hand's fingertips from a joint log (qpos, qvel)")
    i.add_argument("model", metavar="MODEL.xml", help="MJCF model of the hand (and scene)")
    i.add_argument(
        "log",
        metavar="LOG.npz",
        help="joint log: qpos (T, nq), qvel (T, nv) (or none: differentiated), optional time (T,)",
    )
    i.add_argument(
        "--tips",
        required=True,
        help="comma-separated fingertips: geom names, body names (their collision geom) or #K (geom id)",
    )
    i.add_argument("--out", required=True, metavar="OUT.npz", help="result file")
    i.add_argument("--contact", default="rolling-twist", help="rolling-twist (default), rolling or sliding")
    i.add_argument("--window", type=int, default=None, metavar="K", help="identify each run of K samples separately")
    i.add_argument("--dtype", default="float64", help="float64 (default) or float32")
    i.add_argument("--starts", type=int, default=32, help="multi-start count of the global search (default 32)")
    i.add_argument(
        "--grasp",
        type=int,
        default=None,
        metavar="K",
        help="for a log of several grasps (qpos (N, T, nq)): the grasp to use",
    )
    _model_std_argument(i)
    _log_arguments(i)
    _strict_mesh_argument(i)
    i.set_defaults(func=cmd_identify)

    sm = sub.add_parser("simulate", help="ground-truth logs: fingers rolling on a moved object")
    sm.add_argument(
        "--engine",
        default="kinematic",
        help="kinematic (exact rolling with twist) or mjx (physics: squeeze + random wrench)",
    )
    sm.add_argument(
        "--scene", required=True, metavar="SCENE.xml", help="MJCF with the hand, a free object and keyframe 0 = a grasp"
    )
    sm.add_argument(
        "--tips",
        required=True,
        help="comma-separated fingertips: geom names, body names (their collision geom) or #K (geom id)",
    )
    sm.add_argument("--object", default="object", help="object geom name (default: object)")
    sm.add_argument(
        "--motion",
        default="paper",
        help="paper (section 5: four 7.5 s sine segments) or rich (every twist component its own frequency)",
    )
    sm.add_argument("--seconds", type=float, default=30.0)
    sm.add_argument("--grasps", type=int, default=1, help="number of grasps (random motions, seeds --seed + k)")
    sm.add_argument("--seed", type=int, default=0)
    sm.add_argument("--substeps", type=int, default=5, help="RK4 steps per 25 ms log interval")
    sm.add_argument(
        "--object-scale",
        default=None,
        metavar="LO,HI",
        help="kinematic: scale the object by a random factor in [LO, HI] per grasp; the fingers close onto it",
    )
    sm.add_argument("--qpos-noise", type=float, default=0.0, help="std of Gaussian noise on the logged qpos (rad)")
    sm.add_argument("--qvel-noise", type=float, default=0.0, help="std of Gaussian noise on the logged qvel (rad/s)")
    sm.add_argument("--force", type=float, default=0.5, help="mjx: max wrench force per component (N, default 0.5)")
    sm.add_argument(
        "--torque", type=float, default=0.04, help="mjx: max wrench torque per component (N m, default 0.04)"
    )
    sm.add_argument("--out", required=True, metavar="OUT.npz")
    _strict_mesh_argument(sm)
    sm.set_defaults(func=cmd_simulate)

    gr = sub.add_parser(
        "grasp", help="a grasp for a scene without one: place an object, close the fingers, write keyframe 0"
    )
    gr.add_argument("scene", metavar="SCENE.xml", help="MJCF of the hand (a Menagerie hand file as published)")
    gr.add_argument(
        "--tips",
        required=True,
        help="comma-separated fingertips: geom names, body names (their collision geom) or #K (geom id)",
    )
    gr.add_argument(
        "--object",
        default="sphere:0.03",
        help="sphere:R, box:HX,HY,HZ, cylinder:R,HALF, capsule:R,HALF, ellipsoid:A,B,C (m) or mesh:PATH[:SCALE] "
        "(default sphere:0.03)",
    )
    gr.add_argument("--at", default=None, metavar="X,Y,Z", help="object centre (m; default: found from the tips)")
    gr.add_argument("--name", default="object", help="name of the object body and geom (default: object)")
    gr.add_argument("--out", required=True, metavar="SCENE_GRASP.xml")
    gr.set_defaults(func=cmd_grasp)

    st = sub.add_parser("study", help="Monte-Carlo sensitivity study over factors from a TOML config")
    st.add_argument("config", metavar="CONFIG.toml", help="study config (see assets/studies/)")
    st.add_argument("--out", default=None, help="result folder (default: CONFIG_out); re-running resumes it")
    st.add_argument("--no-pin", action="store_true", help="do not pin to one CPU core (GPUs, or many host devices)")
    st.add_argument(
        "--coordinator",
        default=None,
        metavar="HOST:PORT",
        help="multi-process study: process 0's address (jax.distributed)",
    )
    st.add_argument(
        "--num-processes", type=int, default=None, metavar="N", help="multi-process study: processes in all"
    )
    st.add_argument(
        "--process-id", type=int, default=None, metavar="K", help="multi-process study: this process, 0..N-1"
    )
    st.set_defaults(func=cmd_study)

    de = sub.add_parser(
        "design", help="optimal probing motions (optax) for a hand at a grasp keyframe, checked by Monte-Carlo"
    )
    de.add_argument(
        "--scene", required=True, metavar="SCENE.xml", help="MJCF with the hand, an object and a grasp keyframe"
    )
    de.add_argument(
        "--tips",
        required=True,
        help="comma-separated fingertips: geom names, body names (their collision geom) or #K (geom id)",
    )
    de.add_argument("--keyframe", default="grasp")
    de.add_argument("--object", default="object", help="object geom name (default: object)")
    de.add_argument("--m", type=int, default=6, help="number of test motions (default 6)")
    de.add_argument(
        "--joint-speed", type=float, default=0.2, help="budget: RMS joint speed over the motions (rad/s, default 0.2)"
    )
    de.add_argument("--max-joint-speed", type=float, default=0.0, help="per-joint speed bound (rad/s; 0 = none)")
    de.add_argument("--criterion", default="a", help="a (A-optimal, default) or d (D-optimal)")
    de.add_argument("--grasps", type=int, default=32, help="design grasps about the keyframe (default 32)")
    de.add_argument(
        "--qpos-jitter", type=float, default=0.05, help="grasp distribution: joint jitter (rad, default 0.05)"
    )
    de.add_argument(
        "--point-jitter-deg",
        type=float,
        default=15.0,
        help="grasp distribution: contact-point jitter (deg, default 15)",
    )
    de.add_argument(
        "--max-iter",
        "--steps",
        dest="max_iter",
        type=int,
        default=200,
        help="Adam steps per restart (default 200; --steps is the old name)",
    )
    de.add_argument("--restarts", type=int, default=2)
    de.add_argument("--lr", type=float, default=0.05)
    de.add_argument(
        "--target",
        default="contacts",
        help="contacts (each grasp's contact points, default) or calibration (the hand model's parameters "
        "from --logs probing logs: self-calibration's information)",
    )
    de.add_argument("--logs", type=int, default=8, help="calibration: probing logs (one grasp each; default 8)")
    de.add_argument("--params", default="radius,offset,joint", help="calibration: what is estimated")
    de.add_argument(
        "--model-std",
        default=None,
        metavar="SPEC",
        help="calibration: the prior std of the model's errors (default radius=0.5mm,offset=0.5mm,joint=0.5deg; "
        "units required: m/mm/um, rad/mrad/deg)",
    )
    de.add_argument("--eval-grasps", type=int, default=1024, help="Monte-Carlo check size (0: skip)")
    de.add_argument(
        "--choose-grasps",
        type=int,
        default=0,
        metavar="POOL",
        help="calibration: choose the --logs grasps too, from POOL candidates about the keyframe (0: random grasps)",
    )
    de.add_argument(
        "--eval-trials", type=int, default=8, help="calibration's check: true hands drawn from the prior (0: skip)"
    )
    de.add_argument("--qpos-noise", type=float, default=5e-5, help="check: encoder noise on qpos (rad)")
    de.add_argument(
        "--qvel-noise",
        type=float,
        default=None,
        help="check: noise on qvel (rad/s; default 3e-3, calibration 2e-3); calibration: also the design's noise model",
    )
    de.add_argument("--init-error-deg", type=float, default=10.0, help="check: identify's initial-guess error (deg)")
    de.add_argument("--seed", type=int, default=0)
    de.add_argument("--out", required=True, metavar="OUT.npz")
    de.set_defaults(func=cmd_design)
    for q in sub.choices.values():
        q.add_argument(
            "--timings",
            action="store_true",
            help="print where the time went: per stage wall, tracing, lowering and XLA compile seconds, "
            "persistent-cache hits and misses, the programs compiled",
        )
    return p


def _exit_on_interrupt(command):
    """Ctrl-C ends the process at once (exit 130, one line).  A KeyboardInterrupt raised while XLA
    compiles or runs a large program unwinds through its runtime and segfaulted seconds later
    (exit 139); outputs are written atomically, so stopping here loses nothing written.

    A Python signal handler runs only when the main thread returns to the interpreter, which it
    does not while one long XLA program (the observer over a whole log) compiles or runs.  So the
    signal also wakes a watcher thread through ``signal.set_wakeup_fd``; XLA releases the GIL while
    it works, and the watcher exits within milliseconds."""
    import signal
    import threading

    def die():
        print(f"contactjax {command}: interrupted", file=sys.stderr, flush=True)
        os._exit(130)

    def watch(fd):
        while True:
            got = os.read(fd, 64)
            if not got or signal.SIGINT in got:
                die()

    try:
        signal.signal(signal.SIGINT, lambda signum, frame: die())
        r, w = os.pipe()
        os.set_blocking(w, False)
        signal.set_wakeup_fd(w, warn_on_full_buffer=False)
    except ValueError:  # not the main thread (an embedding application): leave its handling alone
        return
    threading.Thread(target=watch, args=(r,), daemon=True, name="contactjax-sigint").start()


def _with_timings(args):
    """``--timings``: the command, then its stage breakdown (:mod:`contactjax.timings`) on stdout."""
    from . import timings

    age = timings.process_age()
    with timings.record() as t:
        if age is not None:
            t.stages["start (interpreter, CLI)"] = timings.Stage("start (interpreter, CLI)", wall=age)
        rc = args.func(args)
    if age is not None:
        t.total += age
    print(f"contactjax {args.command}: timings (stages in order; compile seconds as JAX reports them)")
    print(t.report().replace("(outside any stage)", "other (imports, printing)"))
    return rc


def main(argv=None):
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:  # argparse already printed its one-line usage error
        return int(e.code or 0)
    args.argv = list(sys.argv[1:] if argv is None else argv)
    if argv is None:  # the console script, not a test calling main([...])
        _exit_on_interrupt(args.command)
        # progress lines reach a pipe (tee, a log file) as they are printed, not at exit
        sys.stdout.reconfigure(line_buffering=True)
    try:
        if getattr(args, "timings", False):
            return _with_timings(args)
        return args.func(args)
    except CLIError as e:
        print(f"contactjax {args.command}: error: {e}", file=sys.stderr)
        return 2
    except (ValueError, OSError) as e:
        print(f"contactjax {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
