"""The physics study source: MJX rollouts of a held object as logs, an estimator, the bound.

Per grasp (vmapped): the hand squeezes the object at its grasp keyframe and a random external
wrench moves it (:func:`contactjax.sim.physics.rollout`: settling, then ``seconds`` logged at
25 ms; ``squeeze``, ``wrench``, ``friction``, ``solref`` and ``impratio`` traced, so a sweep over
them compiles once), encoder noise on the logged chain joints, and the tips' poses and twists
through MJX kinematics (the path of a real log).  The truth is MJX's own contacts.  Then the
estimator under study on the batch of logs (:class:`contactjax.study.rolling.RollingProgram`'s:
``smooth``, ``track`` or windowed ``identify``), and per grasp the arrays of the rolling source
(``point_err`` / ``normal_err``: RMS over the log's samples; ``crb``: the smoother's Cramér-Rao
bound at MJX's contacts, with the object's true mean curvature there), plus:

* ``lost_contact``, ``dropped``: the rollout's flags (a tip left the object by more than 0.5 mm,
  or the object moved more than 3 cm); with a non-finite state they make ``infeasible``: such a
  grasp is counted (``n_lost_contact``, ``n_dropped``, ``infeasible``) and excluded from the error
  metrics;
* ``slip``, ``roll_speed`` (m/s): the median over the log of the contacts' tangential slip and of
  their speed over the tips.  Their ratio (``slip_pct`` in the results) says how far the physics
  is from the rolling-with-twist model that every estimator assumes (benchmarks/RESULTS.md, "Slip
  per contact setting").
"""

from __future__ import annotations

from .rolling import RollingProgram, _mean_curvature

__all__ = ["PhysicsProgram", "load_physics_scene", "LOG_FACTORS"]

#: the cell factors that change a grasp's log (and its bound); the others only the estimator
LOG_FACTORS = ("seconds", "squeeze", "wrench", "friction", "solref", "impratio", "qpos_noise", "qvel_noise")

#: the random wrench's amplitudes per component at ``wrench = 1`` (N, N m):
#: :func:`contactjax.sim.physics.random_disturbance`'s defaults, which a hold scene's grasp survives
FORCE, TORQUE = 0.5, 0.04


def load_physics_scene(model, tips, keyframe="grasp", object_geom="object"):
    """(hand, PhysicsScene, object surface (geom frame), chain_qpos): a hand's physics scene at its
    grasp keyframe (ValueError naming the keyframe, tips or object)."""
    import numpy as np

    from ..hands import geom_surface
    from ..sim.grasps import load_hand_grasp
    from ..sim.physics import PhysicsScene

    hand, setup, _ = load_hand_grasp(model, tips, keyframe, object_geom)
    try:
        scene = PhysicsScene.from_hand(hand, object_geom, keyframe=keyframe)
    except ValueError as e:
        raise ValueError(f"object: {e}") from None
    import mujoco

    g = mujoco.mj_name2id(hand.model, mujoco.mjtObj.mjOBJ_GEOM, object_geom)
    obj = geom_surface(hand.model, g, "object")
    return hand, scene, obj, np.asarray(setup.chain_qpos)


class PhysicsProgram(RollingProgram):
    """:class:`RollingProgram` with MJX rollouts as the logs: :meth:`logs` (params, indices (b,)),
    which depends only on :data:`LOG_FACTORS`, then the same :meth:`estimate`."""

    EXTRA = ("lost_contact", "dropped", "slip", "roll_speed")

    def __init__(self, cfg, cell, hand, scene, obj, chain_qpos):
        import numpy as np

        super().__init__(cfg, cell, hand, None, np.asarray(scene.model.key_qpos[scene.key]), chain_qpos)
        self.physics, self.obj = scene, obj

    def _log(self, prm, idx):
        """One grasp's log: noisy and exact tip poses/twists (T, n, ...), MJX's truth, its flags."""
        import jax
        import jax.numpy as jnp

        from ..geometry import cast_surfaces
        from ..sim.physics import random_disturbance, rollout

        dtype = prm["qvel_noise"].dtype
        c, hand = self.cell, self.hand
        key = jax.random.fold_in(jax.random.PRNGKey(self.cfg.seed), idx)
        kd, kq, kv = jax.random.split(key, 3)
        dist = random_disturbance(kd, force=FORCE, torque=TORQUE)
        # the cell's squeeze for every grasp, the wrench scaled (its directions, frequencies, phases
        # and the object's size stay random per grasp)
        dist = dist._replace(
            amp=dist.amp * prm["wrench"].astype(dist.amp.dtype), squeeze=prm["squeeze"].astype(dist.amp.dtype)
        )
        out = rollout(
            self.physics,
            dist,
            c["seconds"],
            friction=prm["friction"],
            solref=prm["solref"],
            impratio=prm["impratio"],
        )
        ok = out["valid"]
        # an invalid log is replaced by the grasp keyframe held still (finite, so that the batch's
        # estimators stay finite), counted as infeasible and left out of the error metrics
        q0 = jnp.asarray(self.q0, out["qpos"].dtype)
        qpos = jnp.where(ok, out["qpos"], q0).astype(dtype)
        qvel = jnp.where(ok, out["qvel"], 0.0).astype(dtype)
        T = qpos.shape[0]
        noisy_q = qpos.at[:, self.chain_qpos].add(
            prm["qpos_noise"] * jax.random.normal(kq, (T, len(self.chain_qpos)), dtype)
        )
        noisy_v = qvel + prm["qvel_noise"] * jax.random.normal(kv, qvel.shape, dtype)
        poses, twists = jax.vmap(hand.tip_kinematics)(noisy_q, noisy_v)
        poses0, twists0 = jax.vmap(hand.tip_kinematics)(qpos, qvel)
        # the object is the scene's geom scaled by size_scale: its mean curvature at a point p is
        # that of the unscaled surface at p / scale, divided by the scale
        obj = cast_surfaces((self.obj,), out["object_point_local"].dtype)[0]
        sc = dist.size_scale.astype(out["object_point_local"].dtype)
        kappa = jax.vmap(jax.vmap(lambda p: _mean_curvature(obj, obj.project(p / sc)) / sc))(out["object_point_local"])
        s, u = out["true_point_local"], out["true_u"]
        fin = jnp.isfinite(kappa).all() & jnp.isfinite(s).all() & jnp.isfinite(u).all()
        ok &= fin
        roll = jnp.linalg.norm(jnp.diff(s, axis=0), axis=-1) / 0.025  # (T-1, n): speed over the tips

        def clean(a, fill):
            return jnp.where(ok, a, fill).astype(dtype)

        return dict(
            poses=poses,
            twists=twists,
            poses0=poses0,
            twists0=twists0,
            qpos=noisy_q,
            qvel=noisy_v,
            qpos0=qpos,
            time=out["time"].astype(dtype),
            s=clean(s, jnp.nan_to_num(s[0])),
            u=clean(u, jnp.nan_to_num(u[0])),
            kappa=clean(kappa, 1.0 / 0.03),
            infeasible=~ok,
            lost_contact=out["lost_contact"],
            dropped=out["dropped"],
            slip=jnp.median(out["slip"][1:]).astype(dtype),
            roll_speed=jnp.median(roll).astype(dtype),
        )
