"""Joint logs in and results out (npz).  Validation with messages that name the problem.

LOG.npz: ``qpos`` (T, nq) and ``qvel`` (T, nv) in the model's own ordering, optional ``time``
(T,); any ``true_*`` arrays (ground truth written by the simulators) are passed through.  A log
without ``qvel`` has its velocities differentiated from ``qpos`` (:mod:`contactjax.velocity`), given
its ``time`` or a sample rate.
"""

from __future__ import annotations

import os
import tempfile

import numpy as np

from . import timings

__all__ = ["load_log", "save_npz", "check_writable", "calibration_dict", "save_calibration", "load_calibration"]


@timings.staged("load the log")
def load_log(
    path, nq: int, nv: int, name: str = "LOG", grasp: int | None = None, velocities=None, rate: float | None = None
) -> dict:
    """Read and check a joint log.  Raises ValueError naming ``name`` (or ``--rate``) and the problem.

    A log of several grasps (``qpos`` (N, T, nq), as ``contactjax simulate --grasps N`` writes)
    needs ``grasp``: that grasp's arrays are returned (every array with leading axis N is sliced).

    velocities: ``f(qpos (T, nq), time (T,)) -> qvel (T, nv)`` (e.g. :meth:`Hand.joint_velocities`)
      for a log without ``qvel``; then ``data["qvel_source"]`` is ``"differentiated"``.  Without it,
      a log must have ``qvel``.
    rate: samples per second of a log without ``time`` (its time becomes k / rate); refused for a
      log that has its own ``time``.
    """
    if not os.path.isfile(path):
        raise ValueError(f"{name}: no such file: {path}")
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: np.asarray(z[k]) for k in z.files}
    except Exception as e:  # zipfile.BadZipFile, ValueError, pickle refusals, ...
        raise ValueError(f"{name}: {path} is not a readable npz file ({type(e).__name__})") from None
    found = ", ".join(sorted(data)) or "nothing"
    if "qpos" not in data:
        raise ValueError(f"{name}: {path} has no array 'qpos' (found: {found})")
    if rate is not None:
        if not (isinstance(rate, (int, float)) and np.isfinite(rate) and rate > 0):
            raise ValueError(f"--rate: expected a positive sample rate in Hz, got {rate}")
        if "time" in data:
            raise ValueError(f"--rate: {path} has its own 'time'; leave --rate out")
    derive = "qvel" not in data
    if derive:
        if velocities is None:
            raise ValueError(f"{name}: {path} has no array 'qvel' (found: {found})")
        if "time" not in data and rate is None:
            raise ValueError(
                f"{name}: {path} has no 'qvel' and no 'time' to differentiate qpos by (found: {found}); give --rate HZ "
                f"for a log sampled at a fixed rate"
            )
        data["qvel"] = np.zeros(np.shape(data["qpos"])[:-1] + (nv,))  # placeholder: shapes are checked first
    qpos, qvel = data["qpos"], data["qvel"]
    if qpos.ndim == 3:
        N = qpos.shape[0]
        if grasp is None:
            raise ValueError(f"{name}: {path} holds {N} grasps (qpos {qpos.shape}); pick one with --grasp K")
        if not 0 <= grasp < N:
            raise ValueError(f"--grasp {grasp}: the log holds grasps 0..{N - 1}")
        data = {
            k: (v[grasp] if v.ndim >= 1 and v.shape[0] == N and k not in ("time", "tips") else v)
            for k, v in data.items()
        }
        qpos, qvel = data["qpos"], data["qvel"]
    elif grasp not in (None, 0):
        raise ValueError(f"--grasp {grasp}: the log holds one grasp")
    for key, arr, width, dim in (("qpos", qpos, nq, "nq"), ("qvel", qvel, nv, "nv")):
        if arr.ndim != 2:
            raise ValueError(f"{name}: {key} must be 2-D (T, {width}), got shape {arr.shape}")
        if arr.shape[1] != width:
            raise ValueError(f"{name}: {key} has {arr.shape[1]} columns but the model has {dim} = {width}")
        if not np.issubdtype(arr.dtype, np.number) or np.iscomplexobj(arr):
            raise ValueError(f"{name}: {key} is not real numeric (dtype {arr.dtype})")
    if qpos.shape[0] != qvel.shape[0]:
        raise ValueError(f"{name}: qpos has {qpos.shape[0]} samples but qvel has {qvel.shape[0]}")
    for key, arr in (("qpos", qpos), ("qvel", qvel)):
        bad = ~np.isfinite(arr)
        if bad.any():
            t, j = np.argwhere(bad)[0]
            raise ValueError(f"{name}: {key} has {int(bad.sum())} non-finite values (first at sample {t}, column {j})")
    if "time" in data:
        if not np.issubdtype(np.asarray(data["time"]).dtype, np.number) or np.iscomplexobj(data["time"]):
            raise ValueError(f"{name}: time is not real numeric (dtype {np.asarray(data['time']).dtype})")
        time = np.asarray(data["time"], float)
        if time.shape != (qpos.shape[0],):
            raise ValueError(f"{name}: time must have shape ({qpos.shape[0]},), got {time.shape}")
        if not np.all(np.isfinite(time)):
            bad = np.flatnonzero(~np.isfinite(time))
            raise ValueError(f"{name}: time has {bad.size} non-finite values (first at sample {bad[0]})")
    data["qpos"] = qpos.astype(float)
    data["qvel"] = qvel.astype(float)
    if rate is not None:
        data["time"] = np.arange(qpos.shape[0]) / float(rate)
    if derive:
        if qpos.shape[0] > 1 and float(np.max(np.ptp(data["qpos"], axis=0))) <= 1e-12:
            raise ValueError(
                f"{name}: {path} has no 'qvel', and its qpos does not change (the hand holds one configuration): "
                f"differentiated velocities would be zero; a log of probing motions at one configuration needs its qvel"
            )
        try:
            data["qvel"] = np.asarray(velocities(data["qpos"], np.asarray(data["time"], float)), float)
        except ValueError as e:
            msg = str(e)
            msg = msg.replace("window:", "--diff-window:", 1).replace("times:", "time:", 1)  # the file's key
            raise ValueError(f"{name}: {msg}") from None
        data["qvel_source"] = np.asarray("differentiated")
    return data


