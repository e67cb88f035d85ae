"""Whole joint logs: identification by windows and online tracking, with their output arrays.

The library side of ``contactjax identify`` and ``contactjax track`` (the CLI only parses, calls
these and writes the result).  Data flow: joint log (qpos, qvel) -> fingertip poses and twists
(:meth:`contactjax.hands.Hand.log_kinematics`, MJX) -> :func:`contactjax.identify` per window or
:func:`contactjax.observer.track` -> a dict of NumPy arrays ready for :func:`contactjax.io.save_npz`.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import timings
from .contact import get_model
from .solution import Solution, Status
from .solve import identify, min_samples

__all__ = [
    "LogIdentification",
    "LogCalibration",
    "NoiseFit",
    "calibrate_logs",
    "fit_qvel_std",
    "identify_log",
    "track_log",
    "smooth_log",
    "status_names",
]


def status_names() -> np.ndarray:
    """The :class:`Status` names by code, for output files."""
    return np.asarray([s.name.lower() for s in Status])


class LogIdentification(NamedTuple):
    """solution: :class:`Solution` with a leading window axis W.  window: samples per window K.
    window_start: (W,) first sample of each window.  unused: samples at the end of the log that do
    not fill a window (not used).  contact: the contact model's name."""

    solution: Solution
    window: int
    window_start: np.ndarray
    unused: int
    contact: str
    sensitivity: object = None
    joint_names: tuple = ()

    def sensitivity_summary(self, tip_names) -> dict | None:
        """The largest contact displacement per unit of model error over every window and tip:
        {"radius": m per m of tip-size error, "offset": m per m of tip-centre offset (the worst
        direction), "joint": m per rad of one joint's zero offset, "joint_name": that joint}, or
        None without a sensitivity (windows whose solution is not finite are left out)."""
        if self.sensitivity is None:
            return None
        J = np.asarray(self.sensitivity.point)  # (W, n, 3, K)
        ok = np.isfinite(J).all(axis=(1, 2, 3)) & np.isfinite(np.asarray(self.solution.point)).all(axis=(1, 2))
        if not ok.any():
            return None
        J = J[ok]
        n = len(tip_names)
        radius = float(np.linalg.norm(J[..., :n], axis=-2).max())
        off = J[..., n : 4 * n].reshape(J.shape[:-1] + (n, 3))  # (W, n, 3, n, 3)
        offset = float(np.linalg.svd(np.moveaxis(off, -2, 1), compute_uv=False).max())
        out = {"radius": radius, "offset": offset}
        if J.shape[-1] > 4 * n:
            per = np.linalg.norm(J[..., 4 * n :], axis=-2).max(axis=(0, 1))
            out.update(joint=float(per.max()), joint_name=self.joint_names[int(np.argmax(per))])
        return out

    def arrays(self, tip_names, times=None) -> dict:
        """The result as a dict of NumPy arrays (the ``contactjax identify`` output file)."""
        s = self.solution
        out = {
            k: np.asarray(getattr(s, k))
            for k in (
                "point",
                "point_local",
                "normal",
                "normal_local",
                "u",
                "frame",
                "cost",
                "status",
                "iterations",
                "rcond",
                "point_cov",
                "point_cov_model",
                "u_cov",
                "object_twist",
                "runner_up_point_local",
                "runner_up_point",
                "runner_up_cost",
            )
        }
        out.update(
            window_start=self.window_start,
            tips=np.asarray(tip_names),
            contact=np.asarray(self.contact),
            status_names=status_names(),
        )
        if times is not None:
            out["window_time"] = np.asarray(times)[self.window_start]
        return out


