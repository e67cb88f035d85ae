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

__all__ = ["load_log", "save_npz", "check_writable"]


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
            raise ValueError(f"{name}: {msg.replace('window:', '--diff-window:', 1)}") from None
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
        # mkstemp creates the file 0600; give it the mode an ordinary open() would (umask)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        with os.fdopen(fd, "wb") as f:
            np.savez(f, **arrays)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise
