"""The rolling-log study source: whole joint logs of rolling manipulation, an estimator, the bound.

Per grasp (vmapped): a random probing motion of the object (:func:`contactjax.sim.kinematic.random_motion`,
``motion`` and ``seconds`` static, ``speed`` and ``omega`` traced) from the hand's grasp keyframe,
the exact rolling-with-twist simulator (:func:`contactjax.sim.kinematic.simulate`, 25 ms samples),
encoder noise on the logged joints, and the tips' poses and twists through MJX (the path of a real
log).  Then the estimator under study on the whole batch of logs, and per grasp:

* ``point_err`` (n,): each finger's RMS contact-point error over the log's samples (m), against
  the simulator's truth; ``normal_err`` (n,) likewise (rad);
* ``crb`` (n,): the mean over the samples of trace(CRB), the smoother's Cramér-Rao bound
  (:func:`contactjax.smoother.bound` at the true trajectory, with the same joint-velocity noise
  mapped through the hand's Jacobians, and the object's true mean curvature at each contact)
  (m^2): sqrt(crb) is the smallest RMS error an unbiased estimator with the smoother's priors can
  reach, so ``point_err / sqrt(crb)`` is the estimator's efficiency;
* ``status``: the smoother's status; for ``track`` converged unless the estimate is not finite
  (the observer takes one step per sample and has no convergence test); for ``identify`` the
  status of the first window that did not converge, else converged; ``iterations``: the
  smoother's LM iterations, identify's mean over the windows, 1 for the observer;
* ``infeasible``: the simulated log is not a valid rolling log (a tip left the object by more than
  1 um, or the simulation is not finite: a finger driven into a singular configuration).

Joint-angle noise is not in the bound (the smoother models it only through its floor
``meas_std``); at encoder levels it moves the contacts by micrometres.
"""

from __future__ import annotations

__all__ = ["RollingProgram", "load_rolling_scene"]

#: a simulated log whose tips leave the object by more than this (m) is not a rolling log
GAP_TOL = 1e-6


def load_rolling_scene(model, tips, keyframe="grasp", object_geom="object"):
    """(hand, RollingScene, q0 (nq,), chain_qpos): the kinematic simulator's scene of a hand at a
    grasp keyframe (ValueError naming the keyframe, tips or object)."""
    import numpy as np

    from ..sim.grasps import load_hand_grasp
    from ..sim.kinematic import RollingScene

    hand, setup, _ = load_hand_grasp(model, tips, keyframe, object_geom)
    try:
        scene = RollingScene.from_hand(hand, object_geom)
    except ValueError as e:
        raise ValueError(f"object: {e}") from None
    return hand, scene, np.asarray(setup.q), np.asarray(setup.chain_qpos)


def _mean_curvature(surface, y):
    """Mean curvature (1/m) of a convex surface at its point y (its own frame): half the trace of the
    derivative of the unit normal in the tangent plane (1/r on a sphere)."""
    import jax
    import jax.numpy as jnp

    n = surface.normal_at(y)
    P = jnp.eye(3, dtype=y.dtype) - jnp.outer(n, n)
    return 0.5 * jnp.trace(P @ jax.jacfwd(surface.normal_at)(y) @ P)


#: the cell factors that change a grasp's log (and its bound); the others only the estimator
LOG_FACTORS = ("motion", "seconds", "omega", "speed", "qpos_noise", "qvel_noise")