def identify_log(
    hand,
    qpos,
    qvel,
    *,
    window: int | None = None,
    contact="rolling-twist",
    dtype="float64",
    n_starts: int = 32,
    model_std=None,
    sensitivity: bool = False,
) -> LogIdentification:
    """Identify the contacts of a joint log, the whole log or every run of ``window`` samples.

    Args:
      hand: :class:`contactjax.hands.Hand` (its tips are the surfaces).  qpos: (T, nq), qvel (T, nv).
      window: samples per window (None: the whole log is one window).  contact: contact model.
      dtype: ``"float64"`` (needs ``jax_enable_x64``) or ``"float32"``.  n_starts: multi-start count
        of the global search (every window is searched globally).
      model_std: optional :class:`contactjax.ModelUncertainty`: the hand model's error enters the
        error bars (``point_cov`` and ``point_cov_model``; joint offsets for
        :attr:`Hand.offset_joints`).
      sensitivity: also return the contacts' sensitivity to the model
        (:class:`contactjax.Sensitivity`, every tip and offset joint; implied by ``model_std``).
    Returns:
      :class:`LogIdentification`.  Raises ValueError naming ``window``/``contact``/``n_starts``/
      ``model_std``.
    """
    from .model_error import ModelUncertainty
    from .solve import with_model_covariance

    if model_std is not None:
        if not isinstance(model_std, ModelUncertainty):
            raise ValueError(f"model_std: expected a contactjax.ModelUncertainty, got {type(model_std).__name__}")
        model_std = model_std.checked()
    model = get_model(contact)
    if int(n_starts) < 1:
        raise ValueError(f"n_starts: expected a positive integer, got {n_starts}")
    T, n = int(np.shape(qpos)[0]), hand.n
    if window is not None and int(window) < 1:
        raise ValueError(f"window: expected a positive number of samples, got {window}")
    K = T if window is None else int(window)
    need = min_samples(n, model)
    if K < need:
        what = f"window {K}" if window is not None else f"the log's {T} samples"
        raise ValueError(f"{what}: too few samples for {n} fingers with {model.name!r} contacts (need at least {need})")
    if K > T:
        raise ValueError(f"window: {K} samples is longer than the log ({T} samples)")
    W = T // K
    dt = jnp.dtype(dtype)
    poses, twists = _kinematics(hand, qpos, qvel, dt)
    poses = poses[: W * K].reshape(W, K, n, 4, 4)
    twists = twists[: W * K].reshape(W, K, n, 6)
    qw = jnp.asarray(qpos, dt)[: W * K].reshape(W, K, -1)
    vw = jnp.asarray(qvel, dt)[: W * K].reshape(W, K, -1)
    if W > 1:
        # windows are independent problems: run them padded to their count's bucket (copies of
        # the last window, dropped from the answer), so one compiled program serves every log
        # length with the same window and bucket
        from .runtime import length_bucket, pad_with_last

        poses, twists, qw, vw = pad_with_last((poses, twists, qw, vw), length_bucket(W, least=8))
    with timings.stage("identify"):
        if W == 1:  # one grasp: the per-grasp program (it compiles faster than the batch kernel)
            sol = jax.tree_util.tree_map(
                lambda x: x[None],
                identify(
                    hand.surfaces, poses[0], twists[0], contact=model.free, n_starts=n_starts, keepout=hand.keepout
                ),
            )
        else:  # many windows: a batch (identify picks the structure-of-arrays kernel where it applies)
            sol = identify(hand.surfaces, poses, twists, contact=model.free, n_starts=n_starts, keepout=hand.keepout)
        sol = timings.ready(sol)
    sens, names = None, ()
    if sensitivity or (model_std is not None and model_std.any):
        sens, names = _identify_sensitivity(hand, qw, vw, poses, twists, sol, model)
        if model_std is not None and model_std.any:
            sol = with_model_covariance(sol, sens, model_std)
        sens = jax.tree_util.tree_map(lambda x: np.asarray(x)[:W], sens)
    sol = jax.tree_util.tree_map(lambda x: np.asarray(x)[:W], sol)
    return LogIdentification(sol, K, np.arange(W) * K, T - W * K, model.name, sens, tuple(names))


_JITTED = {}


def _jitted(name, fn, static=()):
    """One ``jax.jit`` of ``fn`` per process (``static`` argument names), so that a second log of
    the same shapes runs the compiled program without tracing it again."""
    if name not in _JITTED:
        _JITTED[name] = jax.jit(fn, static_argnames=static)
    return _JITTED[name]


def _kinematics(hand, qpos, qvel, dt):
    """The log's tip poses and twists through MJX, as the stages "MJX model" and "kinematics"."""
    with timings.stage("MJX model"):
        hand.mjx_model(dt)
    with timings.stage("kinematics"):
        return timings.ready(hand.log_kinematics(jnp.asarray(qpos, dt), jnp.asarray(qvel, dt)))


def _identify_sensitivity(hand, q, v, poses, twists, sol, model):
    """identify_log's sensitivity to the hand model, every tip and offset joint (the stage "model
    sensitivity"): (Sensitivity, the joints' names).  q (W, K, nq), v (W, K, nv): the windows'
    joint samples, as poses and twists (W, K, n, ...)."""
    from .solve import model_sensitivity

    with timings.stage("model sensitivity"):
        names, _ = hand.offset_joints
        W = q.shape[0]
        jt = hand.joint_tangents(q, v) if names else None
        if W == 1:
            one = jax.tree_util.tree_map(lambda x: x[0], sol)
            jt1 = None if jt is None else tuple(x[:, 0] for x in jt)
            sens = model_sensitivity(
                hand.surfaces, poses[0], twists[0], one, model.free, keepout=hand.keepout, joint_tangents=jt1
            )
            sens = jax.tree_util.tree_map(lambda x: x[None], sens)
        else:
            sens = model_sensitivity(
                hand.surfaces, poses, twists, sol, model.free, keepout=hand.keepout, joint_tangents=jt
            )
        return timings.ready(sens), names


def track_log(
    hand,
    qpos,
    qvel,
    times=None,
    *,
    init=None,
    init_window: int = 40,
    dt: float = 0.025,
    weights=None,
    max_iter: int = 1,
    dtype="float64",
    on_init=None,
    model_std=None,
):
    """Run the online observer over a joint log.

    Args:
      hand: :class:`contactjax.hands.Hand`.  qpos (T, nq), qvel (T, nv), times: optional (T,) (s).
      init: optional (n, 2) initial u (radians); default: :func:`contactjax.identify` on the first
        ``init_window`` samples.  dt: sample interval without ``times``.
      weights, max_iter: see :func:`contactjax.observer.observer_step`.
      on_init: optional callable, given ``how`` once the initial contacts are known and before the
        observer runs (the CLI prints it, so progress shows while the long observer program runs).
      model_std: optional :class:`contactjax.ModelUncertainty`: the hand model's error in the error
        bars (``point_cov`` += J Sigma J^T, and ``point_cov_model``), by forward-mode derivatives
        through the observer (:func:`contactjax.observer.model_sensitivity`; causal, the start held).
    Returns:
      (estimate, u0, how): the :class:`contactjax.observer.Estimate` (NumPy, leading axis T), the
      initial u and a sentence saying where it came from.  Raises ValueError naming the argument.
    """
    from .model_error import ModelUncertainty
    from .observer import ObserverWeights, track

    if model_std is not None and not isinstance(model_std, ModelUncertainty):
        raise ValueError(f"model_std: expected a contactjax.ModelUncertainty, got {type(model_std).__name__}")
    spec = None if model_std is None else model_std.checked()
    T, n = int(np.shape(qpos)[0]), hand.n
    dt_ = jnp.dtype(dtype)
    if int(max_iter) < 1:
        raise ValueError(f"max_iter: expected a positive integer, got {max_iter}")
    if not (np.isfinite(dt) and dt > 0):
        raise ValueError(f"dt: expected a positive number of seconds, got {dt}")
    if times is not None and not np.all(np.diff(np.asarray(times, float)) > 0):
        k = int(np.flatnonzero(~(np.diff(np.asarray(times, float)) > 0))[0])
        raise ValueError(
            f"times: sample times must increase strictly (the observer integrates over them); sample {k + 1} is "
            f"at {float(times[k + 1]):g} s after {float(times[k]):g} s"
        )
    poses, twists = _kinematics(hand, qpos, qvel, dt_)
    if init is not None:
        u0 = np.asarray(init, float)
        if u0.shape != (n, 2) or not np.all(np.isfinite(u0)) or np.abs(u0).max() > 1e3:
            raise ValueError(
                f"init: expected {2 * n} finite numbers (u1, u2 per tip: radians, or metres along a capsule; "
                f"|u| <= 1e3), got {np.ravel(init).tolist()}"
            )
        how = "given"
    else:
        need = min_samples(n, "rolling-twist")
        if init_window < need:
            raise ValueError(f"init_window: must be at least {need} samples for {n} fingers")
        if init_window > T:
            raise ValueError(f"init_window: {init_window} is longer than the log ({T} samples)")
        with timings.stage("identify (start window)"):
            sol0 = identify(hand.surfaces, poses[:init_window], twists[:init_window], keepout=hand.keepout)
        u0 = np.asarray(sol0.u)
        st = Status(int(sol0.status)).name.lower()
        if not np.all(np.isfinite(u0)):
            raise ValueError(
                f"init: the first {init_window} samples do not identify the contacts (status {st}); pass init"
            )
        how = f"identify on the first {init_window} samples (status {st})"
    if on_init is not None:
        on_init(how)
    # the observer is causal: the log runs padded to its length bucket (copies of its last sample
    # after the end, dropped from the answer), so one compiled program serves every length of it
    from .runtime import length_bucket, pad_with_last

    Tb = length_bucket(T)
    poses, twists = pad_with_last((poses, twists), Tb)
    if times is not None:
        t = np.asarray(times, float)
        step = t[-1] - t[-2] if T > 1 else dt
        times = jnp.asarray(np.concatenate([t, t[-1] + step * np.arange(1, Tb - T + 1)]), dt_)
    kw = dict(dt=dt, weights=ObserverWeights() if weights is None else weights, max_iter=max_iter)
    with timings.stage("track"):
        # jitted whole (an eager scan is traced and looked up again on every call)
        run = _jitted("track", track, ("max_iter",))
        est = timings.ready(run(hand.surfaces, poses, twists, times, init=jnp.asarray(u0, dt_), **kw))
        est = jax.tree_util.tree_map(lambda x: x[:T], est)
    if spec is not None and spec.any:
        from .model_error import variances
        from .observer import model_sensitivity

        with timings.stage("model sensitivity"):
            jt = None
            if spec.joint_offset_std > 0:
                qp, qv = pad_with_last((jnp.asarray(qpos, dt_), jnp.asarray(qvel, dt_)), Tb)
                jt = hand.joint_tangents(qp, qv)
            S = model_sensitivity(
                hand.surfaces, poses, twists, times, init=jnp.asarray(u0, dt_), joint_tangents=jt, **kw
            )
            S = timings.ready(S)[:T]
        var = variances(spec, n, S.shape[-1] - 4 * n, S.dtype)
        C = jnp.einsum("tnak,k,tnbk->tnab", S, var, S)
        est = est._replace(point_cov=est.point_cov + C, point_cov_model=C)
    return jax.tree_util.tree_map(np.asarray, est), u0, how


