"""The traced chunk program of one static study configuration (numeric factors traced)."""

from __future__ import annotations

from ..geometry import cast_surfaces
from ..sim.grasps import contact_errors, hand_grasp, hand_measure, random_object_twists, tilted_point
from .config import FACTORS, StudyConfig

__all__ = ["Program", "static_key", "traced"]


def static_key(cell):
    return tuple((k, cell[k]) for k in sorted(cell) if FACTORS[k][1] in ("int", "str", "sfloat")) + (
        ("global", cell.get("init_error_deg") == "global"),
    )


def traced(cell, dtype):
    import jax.numpy as jnp

    return {
        k: jnp.asarray(0.0 if v == "global" else v, dtype)
        for k, v in cell.items()
        if FACTORS[k][1] in ("float", "pfloat", "init")
    }


def tip_directions(key, n, dtype):
    """(n, 3) unit vectors: each tip centre's model-error direction, the stream of ``key`` that every
    source draws it from (a cell without model error draws what it did before)."""
    import jax
    import jax.numpy as jnp

    d = jax.random.normal(jax.random.fold_in(key, 0x6D6F), (n, 3), dtype)
    return d / jnp.sqrt(jnp.sum(d * d, -1, keepdims=True))


def joint_draws(key, k, dtype):
    """(k,) standard normals: each offset joint's model-error draw (its own stream of ``key``)."""
    import jax

    return jax.random.normal(jax.random.fold_in(key, 0x6A6F), (k,), dtype)


def _tip_set(shape, n, r):
    from ..geometry import Capsule, Ellipsoid, Sphere

    if shape == "sphere":
        return tuple(Sphere.create(r) for _ in range(n))
    if shape == "ellipsoid":
        return tuple(Ellipsoid.create((r, 0.85 * r, 1.25 * r)) for _ in range(n))
    return tuple(Capsule.create(r, 0.7 * r) for _ in range(n))


class Program:
    """The program of one static configuration: f(params, indices (b,)) -> dict of (b, ...)
    per-grasp arrays.  Data flow: per grasp (vmapped) draw the grasp and make its measurements;
    the whole batch identified at once (:func:`contactjax.identify`); per grasp (vmapped) the errors against the
    truth."""

    def __init__(self, cfg: StudyConfig, cell: dict, hand=None, setup=None, s0=None):
        self.cfg, self.cell, self.hand, self.setup, self.s0 = cfg, cell, hand, setup, s0

    def __call__(self, prm, idx):
        import jax

        meas = jax.vmap(self.measure, in_axes=(None, 0))(prm, idx)
        tips = self.tips(prm)
        sol = self._identify(tips, meas["poses"], meas["twists"], meas.get("init"))
        pe, ne = jax.vmap(lambda sl, st: contact_errors(tips, sl, st))(sol, meas["s_true"])
        return dict(
            point_err=pe, normal_err=ne, status=sol.status, iterations=sol.iterations, infeasible=meas["infeasible"]
        )

    def tips(self, prm):
        """The estimator's tips (the synth cell's set, or the hand's), in the study's dtype."""
        if self.cfg.source == "synth":
            # the study's dtype throughout (a default centre would be float64 under x64)
            tips = _tip_set(self.cell["tip_shape"], self.cell["fingers"], prm["tip_radius"])
            return cast_surfaces(tips, prm["tip_radius"].dtype)
        return cast_surfaces(self.hand.surfaces, prm["omega"].dtype)

    def _identify(self, tips, poses, twists, init):
        """poses (b, m, n, 4, 4), twists (b, m, n, 6), init (b, n, 2) or None (global search)."""
        from ..contact import get_model
        from ..solve import identify

        contact = get_model(self.cell["contact_assumed"]).free
        # the runner chunks already; the kernel keeps its cache-sized blocks
        solver, chunk = ("auto", -1) if self.cfg.solver == "batch" else ("vmap", None)
        return identify(
            tips,
            poses,
            twists,
            contact=contact,
            init=init,
            max_iter=self.cfg.max_iter,
            n_starts=self.cfg.n_starts,
            solver=solver,
            chunk=chunk,
        )

    def _key(self, idx):
        """Grasp ``idx``'s key (the same under either threefry form: fold_in does not change)."""
        import jax

        return jax.random.fold_in(jax.random.PRNGKey(self.cfg.seed), idx)

    def measure(self, prm, idx):
        """Grasp ``idx``'s measurements (one grasp; vmap it): dict of poses (m, n, 4, 4), twists
        (m, n, 6), s_true (n, 3), init ((n, 2) or absent) and infeasible (), from the key
        fold_in(seed, idx) (for a synth cell under threefry's non-partitionable form)."""
        import jax

        key = self._key(idx)
        if self.cfg.source != "synth":
            return self._hand(prm, key)
        # A synthetic grasp is hundreds of small random draws and little else, so drawing is the
        # larger part of a synth chunk on the CPU; threefry's non-partitionable form draws them
        # faster (benchmarks/RESULTS.md, "A synthetic study's chunk").  Nothing is partitioned
        # here: each device draws its own grasps.  The equations traced in this block keep the
        # setting (JAX records it per equation), wherever the chunk program is compiled.  It is a
        # different stream from the default's, so the cell hash names it (StudyConfig.hash_of).
        with jax.threefry_partitionable(False):
            return self.synth(prm, key)

    def _init(self, tips, s_true, prm, key):
        import jax
        import jax.numpy as jnp

        ang = jnp.deg2rad(prm["init_error_deg"])
        keys = jax.random.split(key, len(tips))
        return jnp.stack([t.to_u(tilted_point(t, s_true[i], ang, keys[i])) for i, t in enumerate(tips)])

    def _out(self, tips, poses, twists, s_true, prm, key, infeasible):
        out = dict(poses=poses, twists=twists, s_true=s_true, infeasible=infeasible)
        if self.cell["init_error_deg"] != "global":
            out["init"] = self._init(tips, s_true, prm, key)
        return out

    def _true_tips(self, prm, key, tips):
        """The tips as they truly are (the model-error factors; the estimator gets ``tips``): every
        tip grown by tip_radius_error_mm and moved tip_offset_mm in a random direction (its own
        stream, so a cell without model error draws what it did before)."""
        import jax.numpy as jnp

        from ..model_error import perturb_tips

        n, dtype = len(tips), prm["omega"].dtype
        d = tip_directions(key, n, dtype)
        theta = jnp.concatenate(
            [jnp.full((n,), 1e-3 * prm["tip_radius_error_mm"], dtype), (1e-3 * prm["tip_offset_mm"] * d).reshape(-1)]
        )
        return perturb_tips(tips, theta)

    def synth(self, prm, key):
        """One synthetic grasp from ``key`` (:func:`contactjax.synth.random_grasp` on the cell's tips,
        true tips moved by the cell's model error): :meth:`measure`'s dict."""
        import jax

        from ..synth import random_grasp

        c = self.cell
        dtype = prm["omega"].dtype
        tips = self.tips(prm)
        k1, k2 = jax.random.split(key)
        g = random_grasp(
            k1,
            self._true_tips(prm, key, tips),
            c["m"],
            c["contact_true"],
            object_radius=prm["object_radius"],
            omega_scale=prm["omega"],
            v_scale=prm["speed"],
            twist_noise=prm["twist_noise"],
            pose_noise=(prm["pose_noise_rad"], prm["pose_noise_m"]),
            dtype=dtype,
        )
        return self._out(tips, g.poses, g.twists, g.true_point_local, prm, k2, jax.numpy.zeros((), bool))

    def _hand(self, prm, key):
        import jax
        import jax.numpy as jnp

        c, hand, st = self.cell, self.hand, self.setup
        ks = jax.random.split(key, 4)
        g = hand_grasp(hand, st, self.s0, ks[0], prm["qpos_jitter"], prm["point_jitter_deg"])
        # the model's error: the contacts lie on the true tips (the nominal tip's point moved with
        # its tip), the joints' true zeros are off the logged ones
        true_tips = self._true_tips(prm, key, g.tips)
        s_true = jnp.stack([t.project(t.center - g.tips[i].center + g.s_true[i]) for i, t in enumerate(true_tips)])
        g = g._replace(s_true=s_true)
        names, adr = hand.offset_joints
        dq = jnp.deg2rad(prm["joint_offset_deg"]) * joint_draws(key, len(adr), prm["omega"].dtype)
        Vo = random_object_twists(ks[1], c["m"], g.centre, prm["omega"], prm["speed"])
        poses, twists, err = hand_measure(
            hand, st, g, Vo, ks[2], prm["qpos_noise"], prm["qvel_noise"], qpos_offset=(adr, -dq)
        )
        scale = prm["omega"] * 0.05 + prm["speed"]  # m/s: the motion's speed at a 5 cm lever
        infeasible = jax.numpy.max(err) > 1e-6 * jax.numpy.maximum(scale, 1e-12)
        return self._out(g.tips, poses, twists, g.s_true, prm, ks[3], infeasible)