def check_writable(path, name: str = "--out", inputs=()) -> None:
    """Fail before any computation if ``path`` cannot be written as an output file: its folder
    missing or read-only, the path a folder, or the path one of the ``inputs`` (which writing the
    result would replace).  ValueError naming the argument."""
    full = os.path.abspath(path)
    folder = os.path.dirname(full)
    if not os.path.isdir(folder):
        raise ValueError(f"{name}: folder does not exist: {folder}")
    if os.path.isdir(full):
        raise ValueError(f"{name}: {path} is a folder, not a file")
    for inp in inputs:
        if inp is None:
            continue
        if os.path.exists(full) and os.path.exists(inp):
            same = os.path.samefile(inp, full)
        else:
            same = os.path.abspath(inp) == full
        if same:
            raise ValueError(f"{name}: {path} is an input of this command; writing it would replace it")
    if not os.access(folder, os.W_OK):
        raise ValueError(f"{name}: cannot write in {folder} (permission denied)")


def _open_mode(path):
    """mkstemp creates a file 0600; give it the mode an ordinary open() would (the umask)."""
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(path, 0o666 & ~umask)


@timings.staged("write")
def save_npz(path, arrays: dict, name: str = "--out") -> None:
    """Write ``arrays`` to ``path`` atomically (a temporary file in the same folder, then a
    rename), so that an interrupted or failed run leaves nothing half-written."""
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise ValueError(f"{name}: folder does not exist: {folder}")
    if os.path.isdir(path):
        raise ValueError(f"{name}: {path} is a folder, not a file")
    try:
        fd, tmp = tempfile.mkstemp(suffix=".npz", dir=folder)
    except OSError as e:
        raise ValueError(f"{name}: cannot write in {folder} ({e.strerror})") from None
    try:
        _open_mode(tmp)
        with os.fdopen(fd, "wb") as f:
            np.savez(f, **arrays)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