class NoiseFit(NamedTuple):
    """The smoother with its joint-velocity noise estimated from the log (:func:`fit_qvel_std`).

    smoothed: :class:`contactjax.smoother.Smoothed` (NumPy), the last refit with its error bars
    scaled by ``factor``; qvel_std: the noise level (rad/s) the last refit used; factor: that
    fit's remaining variance factor max(1, cost / dof); refits: smoother runs made (1-4)."""

    smoothed: object
    qvel_std: float
    factor: float
    refits: int


def fit_qvel_std(hand, qpos, qvel, times=None, *, qvel_std: float = 2e-3, max_refits: int = 4, **kw) -> NoiseFit:
    """The smoother on a log whose joint-velocity noise is not known: start from ``qvel_std``,
    and while the fit's a-posteriori variance factor f = cost / dof exceeds 1.2, scale the noise
    by sqrt(f) and smooth again (a variance-component estimate: the data term carries the noise,
    the process and curvature priors do not, so a single rescaling of the bars undershoots:
    benchmarks/RESULTS.md, "The noise level from the log").  The last fit's
    remaining factor (>= 1) then scales its point covariances
    (:func:`contactjax.smoother.scaled_to_the_fit`), so the answer never claims less than the data
    show.  Each refit reuses the first run's compiled program (the noise is a traced number).

    Args:
      hand, qpos, qvel, times: as :func:`smooth_log`; ``qvel_std`` the starting guess (rad/s, > 0);
      max_refits: at most this many smoother runs; ``kw``: :func:`smooth_log`'s other options.
    Returns:
      :class:`NoiseFit`.
    """
    from .smoother import scaled_to_the_fit

    if not (np.isfinite(qvel_std) and qvel_std > 0):
        raise ValueError(f"qvel_std: expected a finite starting guess > 0 rad/s, got {qvel_std}")
    if int(max_refits) != max_refits or max_refits < 1:
        raise ValueError(f"max_refits: expected a positive integer, got {max_refits}")
    s, runs = float(qvel_std), 0
    while True:
        out = smooth_log(hand, qpos, qvel, times, qvel_std=s, **kw)
        runs += 1
        cost, dof = float(out.cost), float(out.dof)
        f = cost / dof if np.isfinite(cost) and dof > 0 else 1.0
        if f <= 1.2 or runs >= max_refits:
            break
        s *= float(np.sqrt(f))
    out, factor = scaled_to_the_fit(out)
    return NoiseFit(out, s, float(factor), runs)


