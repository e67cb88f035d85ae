"""Joint velocities from joint positions: a Savitzky-Golay differentiator on irregular timestamps.

Real hand logs often carry joint angles and timestamps only.  :func:`differentiate` fits, at every
sample k, a polynomial of degree ``degree`` in time to the ``window`` samples around it (a centred
window; shifted inward at the ends of the log, never shortened) by least squares, and takes the fit's
derivative at t_k.  The fit is done in each sample's own times, so irregular sampling is exact to the
polynomial degree (no resampling).  For a uniformly sampled log this is the classic Savitzky-Golay
derivative filter.

Joints (MuJoCo's conventions, from the model's joint layout):

* hinge and slide: qvel = d qpos / dt;
* ball (qpos a unit quaternion w, x, y, z; qvel 3): the angular velocity in the joint's local frame.
  Within the window the rotation relative to sample k, r_j = log(q_k^-1 q_j) (a rotation vector in
  the local frame; quaternion signs are aligned first), is fitted, and d r / dt at t_k = omega_local;
* free (qpos: position, quaternion; qvel: world linear velocity, local angular velocity): both.

Noise: for independent qpos noise of std sigma the velocity at sample k has std ``gain_k * sigma``
with gain_k = |w_k| (the filter's weights; :func:`noise_gain`).  Uniform 25 ms sampling, window 9,
degree 3 gives gain 13.5 /s inside the log and up to 43 /s at its first and last samples (so 5e-5 rad
of encoder noise -> 6.8e-4 rad/s); neighbouring samples' errors are correlated (the windows overlap).
The bias is the polynomial's truncation error: for a degree-3 fit it scales as dt^4 |q^(5)|.
"""

from __future__ import annotations

import numpy as np

__all__ = ["DEFAULT_WINDOW", "DEFAULT_DEGREE", "differentiate", "noise_gain", "filter_weights"]

DEFAULT_WINDOW = 9
DEFAULT_DEGREE = 3

HINGE, SLIDE, BALL, FREE = 3, 2, 1, 0  # mujoco.mjtJoint


def _check(times, window, degree, T):
    if isinstance(window, bool) or not isinstance(window, (int, np.integer)) or window < 2:
        raise ValueError(f"window: expected an integer >= 2 samples, got {window!r}")
    if isinstance(degree, bool) or not isinstance(degree, (int, np.integer)) or not 1 <= degree < window:
        raise ValueError(f"degree: expected an integer in 1 .. window - 1 = {window - 1}, got {degree!r}")
    t = np.asarray(times, float)
    if t.shape != (T,):
        raise ValueError(f"times: expected shape ({T},), got {t.shape}")
    if not np.all(np.isfinite(t)):
        raise ValueError("times: non-finite values")
    if T < window:
        raise ValueError(f"window: the log has {T} samples, fewer than the differentiation window of {window}")
    dt = np.diff(t)
    if np.any(dt <= 0):
        k = int(np.flatnonzero(dt <= 0)[0])
        raise ValueError(
            f"times: must increase strictly to differentiate qpos (sample {k + 1}: {t[k + 1]} after {t[k]})"
        )
    return t


def filter_weights(times, window=DEFAULT_WINDOW, degree=DEFAULT_DEGREE, samples=None):
    """Per sample k, the window's sample indices (T, window) and the weights (T, window) with
    d/dt q(t_k) ~= sum_j w_kj q[idx_kj] (a degree-``degree`` least-squares polynomial fit).
    ``samples``: the log's T, when ``times`` must match it (else its own length)."""
    t = _check(times, window, degree, len(np.atleast_1d(times)) if samples is None else samples)
    T = t.shape[0]
    h = window // 2
    start = np.clip(np.arange(T) - h, 0, T - window)
    idx = start[:, None] + np.arange(window)[None]
    scale = float(np.median(np.diff(t)))
    tau = (t[idx] - t[:, None]) / scale  # (T, W), local times in sample intervals (conditioning)
    A = tau[..., None] ** np.arange(degree + 1)  # (T, W, p + 1)
    w = np.linalg.pinv(A)[:, 1, :] / scale  # the row of the linear coefficient: the derivative at 0
    return idx, w


def noise_gain(times, window=DEFAULT_WINDOW, degree=DEFAULT_DEGREE):
    """(T,) std of the differentiated velocity per unit std of independent qpos noise (1/s)."""
    _, w = filter_weights(times, window, degree)
    return np.sqrt(np.sum(w * w, axis=1))


def _quat_mul(a, b):
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        -1,
    )


def _quat_log(q):
    """Rotation vector (..., 3) of unit quaternions (..., 4) (w >= 0 assumed: the short way)."""
    v = q[..., 1:]
    s = np.linalg.norm(v, axis=-1)
    angle = 2.0 * np.arctan2(s, q[..., 0])
    k = np.where(s > 1e-12, angle / np.where(s > 1e-12, s, 1.0), 2.0)  # small angles: 2 v
    return k[..., None] * v


def differentiate(qpos, times, layout, window=DEFAULT_WINDOW, degree=DEFAULT_DEGREE):
    """qvel (T, nv) from qpos (T, nq) and times (T,) (module docstring).

    Args:
      qpos: (T, nq) joint positions.  times: (T,) strictly increasing, seconds (irregular allowed).
      layout: per joint (type, qpos address, dof address), MuJoCo's ``jnt_type``/``jnt_qposadr``/
        ``jnt_dofadr`` (:attr:`contactjax.hands.Hand.joint_layout`); nv is implied by it.
      window: samples per fit (default 9).  degree: polynomial degree (default 3).
    Raises ValueError naming ``times``, ``window`` or ``degree``.
    """
    q = np.asarray(qpos, float)
    T = q.shape[0]
    idx, w = filter_weights(times, window, degree, samples=T)
    nv = sum({FREE: 6, BALL: 3}.get(int(k), 1) for k, _, _ in layout)
    out = np.zeros((T, nv))
    for kind, qa, da in layout:
        kind, qa, da = int(kind), int(qa), int(da)
        if kind in (HINGE, SLIDE):
            out[:, da] = np.sum(w * q[idx, qa], axis=1)
            continue
        if kind == FREE:
            out[:, da : da + 3] = np.einsum("tw,twc->tc", w, q[idx, qa : qa + 3])
            qa, da = qa + 3, da + 3
        quat = q[:, qa : qa + 4]
        quat = quat / np.linalg.norm(quat, axis=1, keepdims=True)
        conj = quat * np.array([1.0, -1.0, -1.0, -1.0])
        rel = _quat_mul(conj[:, None, :], quat[idx])  # (T, W, 4): q_k^-1 q_j
        rel = np.where(rel[..., :1] < 0, -rel, rel)  # the same rotation, the short way
        r = _quat_log(rel)  # (T, W, 3) rotation vectors in the local frame of sample k
        out[:, da : da + 3] = np.einsum("tw,twc->tc", w, r)
    return out