class RollingProgram:
    """Two programs for one static configuration: :meth:`logs` (params, indices (b,)) -> the
    batch's logs and bounds, which depends only on :data:`LOG_FACTORS` (so cells that differ only
    in the estimator share its compilation), and :meth:`estimate` (params, logs) -> the per-grasp
    arrays of :class:`contactjax.study.program.Program`'s contract."""

    #: per-grasp arrays of the logs that the results carry as they are (the physics source's flags)
    EXTRA = ()

    def __init__(self, cfg, cell, hand, scene, q0, chain_qpos):
        from .config import MODEL_FACTORS

        self.cfg, self.cell, self.hand, self.scene = cfg, cell, hand, scene
        self.q0, self.chain_qpos = q0, chain_qpos
        # static: a study that has the hand model's error anywhere gives its estimators the
        # erroneous model (levels are traced, so its cells share one program; a study without
        # it compiles what it did before)
        self.model_error = any(f in cfg.factors or cfg.base.get(f, 0) for f in MODEL_FACTORS)

    def __call__(self, prm, idx):
        return self.estimate(prm, self.logs(prm, idx))

    def logs(self, prm, idx):
        import jax

        log = jax.vmap(self._log, in_axes=(None, 0))(prm, idx)
        log["crb"] = jax.vmap(self._bound, in_axes=(None, 0))(prm, log).mean(1)
        if self.model_error:
            log["model_dir"], log["model_z"] = jax.vmap(self.model_draw, in_axes=(None, 0))(prm, idx)
        return log

    def model_draw(self, prm, idx):
        """One grasp's model-error directions: (n, 3) unit vectors (each tip centre's offset) and
        (k,) standard normals (each joint's zero, :attr:`contactjax.hands.Hand.offset_joints`),
        the hand source's streams; the levels scale them in :meth:`estimate`."""
        import jax

        from .program import joint_draws, tip_directions

        dtype = prm["qvel_noise"].dtype
        key = jax.random.fold_in(jax.random.PRNGKey(self.cfg.seed), idx)
        n, k = len(self.hand.surfaces), len(self.hand.offset_joints[1])
        return tip_directions(key, n, dtype), joint_draws(key, k, dtype)

    def model_view(self, prm, log):
        """What the estimator is given where the hand model is wrong.  The truth (the logs) is made
        with the scene's hand.  The estimator's tips are that hand's shrunk by tip_radius_error_mm
        and moved by ``off`` = tip_offset_mm in a random direction per grasp and tip (so the true
        tip = the model's + the error, as in the hand source), and its tip poses and twists are the
        MJX kinematics of the logged angles, whose zeros are joint_offset_deg off (true angle =
        logged + offset).  A moved tip is the unmoved one in a frame moved by ``off`` (poses
        translated by R off; spatial twists do not change), so the tips stay one structure shared by
        the batch and the estimate in the tip frame is the estimator's point + ``off``.

        Returns (tips, poses (b, T, n, 4, 4), twists (b, T, n, 6), off (b, n, 3) or None)."""
        import jax
        import jax.numpy as jnp

        from ..model_error import perturb_tips

        tips = self.tips(prm)
        if not self.model_error:
            return tips, log["poses"], log["twists"], None
        n, dtype = len(tips), prm["qvel_noise"].dtype
        est_tips = perturb_tips(
            tips, jnp.concatenate([jnp.full((n,), -1e-3 * prm["tip_radius_error_mm"], dtype), jnp.zeros(3 * n, dtype)])
        )
        _, adr = self.hand.offset_joints
        off = -1e-3 * prm["tip_offset_mm"] * log["model_dir"]  # (b, n, 3)

        def one(z, q, v, o):
            dq = jnp.deg2rad(prm["joint_offset_deg"]) * z
            P, V = jax.vmap(self.hand.tip_kinematics)(q.at[:, adr].add(-dq), v)
            P = P.at[..., :3, 3].add(jnp.einsum("tnij,nj->tni", P[..., :3, :3], o))
            return P, V

        P, V = jax.vmap(one)(log["model_z"], log["qpos"], log["qvel"], off)
        return est_tips, P, V, off

    def estimate(self, prm, log):
        import jax

        est_tips, P, V, off = self.model_view(prm, log)
        est = self._estimate(prm, log, est_tips, P, V)
        tips = self.tips(prm)  # the true tips: the truth's normals
        pl = est["point_local"] if off is None else est["point_local"] + off[:, None]
        pe, ne = jax.vmap(jax.vmap(lambda p, q, s: _errors(tips, p, q, s)))(pl, est["normal_local"], log["s"])
        return dict(
            point_err=_rms(pe),
            normal_err=_rms(ne),
            crb=log["crb"],
            status=est["status"],
            iterations=est["iterations"],
            infeasible=log["infeasible"],
            **{k: log[k] for k in self.EXTRA},
        )

    def tips(self, prm):
        """The scene hand's tips (the truth's), in the study's dtype."""
        from ..geometry import cast_surfaces

        return cast_surfaces(self.hand.surfaces, prm["qvel_noise"].dtype)

    def _log(self, prm, idx):
        """One grasp's log: noisy and exact tip poses/twists (T, n, ...), the truth, its validity."""
        import jax
        import jax.numpy as jnp

        from ..geometry import cast_surfaces
        from ..sim.kinematic import random_motion, simulate

        dtype = prm["qvel_noise"].dtype
        c, hand = self.cell, self.hand
        key = jax.random.fold_in(jax.random.PRNGKey(self.cfg.seed), idx)
        km, kq, kv = jax.random.split(key, 3)
        mo = random_motion(km, c["motion"], c["seconds"], prm["speed"], prm["omega"])
        sim = simulate(self.scene, jnp.asarray(self.q0), mo, c["seconds"])
        sim = {k: v.astype(dtype) if jnp.issubdtype(v.dtype, jnp.floating) else v for k, v in sim.items()}
        T = sim["qpos"].shape[0]
        ok = jnp.all(jnp.isfinite(sim["qpos"])) & jnp.all(jnp.isfinite(sim["qvel"]))
        ok &= jnp.all(jnp.abs(sim["gap"]) <= GAP_TOL)
        # an invalid log is replaced by the start configuration held still (finite, so that the
        # batch's estimators stay finite), and counted as infeasible
        qpos = jnp.where(ok, sim["qpos"], jnp.asarray(self.q0, dtype))
        qvel = jnp.where(ok, sim["qvel"], 0.0)
        noisy_q = qpos.at[:, self.chain_qpos].add(
            prm["qpos_noise"] * jax.random.normal(kq, (T, len(self.chain_qpos)), dtype)
        )
        noisy_v = qvel + prm["qvel_noise"] * jax.random.normal(kv, qvel.shape, dtype)
        poses, twists = jax.vmap(hand.tip_kinematics)(noisy_q, noisy_v)
        poses0, twists0 = jax.vmap(hand.tip_kinematics)(qpos, qvel)
        obj = cast_surfaces((self.scene.obj,), dtype)[0]
        kappa = jax.vmap(jax.vmap(lambda y: _mean_curvature(obj, y)))(sim["true_point_object"])
        s = jnp.where(ok, sim["true_point_local"], sim["true_point_local"][0])
        return dict(
            poses=poses,
            twists=twists,
            poses0=poses0,
            twists0=twists0,
            qpos=noisy_q,
            qvel=noisy_v,
            qpos0=qpos,
            time=sim["time"].astype(dtype),
            s=s,
            u=jnp.where(ok, sim["true_u"], sim["true_u"][0]),
            kappa=jnp.where(ok, kappa, kappa[0]),
            infeasible=~ok,
        )

    def _twist_cov(self, prm, qpos):
        """(T, n, 6, 6) twist covariance of the cell's joint-velocity noise (floored at 1e-4 rad/s:
        the smoother's whitening needs a positive noise model, as bench_smooth's)."""
        import jax.numpy as jnp

        from ..smoother import twist_covariance

        return twist_covariance(self.hand, qpos, jnp.maximum(prm["qvel_noise"], 1e-4))

    def _bound(self, prm, log):
        """(T, n) trace of the Cramér-Rao bound of each sample's contact point (m^2)."""
        import jax.numpy as jnp

        from ..smoother import bound_traced

        B = bound_traced(
            self.tips(prm),
            log["poses0"],
            log["twists0"],
            log["u"],
            log["time"],
            twist_cov=self._twist_cov(prm, log["qpos0"]),
            true_curvature=log["kappa"],
        )
        return jnp.trace(B, axis1=-2, axis2=-1)

    def _estimate(self, prm, log, tips, P, V):
        """The cell's estimator on the batch, given the estimator's tips and tip poses and twists
        (:meth:`model_view`): point_local, normal_local (b, T, n, 3), status (b,), iterations (b,)."""
        import jax
        import jax.numpy as jnp

        from ..solution import Status

        est, c = self.cell["estimator"], self.cell
        t = log["time"]
        B, T, n = P.shape[:3]
        if est == "smooth":
            from ..smoother import smooth_traced

            def one(p, v, tt, q):
                out = smooth_traced(tips, p, v, tt, self._twist_cov(prm, q), max_iter=self.cfg.max_iter)
                return out.point_local, out.normal_local, out.status, out.iterations

            pl, nl, st, it = jax.vmap(one)(P, V, t, log["qpos"])
            return dict(point_local=pl, normal_local=nl, status=st, iterations=it.astype(jnp.float32))
        from ..solve import identify

        W = c["window"]
        K = T // W
        if est == "track":
            from ..observer import track

            sol0 = identify(
                tips,
                P[:, :W],
                V[:, :W],
                n_starts=self.cfg.n_starts,
                max_iter=self.cfg.max_iter,
                keepout=self.hand.keepout,
                solver="auto",
                chunk=-1,
            )
            # a vmap over a chunk of grasps: the per-tip observer programs are the faster form
            e = jax.vmap(lambda p, v, u0, tt: track(tips, p, v, tt, init=u0, vectorize_tips=False))(P, V, sol0.u, t)
            fin = jnp.all(jnp.isfinite(e.point_local), axis=(1, 2, 3))
            st = jnp.where(fin, Status.CONVERGED, Status.NONFINITE_RESULT).astype(jnp.int32)
            return dict(
                point_local=e.point_local,
                normal_local=e.normal_local,
                status=st,
                iterations=jnp.ones((B,), jnp.float32),
            )
        # identify on every run of W samples; samples after the last full window take its estimate
        Pw = P[:, : K * W].reshape(B * K, W, n, 4, 4)
        Vw = V[:, : K * W].reshape(B * K, W, n, 6)
        sol = identify(
            tips,
            Pw,
            Vw,
            n_starts=self.cfg.n_starts,
            max_iter=self.cfg.max_iter,
            keepout=self.hand.keepout,
            solver="auto",
            chunk=-1,
        )
        win = jnp.minimum(jnp.arange(T) // W, K - 1)
        pl = sol.point_local.reshape(B, K, n, 3)[:, win]
        nl = sol.normal_local.reshape(B, K, n, 3)[:, win]
        sw = sol.status.reshape(B, K)
        bad = sw != Status.CONVERGED
        st = jnp.where(bad.any(1), jnp.take_along_axis(sw, jnp.argmax(bad, 1)[:, None], 1)[:, 0], Status.CONVERGED)
        it = sol.iterations.reshape(B, K).astype(jnp.float32).mean(1)
        return dict(point_local=pl, normal_local=nl, status=st.astype(jnp.int32), iterations=it)


def _errors(tips, point_local, normal_local, s_true):
    """One sample's per-finger point error (m) and normal error (rad), tip frames: (n,), (n,)."""
    from types import SimpleNamespace

    from ..sim.grasps import contact_errors

    return contact_errors(tips, SimpleNamespace(point_local=point_local, normal_local=normal_local), s_true)


def _rms(x):
    """(b, T, n) -> (b, n): RMS over the samples."""
    import jax.numpy as jnp

    return jnp.sqrt(jnp.mean(x * x, axis=1))