def smooth_log(
    hand,
    qpos,
    qvel,
    times=None,
    *,
    qvel_std: float | None = 2e-3,
    dt: float = 0.025,
    weights=None,
    dtype="float64",
    max_iter: int = 60,
    lag: int | None = None,
    model_std=None,
):
    """The whole-log smoother (:func:`contactjax.smoother.smooth`) on a joint log; with ``lag`` the
    online fixed-lag smoother (:func:`contactjax.smoother.fixed_lag`: sample k from samples <= k + lag).

    Args:
      hand: :class:`contactjax.hands.Hand`.  qpos (T, nq), qvel (T, nv), times: optional (T,) (s).
      qvel_std: rad/s, joint-velocity noise; mapped to fingertip-twist covariances through the
        hand's Jacobians at every logged configuration (:func:`contactjax.smoother.twist_covariance`).
        Joint-angle noise moves the contacts by about a link length times its std (micrometres for
        encoders) and is left to the floor ``weights.meas_std``.  ``None``: not known: estimated
        from the log (:func:`fit_qvel_std`, which also says what it found), and the error bars
        never claim less than the data show.
      weights: :class:`contactjax.smoother.SmootherWeights`.  No initial guess is needed.
      model_std: optional :class:`contactjax.ModelUncertainty`: the hand model's error in the error
        bars (``point_cov`` and ``point_cov_model``; joint zeros through
        :meth:`contactjax.hands.Hand.joint_tangents`); the whole-log smoother only (not ``lag``).
    Returns:
      :class:`contactjax.smoother.Smoothed` (NumPy).  Raises ValueError naming the argument.
    """
    from .model_error import ModelUncertainty
    from .smoother import fixed_lag, smooth, twist_covariance

    if model_std is not None and not isinstance(model_std, ModelUncertainty):
        raise ValueError(f"model_std: expected a contactjax.ModelUncertainty, got {type(model_std).__name__}")
    if model_std is not None and lag is not None:
        raise ValueError("model_std: the fixed-lag smoother (lag) does not take a model uncertainty yet")
    kw = dict(dt=dt, weights=weights, dtype=dtype, max_iter=max_iter, lag=lag, model_std=model_std)
    if qvel_std is None:
        return fit_qvel_std(hand, qpos, qvel, times, **kw).smoothed
    if not (np.isfinite(qvel_std) and qvel_std >= 0):
        raise ValueError(f"qvel_std: expected a finite number >= 0, got {qvel_std}")
    if not (np.isfinite(dt) and dt > 0):
        raise ValueError(f"dt: expected a positive number of seconds, got {dt}")
    if int(max_iter) < 1:
        raise ValueError(f"max_iter: expected a positive integer, got {max_iter}")
    if lag is not None and (int(lag) != lag or lag < 0):
        raise ValueError(f"lag: expected an integer >= 0 samples, got {lag}")
    dt_ = jnp.dtype(dtype)
    poses, twists = _kinematics(hand, qpos, qvel, dt_)
    qpos, qvel = jnp.asarray(qpos, dt_), jnp.asarray(qvel, dt_)
    with timings.stage("twist covariance"):
        cov = timings.ready(twist_covariance(hand, qpos, qvel_std)) if qvel_std > 0 else None
    times = None if times is None else jnp.asarray(times, dt_)
    if lag is None:
        jt = None
        if model_std is not None and float(model_std.checked().joint_offset_std) > 0:
            jt = hand.joint_tangents(qpos, qvel)
        with timings.stage("smooth"):
            out = smooth(
                hand.surfaces,
                poses,
                twists,
                times,
                dt=dt,
                weights=weights,
                twist_cov=cov,
                max_iter=max_iter,
                model_std=model_std,
                joint_tangents=jt,
            )
            out = jax.tree_util.tree_map(np.asarray, out)
    else:
        with timings.stage("fixed-lag smooth"):
            out = fixed_lag(hand.surfaces, poses, twists, times, lag=int(lag), dt=dt, weights=weights, twist_cov=cov)
            out = jax.tree_util.tree_map(np.asarray, out)
    return out