#: the calibration file's schema version (docs/calibration.md); bump on an incompatible change
CALIBRATION_SCHEMA = 1


def calibration_dict(cal, hand, logs=(), model=None) -> dict:
    """The calibration file's content (docs/calibration.md) from :func:`contactjax.logs.calibrate_logs`'s
    result: per tip ``radius_scale`` (the tip's size times it; the growth in metres as
    ``radius_growth``) and ``offset`` (metres, tip geom frame: the true centre is the model's moved
    by it), per joint ``offset`` (rad: true angle = logged + offset), each with its ``std``; the
    parameters asked for that the logs do not inform under ``unidentified`` (their values are the
    MAP's, what the informed combinations imply with the uninformed directions at the prior's
    mean; not a measurement of them), each with its reason under ``reasons``."""
    r = cal.result
    n = hand.n
    th, sd, est = (np.asarray(x) for x in (r.theta, r.std, r.estimated))
    tips = {}
    for i, name in enumerate(hand.tip_names):
        size = float(hand.surfaces[i].size())
        off = th[n + 3 * i : n + 3 * i + 3]
        tips[name] = {
            "radius_scale": 1.0 + float(th[i]) / size,
            "radius_growth": float(th[i]),
            "offset": [float(x) for x in off],
            "std": {
                "radius_scale": float(sd[i]) / size,
                "radius_growth": float(sd[i]),
                "offset": [float(x) for x in sd[n + 3 * i : n + 3 * i + 3]],
            },
            "estimated": {"radius": bool(est[i]), "offset": bool(est[n + 3 * i : n + 3 * i + 3].any())},
        }
    names_j, _ = hand.offset_joints
    joints = {
        name: {"offset": float(th[4 * n + j]), "std": float(sd[4 * n + j]), "estimated": bool(est[4 * n + j])}
        for j, name in enumerate(names_j)
    }
    return {
        "schema": CALIBRATION_SCHEMA,
        "model": None if model is None else os.path.basename(str(model)),
        "tips": tips,
        "joints": joints,
        "unidentified": cal.unidentified(),
        "reasons": cal.reasons(),
        "logs": [str(x) for x in logs],
        "segments": [list(s) for s in cal.segments],
        "cost": float(r.cost),
        "dof": float(r.dof),
        "status": "converged" if int(r.status) == 0 else "max_iterations",
    }


@timings.staged("write")
def save_calibration(path, content: dict, name: str = "--out") -> None:
    """Write a calibration file atomically (JSON)."""
    import json

    write_text(path, json.dumps(content, indent=2, allow_nan=False) + "\n", name)


@timings.staged("write")
def write_text(path, text: str, name: str = "--out") -> None:
    """Write a text file atomically (a temporary file in the same folder, then a rename)."""
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise ValueError(f"{name}: folder does not exist: {folder}")
    suffix = os.path.splitext(str(path))[1]
    try:
        fd, tmp = tempfile.mkstemp(dir=folder, prefix=".tmp-", suffix=suffix)
    except OSError as e:
        raise ValueError(f"{name}: cannot write in {folder} ({e.strerror})") from None
    try:
        _open_mode(tmp)
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def calibration_summary(theta, n: int) -> str:
    """One line on a calibration's parameters theta (4n + k,) (:func:`load_calibration`'s order):
    the n tip sizes (mm), the largest tip-centre offset (mm) and the largest joint offset (deg)."""
    theta = np.asarray(theta, float)
    return (
        f"tip sizes {', '.join(f'{x * 1e3:+.3f}' for x in theta[:n])} mm, "
        f"largest tip-centre offset {np.abs(theta[n : 4 * n]).max() * 1e3:.3f} mm, "
        f"largest joint offset {np.degrees(np.abs(theta[4 * n :]).max(initial=0.0)):.3f} deg"
    )


def load_calibration(path, hand, name: str = "--calibration"):
    """(theta (4n + k,), the tips' and joints' names) from a calibration file for ``hand``, in
    :data:`contactjax.model_error.KINDS` order.  Raises ValueError naming ``name`` and the problem:
    not JSON, another schema, a calibration that did not converge (``status`` other than
    ``converged``), a tip or joint the hand does not have (or one of its tips missing), a value
    that is not a finite number."""
    import json
    import math

    if not os.path.isfile(path):
        raise ValueError(f"{name}: no such file: {path}")
    try:
        with open(path) as f:
            d = json.load(f, parse_constant=lambda c: float("nan"))
    except (OSError, ValueError) as e:
        raise ValueError(f"{name}: {path} is not a readable JSON calibration file ({type(e).__name__})") from None
    if not isinstance(d, dict) or d.get("schema") != CALIBRATION_SCHEMA:
        raise ValueError(f"{name}: {path} is not a contactjax calibration file (schema {CALIBRATION_SCHEMA})")
    status = d.get("status", "converged")
    if status != "converged":
        raise ValueError(
            f"{name}: {path} did not converge (status {status}): its values are not a calibration; "
            f"calibrate again (more or longer logs, fewer --params)"
        )
    tips, joints = d.get("tips"), d.get("joints", {})
    if not isinstance(tips, dict) or not isinstance(joints, dict):
        raise ValueError(f"{name}: {path}: 'tips' and 'joints' must be objects")
    n = hand.n
    names_j, _ = hand.offset_joints
    extra = sorted(set(tips) - set(hand.tip_names))
    missing = [t for t in hand.tip_names if t not in tips]
    if extra or missing:
        raise ValueError(
            f"{name}: {path} is for another hand: tips {extra or missing} "
            f"({'not in this hand' if extra else 'missing from the file'}; this hand's: {', '.join(hand.tip_names)})"
        )
    bad_j = sorted(set(joints) - set(names_j))
    if bad_j:
        raise ValueError(f"{name}: {path} is for another hand: joints {bad_j} are not in this hand")

    def number(x, where):
        if isinstance(x, bool) or not isinstance(x, int | float) or not math.isfinite(x):
            raise ValueError(f"{name}: {path}: {where} must be a finite number, got {x!r}")
        return float(x)

    theta = np.zeros(4 * n + len(names_j))
    for i, t in enumerate(hand.tip_names):
        e = tips[t]
        if not isinstance(e, dict):
            raise ValueError(f"{name}: {path}: tips.{t} must be an object")
        size = float(hand.surfaces[i].size())
        scale = number(e.get("radius_scale", 1.0), f"tips.{t}.radius_scale")
        if scale <= 0:
            raise ValueError(f"{name}: {path}: tips.{t}.radius_scale must be > 0, got {scale}")
        theta[i] = (scale - 1.0) * size
        off = e.get("offset", [0.0, 0.0, 0.0])
        if not isinstance(off, list) or len(off) != 3:
            raise ValueError(f"{name}: {path}: tips.{t}.offset must be 3 numbers (metres)")
        theta[n + 3 * i : n + 3 * i + 3] = [number(x, f"tips.{t}.offset") for x in off]
    for j, jn in enumerate(names_j):
        if jn in joints:
            e = joints[jn]
            if not isinstance(e, dict):
                raise ValueError(f"{name}: {path}: joints.{jn} must be an object")
            theta[4 * n + j] = number(e.get("offset", 0.0), f"joints.{jn}.offset")
    return theta