def _file_key(name):
    """A parameter's name as the calibration file lists it: ``TIP.offset`` for any of its
    components, else the name itself."""
    return name[: -len(".x")] if name.rsplit(".", 1)[-1] in ("x", "y", "z") else name


class LogCalibration(NamedTuple):
    """:func:`calibrate_logs`'s result: ``result`` (:class:`contactjax.calibration.Calibrated`, NumPy),
    ``names`` (K,) each parameter's name (``TIP.radius``, ``TIP.offset.x/y/z``, the joint's name),
    ``segments`` [(log index, first sample, last sample + 1)] the pieces that were fitted."""

    result: object
    names: tuple
    segments: tuple

    def reasons(self) -> dict:
        """Why each entry of :meth:`unidentified` is not identified: ``{key: text}`` with its
        posterior std against the prior's and the parameter it trades off with most (the largest
        posterior correlation), e.g. ``"posterior std 0.98 mm, 0.98 of the prior's; correlation
        -0.97 with f1_tip.offset.x"``."""
        r = self.result
        prior, lost = np.asarray(r.prior_std), np.asarray(r.unidentified)
        cov = np.asarray(r.cov)
        d = np.sqrt(np.maximum(np.diag(cov), 0.0))
        ok = d > 0
        corr = np.where(np.outer(ok, ok), cov / np.where(np.outer(ok, ok), np.outer(d, d), 1.0), 0.0)
        out = {}
        for i, name in enumerate(self.names):
            key = _file_key(name)
            if not lost[i] or key in out:
                continue
            joint = not (name.endswith(".radius") or ".offset." in name)
            unit, f = ("deg", np.degrees(1.0)) if joint else ("mm", 1e3)
            c = corr[i].copy()
            c[i] = 0.0
            text = f"posterior std {d[i] * f:.3g} {unit}, {d[i] / prior[i]:.2f} of the prior's"
            j = int(np.argmax(np.abs(c)))
            if abs(c[j]) >= 0.5:
                text += f"; correlation {c[j]:+.2f} with {self.names[j]}"
            out[key] = text
        return out

    def unidentified(self) -> list:
        """The parameters asked for that the logs do not inform, as the calibration file names
        them: ``TIP.radius``, ``TIP.offset`` (any component) or the joint's name."""
        out = []
        for name, lost in zip(self.names, np.asarray(self.result.unidentified)):
            key = _file_key(name)
            if lost and key not in out:
                out.append(key)
        return out


#: rad/s: without a start (``init``), :func:`calibrate_logs` below this joint-velocity noise solves
#: at it first (the default encoder level)
START_QVEL_STD = 2e-3


def calibrate_logs(
    hand,
    logs,
    *,
    params=("radius", "offset", "joint"),
    model_std=None,
    qvel_std: float = 2e-3,
    segment: int | None = None,
    weights=None,
    dtype="float64",
    max_iter: int = 100,
    init=None,
    probing: bool = False,
):
    """Self-calibration of a hand from joint logs (:mod:`contactjax.calibration`): tip sizes, tip
    centres and joint zeros, jointly with every log's contacts.

    Args:
      hand: :class:`contactjax.hands.Hand` (the nominal model).
      logs: a sequence of (qpos (T, nq), qvel (T, nv), time (T,) or None) rolling logs.
      params: which kinds to estimate: any of ``radius``, ``offset``, ``joint``.
      model_std: :class:`contactjax.ModelUncertainty`, the prior of the parameters (default 1 mm,
        1 mm, 1 deg); an estimated kind needs a std > 0.
      qvel_std: rad/s, the joint-velocity noise (:func:`contactjax.smoother.twist_covariance`).
      segment: samples per piece: every log is cut into pieces of this length, the rest of a log
        dropped (default: the shortest log's length).  One compiled program serves every piece.
      init: optional list of (T, n, 2) starting trajectories, one per log (e.g. a simulator's
        truth in tests); default: the smoother under the nominal model (no guess).  With
        ``probing``: (n, 2) contacts per log; default: :func:`contactjax.identify` under the
        nominal model (global search).
      probing: the logs are probing windows (one grasp held, test motions about it: the
        identification's data, :func:`contactjax.calibration.calibrate_probing`), each piece one
        window; else rolling logs through the smoother (:func:`contactjax.calibration.calibrate`).
    Returns:
      :class:`LogCalibration`.  Raises ValueError naming the argument.
    """
    from .calibration import calibrate
    from .model_error import ModelUncertainty
    from .smoother import smooth_traced, twist_covariance

    kinds = {"radius", "offset", "joint"}
    params = tuple(params)
    if not params or any(p not in kinds for p in params):
        raise ValueError(f"params: expected some of radius, offset, joint, got {','.join(map(str, params))}")
    spec = ModelUncertainty(1e-3, 1e-3, np.radians(1.0)) if model_std is None else model_std
    if not isinstance(spec, ModelUncertainty):
        raise ValueError(f"model_std: expected a contactjax.ModelUncertainty, got {type(spec).__name__}")
    spec = spec.checked()
    for p, v in zip(("radius", "offset", "joint"), spec):
        if p in params and not v > 0:
            raise ValueError(f"model_std: estimating {p} needs its prior std > 0 (the --model-std key {p}=...)")
    if not (np.isfinite(qvel_std) and qvel_std > 0):
        raise ValueError(f"qvel_std: expected a finite number > 0 rad/s, got {qvel_std}")
    logs = list(logs)
    if not logs:
        raise ValueError("logs: expected at least one log")
    lengths = [int(np.shape(q)[0]) for q, _, _ in logs]
    seg = min(lengths) if segment is None else int(segment)
    if seg < 3:
        raise ValueError(f"segment: expected at least 3 samples, got {seg}")
    pieces, Q, W, TT, U = [], [], [], [], []
    dt_ = jnp.dtype(dtype)
    for j, (q, v, t) in enumerate(logs):
        q, v = np.asarray(q, float), np.asarray(v, float)
        if q.ndim != 2 or q.shape[1] != hand.nq or v.shape != (q.shape[0], hand.nv):
            raise ValueError(
                f"logs[{j}]: expected qpos (T, {hand.nq}) and qvel (T, {hand.nv}), got {q.shape}, {v.shape}"
            )
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(v))):
            raise ValueError(f"logs[{j}]: calibration needs finite samples (drop or interpolate NaN samples first)")
        t = np.arange(q.shape[0]) * 0.025 if t is None else np.asarray(t, float)
        if t.shape != (q.shape[0],) or not np.all(np.diff(t) > 0):
            raise ValueError(f"logs[{j}]: time must be strictly increasing, one per sample")
        for s0 in range(0, q.shape[0] - seg + 1, seg):
            pieces.append((j, s0, s0 + seg))
            Q.append(q[s0 : s0 + seg])
            W.append(v[s0 : s0 + seg])
            TT.append(t[s0 : s0 + seg])
            if init is not None:
                U.append(np.asarray(init[j], float) if probing else np.asarray(init[j], float)[s0 : s0 + seg])
    if not pieces:
        raise ValueError(f"segment: {seg} samples is longer than every log")
    Q, W, TT = np.stack(Q), np.stack(W), np.stack(TT)
    names_j, adr = hand.offset_joints
    n, k = hand.n, len(adr)
    K = 4 * n + k
    prior = np.concatenate([np.full(n, spec[0]), np.full(3 * n, spec[1]), np.full(k, spec[2])])
    free = np.concatenate(
        [np.full(n, "radius" in params), np.full(3 * n, "offset" in params), np.full(k, "joint" in params)]
    )
    names = tuple(
        [f"{t}.radius" for t in hand.tip_names]
        + [f"{t}.offset.{c}" for t in hand.tip_names for c in "xyz"]
        + list(names_j)
    )
    # the noise model at the logged angles (offsets of tenths of a degree change it little)
    tc = jnp.stack([twist_covariance(hand, jnp.asarray(q, dt_), qvel_std) for q in Q])
    kin = [hand.log_kinematics(jnp.asarray(q, dt_), jnp.asarray(v, dt_)) for q, v in zip(Q, W)]
    poses, twists = jnp.stack([p for p, _ in kin]), jnp.stack([t for _, t in kin])
    if probing:
        return _calibrate_probing_logs(
            hand, poses, twists, tc, Q, W, U if init is not None else None, prior, free, names, pieces, params,
            qvel_std, weights, max_iter, dt_,
        )  # fmt: skip
    if init is not None:
        u0, curv0 = np.stack(U), None
    else:
        # the nominal model's smoother (no guess) starts every piece
        sm = jax.jit(jax.vmap(lambda P, V, t, c: smooth_traced(hand.surfaces, P, V, t, c, weights)))(
            poses, twists, jnp.asarray(TT, dt_), tc
        )
        u0, curv0 = np.asarray(sm.u), np.asarray(sm.curvature)
    joint = "joint" in params
    # the joints through the hand's exact kinematics inside the solve (first-order tangents about
    # a pass's estimate let the steps run degrees outside their validity: RESULTS.md,
    # "Self-calibration at the scale")
    joints = (hand.kinematics(), jnp.asarray(Q, dt_), jnp.asarray(W, dt_), adr) if joint and k else None
    m = K if joints is not None else 4 * n
    # from the nominal model's smoother the start is off by the model's error: below the
    # encoder-level noise of START_QVEL_STD, a first solve at that level (the same program: the
    # noise model is traced) brings the trajectories and parameters near, and the solve at the
    # stated noise continues from there (why: docs/calibration.md, "What it solves";
    # tests/test_calibration.py::test_calibrate_cli_end_to_end)
    levels = [qvel_std]
    if init is None and qvel_std < START_QVEL_STD:
        levels = [START_QVEL_STD, qvel_std]
    th0 = None
    for level in levels:
        res = calibrate(
            hand.surfaces,
            poses,
            twists,
            jnp.asarray(TT, dt_),
            init=u0,
            prior_std=prior[:m],
            free=free[:m],
            curvature0=curv0,
            weights=weights,
            twist_cov=tc * (level / qvel_std) ** 2,
            joints=joints,
            theta0=th0,
            max_iter=max_iter,
        )
        u0, curv0, th0 = np.asarray(res.logs.u), np.asarray(res.logs.curvature), np.asarray(res.theta)
    out = jax.tree_util.tree_map(np.asarray, res)
    if joints is None:
        out = _joints_at_the_prior(out, k, prior[4 * n :])
    return LogCalibration(out, names, tuple(pieces))


def _joints_at_the_prior(out, k, prior_j):
    """A calibration of the tips alone (NumPy) padded with k joints, not estimated, at the prior."""
    K0 = out.theta.shape[0]
    pad = lambda x, fill: np.concatenate([x, np.asarray(fill, x.dtype) * np.ones(k, x.dtype)])  # noqa: E731
    cov = np.zeros((K0 + k, K0 + k))
    cov[:K0, :K0] = out.cov
    return out._replace(
        theta=pad(out.theta, 0.0),
        std=pad(out.std, prior_j),
        prior_std=pad(out.prior_std, prior_j),
        estimated=pad(out.estimated, False),
        unidentified=pad(out.unidentified, False),
        cov=cov,
    )


def _calibrate_probing_logs(hand, poses, twists, tc, Q, W, U, prior, free, names, pieces, params, qvel_std, weights,
                            max_iter, dt_):  # fmt: skip
    """:func:`calibrate_logs` for probing windows: each piece's contacts from identify under the
    nominal model (or ``U``), then the joint solve (at START_QVEL_STD first where the stated noise
    is below it, as for rolling logs)."""
    from .calibration import calibrate_probing

    n = hand.n
    _, adr = hand.offset_joints
    k = len(adr)
    if U is not None:
        u0 = np.stack(U)
        if u0.shape != (len(pieces), n, 2):
            raise ValueError(f"init: expected one ({n}, 2) start per probing log, got {u0.shape[1:]}")
    else:  # every window at once: identify's batch (the windows are independent problems)
        u0 = np.asarray(identify(hand.surfaces, poses, twists, keepout=hand.keepout).u)
    joints = (hand.kinematics(), jnp.asarray(Q, dt_), jnp.asarray(W, dt_), adr) if "joint" in params and k else None
    m = 4 * n + k if joints is not None else 4 * n
    levels = [qvel_std] if (U is not None or qvel_std >= START_QVEL_STD) else [START_QVEL_STD, qvel_std]
    th0 = None
    for level in levels:
        res = calibrate_probing(
            hand.surfaces,
            poses,
            twists,
            init=u0,
            prior_std=prior[:m],
            free=free[:m],
            weights=weights,
            twist_cov=tc * (level / qvel_std) ** 2,
            joints=joints,
            theta0=th0,
            max_iter=max_iter,
        )
        u0, th0 = np.asarray(res.logs.u), np.asarray(res.theta)
    out = jax.tree_util.tree_map(np.asarray, res)
    if joints is None:
        out = _joints_at_the_prior(out, k, prior[4 * n :])
    return LogCalibration(out, names, tuple(pieces))
