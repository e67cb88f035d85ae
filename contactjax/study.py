"""Monte-Carlo sensitivity studies (``contactjax study CONFIG.toml``).

A study is a full-factorial sweep over *factors* (noise, number of samples m, motion amplitude,
tip shape and size, object size, number of fingers, true vs assumed contact model, initial-guess
error); every *cell* of the sweep runs ``grasps`` random grasps through one jitted, vmapped
program: draw the grasp -> make its measurements -> identify the batch
(:func:`contactjax.identify_batch` for rolling with twist, else a vmapped
:func:`contactjax.identify`; ``[study] solver = "vmap"`` uses the latter for all) -> errors
against the truth.  Two sources of grasps:

* ``source = "synth"``: :func:`contactjax.synth.random_grasp` (exact twist-level data about a
  sphere object, optional twist/pose noise) with tips built from the factors.
* ``source = "hand"``: an MJCF hand at a grasp keyframe.  Each grasp jitters the independent
  joints about the keyframe and the contact points over the tips, moves the object with m random
  twists, solves the joint velocities that keep every contact rolling with twist
  (:func:`contactjax.sim.probing.traced_qvel`), adds encoder noise to qpos and qvel and maps the
  noisy joint log to the tips through MJX - the path of a real joint log.

Static factors (m, fingers, tip shape, contact models, ``init_error_deg = "global"``) select the
compiled program; numeric factors are traced, so a noise sweep compiles once.  Every cell uses the
same grasp seeds (common random numbers: differences between cells are not sampling noise).

The grasp axis is sharded over all local devices (``NamedSharding`` on a 1-D ``Mesh``) and
processed ``chunk`` grasps at a time, so memory is bounded for any study size; per-grasp
results do not depend on the device count (tested with 4 forced host devices).  Finished cells
are stored as ``OUT/cells/<hash>.npz`` (per-grasp errors, status, iterations) and a re-run skips
them: a study can be interrupted and resumed.  Outputs: ``OUT/results.csv`` (one row per cell)
and PNG plots (:func:`plots`).
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
import os
import time
import tomllib
from dataclasses import dataclass, field
from typing import NamedTuple

import jax
import numpy as np

from .geometry import cast_surfaces

__all__ = ["HandGrasp", "hand_grasp", "hand_measure", "load_hand_grasp", "motion_twists", "random_object_twists", "StudyConfig", "load_config", "cells", "run_study", "summarize", "write_csv", "plots", "FACTORS"]

# name: (default, kind, sources).  kind: "int" static, "str" static, "float" traced,
# "init" (float traced, or the string "global": multi-start global search, static).
FACTORS = {
    "m": (10, "int", ("synth", "hand")),
    "init_error_deg": (10.0, "init", ("synth", "hand")),
    "contact_assumed": ("rolling-twist", "str", ("synth", "hand")),
    "contact_true": ("rolling-twist", "str", ("synth", "hand")),
    "omega": (0.5, "float", ("synth", "hand")),  # rad/s: object angular velocity scale
    "speed": (0.02, "float", ("synth", "hand")),  # m/s: velocity of the grasp centre
    # synth only
    "fingers": (3, "int", ("synth",)),
    "tip_shape": ("sphere", "str", ("synth",)),
    "tip_radius": (0.012, "float", ("synth",)),  # m
    "object_radius": (0.03, "float", ("synth",)),  # m
    "twist_noise": (0.0, "float", ("synth",)),  # rad/s (linear parts scaled by speed / omega)
    "pose_noise_rad": (0.0, "float", ("synth",)),
    "pose_noise_m": (0.0, "float", ("synth",)),
    # hand only
    "qpos_noise": (0.0, "float", ("hand",)),  # rad: encoder noise on every chain joint
    "qvel_noise": (0.0, "float", ("hand",)),  # rad/s
    "qpos_jitter": (0.05, "float", ("hand",)),  # rad: random grasp configurations about the keyframe
    "point_jitter_deg": (15.0, "float", ("hand",)),  # random contact points about the keyframe's
}
TIP_SHAPES = ("sphere", "ellipsoid", "capsule")
# "batch": cells that assume rolling with twist are solved by contactjax.identify_batch (the
# structure-of-arrays solver: identification 15-28x, the whole hand pipeline 3.7-5.9x the
# grasps/s of the vmapped one on a CPU core, benchmarks/RESULTS.md); other contact
# models, and every cell with "vmap", by jax.vmap(contactjax.identify).  Both find the same
# minimum (tests/test_batch.py); covariances are not part of a study's results.
SOLVERS = ("batch", "vmap")
CONTACTS = ("rolling-twist", "rolling", "sliding")
METRICS = (
    "point_err_median_mm", "point_err_p90_mm", "normal_err_median_deg", "normal_err_p90_deg",
    "success_rate", "converged_rate", "mean_iterations", "infeasible",
)


@dataclass(frozen=True)
class StudyConfig:
    """A parsed, validated study (see ``assets/studies/*.toml`` and the README)."""

    name: str
    source: str
    grasps: int
    chunk: int
    seed: int
    dtype: str
    max_iter: int
    n_starts: int
    success_mm: float
    base: dict
    factors: dict  # name -> list of levels (sweep order)
    hand_model: str | None = None
    hand_tips: tuple = ()
    hand_keyframe: str = "grasp"
    hand_object: str = "object"
    solver: str = "batch"
    path: str = field(default="", compare=False)

    def hash_of(self, cell: dict) -> str:
        """Identity of one cell's results: everything that changes them (not chunk or path)."""
        key = dict(v=1, solver=self.solver, source=self.source, grasps=self.grasps, seed=self.seed, dtype=self.dtype, max_iter=self.max_iter,
                   n_starts=self.n_starts, hand=[self.hand_model and os.path.abspath(self.hand_model), list(self.hand_tips),
                                                 self.hand_keyframe], cell={k: cell[k] for k in sorted(cell)})
        return hashlib.sha1(json.dumps(key, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _err(msg):
    return ValueError(f"CONFIG: {msg}")


def _check_level(name, v):
    kind = FACTORS[name][1]
    if kind == "int":
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise _err(f"{name} = {v!r}: must be a positive integer")
    elif kind == "float":
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
            raise _err(f"{name} = {v!r}: must be a non-negative number")
        v = float(v)
    elif kind == "init":
        if v == "global":
            return v
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or not 0 <= v < 90:
            raise _err(f"{name} = {v!r}: must be an angle in [0, 90) degrees or \"global\"")
        v = float(v)
    elif kind == "str":
        allowed = TIP_SHAPES if name == "tip_shape" else CONTACTS
        if v not in allowed:
            raise _err(f"{name} = {v!r}: must be one of {', '.join(allowed)}")
    if name == "fingers" and v < 2:
        raise _err("fingers must be >= 2")
    return v


def load_config(path: str) -> StudyConfig:
    """Read and validate a study TOML file; every error names the key (ValueError)."""
    try:
        with open(path, "rb") as f:
            raw = tomllib.load(f)
    except FileNotFoundError:
        raise ValueError(f"CONFIG: no such file: {path}") from None
    except tomllib.TOMLDecodeError as e:
        raise ValueError(f"CONFIG: {path} is not valid TOML: {e}") from None
    return parse_config(raw, path)


def parse_config(raw: dict, path: str = "") -> StudyConfig:
    unknown = set(raw) - {"study", "hand", "base", "factors"}
    if unknown:
        raise _err(f"unknown table(s) {sorted(unknown)}; expected [study], [hand], [base], [factors]")
    st = dict(raw.get("study", {}))
    known = {"name", "source", "grasps", "chunk", "seed", "dtype", "max_iter", "n_starts", "success_mm", "solver"}
    if set(st) - known:
        raise _err(f"[study] unknown key(s) {sorted(set(st) - known)}")
    source = st.get("source", "synth")
    if source not in ("synth", "hand"):
        raise _err(f"[study] source = {source!r}: must be \"synth\" or \"hand\"")

    def pos_int(k, d):
        v = st.get(k, d)
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise _err(f"[study] {k} = {v!r}: must be a positive integer")
        return v

    dtype = st.get("dtype", "float64")
    if dtype not in ("float32", "float64"):
        raise _err(f"[study] dtype = {dtype!r}: must be float32 or float64")
    solver = st.get("solver", "batch")
    if solver not in SOLVERS:
        raise _err(f"[study] solver = {solver!r}: must be one of {', '.join(map(repr, SOLVERS))}")
    success = st.get("success_mm", 1.0)
    if isinstance(success, bool) or not isinstance(success, (int, float)) or not success > 0:
        raise _err(f"[study] success_mm = {success!r}: must be a positive number")
    base = {k: v[0] for k, v in FACTORS.items() if source in v[2]}
    for tbl in ("base", "factors"):
        for k in raw.get(tbl, {}):
            if k not in FACTORS:
                raise _err(f"[{tbl}] unknown factor {k!r}; known: {', '.join(FACTORS)}")
            if source not in FACTORS[k][2]:
                raise _err(f"[{tbl}] factor {k!r} applies to source {FACTORS[k][2][0]!r} only (this study: {source!r})")
    for k, v in raw.get("base", {}).items():
        base[k] = _check_level(k, v)
    factors = {}
    for k, levels in raw.get("factors", {}).items():
        if not isinstance(levels, list) or not levels:
            raise _err(f"[factors] {k} must be a non-empty list of levels")
        factors[k] = [_check_level(k, v) for v in levels]
        if len(set(map(str, factors[k]))) != len(factors[k]):
            raise _err(f"[factors] {k} has repeated levels")
    hand_model, tips, keyframe, obj = None, (), "grasp", "object"
    if source == "hand":
        h = dict(raw.get("hand", {}))
        if set(h) - {"model", "tips", "keyframe", "object"}:
            raise _err(f"[hand] unknown key(s) {sorted(set(h) - {'model', 'tips', 'keyframe', 'object'})}")
        if "model" not in h or "tips" not in h:
            raise _err("[hand] needs model (MJCF path, relative to the config file) and tips (geom names)")
        hand_model = h["model"]
        if path and not os.path.isabs(hand_model):
            hand_model = os.path.join(os.path.dirname(os.path.abspath(path)), hand_model)
        if not os.path.isfile(hand_model):
            raise _err(f"[hand] model: no such file: {hand_model}")
        tips = tuple(h["tips"].split(",") if isinstance(h["tips"], str) else h["tips"])
        keyframe = h.get("keyframe", "grasp")
        obj = h.get("object", "object")
        for k in ("contact_true",):
            levels = factors.get(k, [base[k]])
            if any(v != "rolling-twist" for v in levels):
                raise _err(f"{k}: the hand source generates rolling-with-twist motions only")
    elif raw.get("hand"):
        raise _err("[hand] is only used with source = \"hand\"")
    return StudyConfig(
        name=str(st.get("name", os.path.splitext(os.path.basename(path))[0] or "study")), source=source,
        grasps=pos_int("grasps", 1024), chunk=pos_int("chunk", 1024), seed=int(st.get("seed", 0)), dtype=dtype,
        max_iter=pos_int("max_iter", 20), n_starts=pos_int("n_starts", 32), success_mm=float(success), base=base,
        factors=factors, hand_model=hand_model, hand_tips=tips, hand_keyframe=keyframe, hand_object=obj, solver=solver, path=path,
    )


def cells(cfg: StudyConfig) -> list[dict]:
    """Every cell of the full-factorial sweep: base values overridden by one level per factor."""
    names = list(cfg.factors)
    out = []
    for levels in itertools.product(*(cfg.factors[k] for k in names)):
        c = dict(cfg.base)
        c.update(zip(names, levels))
        out.append(c)
    return out


# ------------------------------------------------------------------------------------------------
# one grasp (unbatched), traced


def _static_key(cell):
    return tuple((k, cell[k]) for k in sorted(cell) if FACTORS[k][1] in ("int", "str")) + (
        ("global", cell["init_error_deg"] == "global"),
    )


def _traced(cell, dtype):
    import jax.numpy as jnp

    return {k: jnp.asarray(0.0 if v == "global" else v, dtype) for k, v in cell.items() if FACTORS[k][1] in ("float", "init")}


def _tip_set(shape, n, r):
    from .geometry import Capsule, Ellipsoid, Sphere

    if shape == "sphere":
        return tuple(Sphere.create(r) for _ in range(n))
    if shape == "ellipsoid":
        return tuple(Ellipsoid.create((r, 0.85 * r, 1.25 * r)) for _ in range(n))
    return tuple(Capsule.create(r, 0.7 * r) for _ in range(n))


def _tilt(tip, s, angle, key):
    """The tip point whose direction from the tip's centre is that of s tilted by ``angle``
    (rad) in a random tangent direction (an initial guess ``angle`` away from s)."""
    import jax
    import jax.numpy as jnp

    from .spatial import safe_normalize, tangent_basis
    from .synth import _center

    c = _center(tip)
    d = safe_normalize(s - c)
    t1, t2 = tangent_basis(d)
    phi = jax.random.uniform(key, (), s.dtype, -jnp.pi, jnp.pi)
    t = jnp.cos(phi) * t1 + jnp.sin(phi) * t2
    return tip.project(c + 10.0 * tip.size() * (jnp.cos(angle) * d + jnp.sin(angle) * t))


def _errors(tips, sol, s_true):
    """Per-finger point error (m) and normal error (rad) in the tip frames."""
    import jax.numpy as jnp

    from .synth import tip_normal

    pe = jnp.sqrt(jnp.sum((sol.point_local - s_true) ** 2, -1))
    nt = jnp.stack([tip_normal(t, s_true[i]) for i, t in enumerate(tips)])
    cosang = jnp.clip(jnp.sum(sol.normal_local * nt, -1), -1.0, 1.0)
    return pe, jnp.arccos(cosang)


class _Program:
    """The program of one static configuration: f(params, indices (b,)) -> dict of (b, ...)
    per-grasp arrays.  Data flow: per grasp (vmapped) draw the grasp and make its measurements;
    the whole batch identified at once (:func:`contactjax.identify_batch` or a vmapped
    :func:`contactjax.identify`); per grasp (vmapped) the errors against the truth."""

    def __init__(self, cfg: StudyConfig, cell: dict, hand=None, setup=None, s0=None):
        self.cfg, self.cell, self.hand, self.setup, self.s0 = cfg, cell, hand, setup, s0

    def __call__(self, prm, idx):
        import jax

        meas = jax.vmap(self._measure, in_axes=(None, 0))(prm, idx)
        tips = self._tips(prm)
        sol = self._identify(tips, meas["poses"], meas["twists"], meas.get("init"))
        pe, ne = jax.vmap(lambda sl, st: _errors(tips, sl, st))(sol, meas["s_true"])
        return dict(point_err=pe, normal_err=ne, status=sol.status, iterations=sol.iterations, infeasible=meas["infeasible"])

    def _tips(self, prm):
        if self.cfg.source == "synth":
            return _tip_set(self.cell["tip_shape"], self.cell["fingers"], prm["tip_radius"])
        return cast_surfaces(self.hand.surfaces, prm["omega"].dtype)

    def _identify(self, tips, poses, twists, init):
        """poses (b, m, n, 4, 4), twists (b, m, n, 6), init (b, n, 2) or None (global search)."""
        import jax

        from .batch import identify_batch
        from .contact import get_model
        from .solve import identify

        contact = get_model(self.cell["contact_assumed"]).free
        if self.cfg.solver == "batch" and self.cell["contact_assumed"] == "rolling-twist":
            return identify_batch(tips, poses, twists, init, max_iter=self.cfg.max_iter, n_starts=self.cfg.n_starts)
        one = lambda p, v, u: identify(tips, p, v, contact, u, max_iter=self.cfg.max_iter, n_starts=self.cfg.n_starts)  # noqa: E731
        return jax.vmap(one, in_axes=(0, 0, None if init is None else 0))(poses, twists, init)

    def _measure(self, prm, idx):
        import jax

        key = jax.random.fold_in(jax.random.PRNGKey(self.cfg.seed), idx)
        return self._synth(prm, key) if self.cfg.source == "synth" else self._hand(prm, key)

    def _init(self, tips, s_true, prm, key):
        import jax
        import jax.numpy as jnp

        ang = jnp.deg2rad(prm["init_error_deg"])
        keys = jax.random.split(key, len(tips))
        return jnp.stack([t.to_u(_tilt(t, s_true[i], ang, keys[i])) for i, t in enumerate(tips)])

    def _out(self, tips, poses, twists, s_true, prm, key, infeasible):
        out = dict(poses=poses, twists=twists, s_true=s_true, infeasible=infeasible)
        if self.cell["init_error_deg"] != "global":
            out["init"] = self._init(tips, s_true, prm, key)
        return out

    def _synth(self, prm, key):
        import jax

        from .synth import random_grasp

        c = self.cell
        dtype = prm["omega"].dtype
        tips = self._tips(prm)
        k1, k2 = jax.random.split(key)
        g = random_grasp(k1, tips, c["m"], c["contact_true"], object_radius=prm["object_radius"],
                         omega_scale=prm["omega"], v_scale=prm["speed"], twist_noise=prm["twist_noise"],
                         pose_noise=(prm["pose_noise_rad"], prm["pose_noise_m"]), dtype=dtype)
        return self._out(tips, g.poses, g.twists, g.true_point_local, prm, k2, jax.numpy.zeros((), bool))

    def _hand(self, prm, key):
        import jax

        c, hand, st = self.cell, self.hand, self.setup
        ks = jax.random.split(key, 4)
        g = hand_grasp(hand, st, self.s0, ks[0], prm["qpos_jitter"], prm["point_jitter_deg"])
        Vo = random_object_twists(ks[1], c["m"], g.centre, prm["omega"], prm["speed"])
        poses, twists, err = hand_measure(hand, st, g, Vo, ks[2], prm["qpos_noise"], prm["qvel_noise"])
        scale = prm["omega"] * 0.05 + prm["speed"]  # m/s: the motion's speed at a 5 cm lever
        infeasible = jax.numpy.max(err) > 1e-6 * jax.numpy.maximum(scale, 1e-12)
        return self._out(g.tips, poses, twists, g.s_true, prm, ks[3], infeasible)


# ------------------------------------------------------------------------------------------------
# hand grasps (shared with contactjax.design)


class HandGrasp(NamedTuple):
    """One random grasp of a hand about its keyframe.  q (nq,) configuration; s_true (n, 3)
    contact points in the tip geom frames; poses (n, 4, 4) tip poses at q; centre (3,) centroid
    of the world contact points; ell () RMS distance of the contacts from it (m); tips: the
    hand's surfaces in the working dtype."""

    q: jax.Array
    s_true: jax.Array
    poses: jax.Array
    centre: jax.Array
    ell: jax.Array
    tips: tuple


def hand_grasp(hand, setup, s0, key, qpos_jitter, point_jitter_deg) -> HandGrasp:
    """Jitter the independent chain joints of the keyframe by ``qpos_jitter`` (rad, Gaussian)
    and each contact point by up to ``point_jitter_deg`` over its tip (uniform on the cap)."""
    import jax
    import jax.numpy as jnp

    from .sim.probing import coupled_qpos_traced

    dtype = jnp.asarray(qpos_jitter).dtype
    n = hand.n
    ks = jax.random.split(key, 3)
    tips = cast_surfaces(hand.surfaces, dtype)
    q = jnp.asarray(setup.q, dtype)
    q = q.at[setup.free_qpos].add(qpos_jitter * jax.random.normal(ks[0], (len(setup.free_qpos),), dtype))
    q = coupled_qpos_traced(hand, q)
    s0 = jnp.asarray(s0, dtype)
    tilt = jnp.deg2rad(point_jitter_deg) * jnp.sqrt(jax.random.uniform(ks[1], (n,), dtype))
    kk = jax.random.split(ks[2], n)
    s_true = jnp.stack([_tilt(t, s0[i], tilt[i], kk[i]) for i, t in enumerate(tips)])
    poses, _ = hand.tip_kinematics(q, jnp.zeros((hand.nv,), dtype))
    pw = jnp.einsum("nij,nj->ni", poses[:, :3, :3], s_true) + poses[:, :3, 3]
    centre = jnp.mean(pw, 0)
    ell = jnp.sqrt(jnp.mean(jnp.sum((pw - centre) ** 2, -1)))
    return HandGrasp(q, s_true, poses, centre, ell, tips)


def motion_twists(x, centre, ell):
    """Object twists (m, 6), world-origin convention, from dimensionless motion parameters
    x (m, 6) = [v_centre / ell, w] (rad/s): the grasp centre moves with ell * x[:3], the object
    turns with x[3:]."""
    import jax.numpy as jnp

    w = x[:, 3:]
    return jnp.concatenate([ell * x[:, :3] - jnp.cross(centre, w), w], -1)


def random_object_twists(key, m, centre, omega, speed):
    """m random object twists: angular velocity ~ N(0, omega^2 I), velocity of the grasp centre
    ~ N(0, speed^2 I)."""
    import jax
    import jax.numpy as jnp

    dtype = jnp.asarray(omega).dtype
    k1, k2 = jax.random.split(key)
    w = omega * jax.random.normal(k1, (m, 3), dtype)
    vc = speed * jax.random.normal(k2, (m, 3), dtype)
    return jnp.concatenate([vc - jnp.cross(centre, w), w], -1)


def hand_measure(hand, setup, g: HandGrasp, Vo, key, qpos_noise, qvel_noise, qvel=None):
    """The noisy measurements of object twists ``Vo`` (m, 6) at grasp ``g``: joint velocities that
    keep every contact rolling with twist, encoder noise on the chain joints (qpos, qvel), then
    the tips' poses and twists through MJX, as from a real joint log.  Returns poses (m, n, 4, 4),
    twists (m, n, 6) and the constraint mismatch (m,) (m/s).  ``qvel`` (m, nv): use these joint
    velocities (already solved) instead."""
    import jax
    import jax.numpy as jnp

    from .sim.probing import traced_qvel

    m = Vo.shape[0]
    dtype = Vo.dtype
    if qvel is None:
        qvel, _, err = traced_qvel(hand, setup, g.q, g.s_true, Vo)
    else:
        err = jnp.zeros((m,), dtype)
    k1, k2 = jax.random.split(key)
    qpos_log = jnp.broadcast_to(g.q, (m, hand.nq)).at[:, setup.chain_qpos].add(
        qpos_noise * jax.random.normal(k1, (m, len(setup.chain_qpos)), dtype))
    qvel_log = qvel + qvel_noise * jax.random.normal(k2, (m, hand.nv), dtype)
    poses, twists = jax.vmap(hand.tip_kinematics)(qpos_log, qvel_log)
    return poses, twists, err


def load_hand_grasp(model, tips, keyframe="grasp", object_geom="object"):
    """(hand, ProbeSetup, s0): a hand at a keyframe grasp, with the keyframe's contact points s0
    (n, 3) in the tip frames.  ValueError naming the argument when the keyframe is missing or a
    tip does not touch the object."""
    import mujoco

    from .hands import Hand
    from .sim.probing import ProbeSetup, grasp_contacts

    hand = Hand.from_mjcf(model, tips)
    k = mujoco.mj_name2id(hand.model, mujoco.mjtObj.mjOBJ_KEY, keyframe)
    if k < 0:
        raise ValueError(f"keyframe: no keyframe named {keyframe!r} in {model}")
    q0 = np.asarray(hand.model.key_qpos[k])
    s0, dist = grasp_contacts(hand, q0, object_geom)
    if np.abs(dist).max() > 1e-4:
        raise ValueError(f"keyframe: in {keyframe!r} not every tip touches {object_geom!r} (distances {np.round(dist, 5).tolist()} m)")
    return hand, ProbeSetup(hand, q0), s0


# ------------------------------------------------------------------------------------------------
# sharded, chunked runner


def mesh(devices=None):
    """A 1-D device mesh with axis ``"grasps"`` over ``devices`` (default: all devices; with
    ``jax.distributed`` initialised, every process's devices)."""
    import jax
    from jax.sharding import Mesh

    return Mesh(np.asarray(devices if devices is not None else jax.devices()), ("grasps",))


def _gather(x):
    import jax

    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        return np.asarray(multihost_utils.process_allgather(x, tiled=True))
    return np.asarray(x)


class _Runner:
    """Compiled per-chunk programs, one per static configuration, sharded over a mesh."""

    def __init__(self, cfg: StudyConfig, devices=None):
        import jax.numpy as jnp

        self.cfg = cfg
        self.mesh = mesh(devices)
        nd = self.mesh.size
        # ``chunk`` grasps per device per step (memory per device is bounded by it).  Per-grasp
        # results on 1 and k devices agree to rounding (DEVELOPMENT.md: statuses equal, points to
        # ~1e-14 m; an LM at a tolerance boundary may take another iteration or two).
        self.chunk = nd * min(cfg.chunk, int(math.ceil(cfg.grasps / nd)))
        self.dtype = jnp.dtype(cfg.dtype)
        self._progs = {}
        self.hand = self.setup = self.s0 = None
        if cfg.source == "hand":
            try:
                self.hand, self.setup, self.s0 = load_hand_grasp(cfg.hand_model, cfg.hand_tips, cfg.hand_keyframe, cfg.hand_object)
            except ValueError as e:
                raise _err(f"[hand] {e}") from None

    def program(self, cell):
        """The chunk program of this cell's static configuration: ``shard_map`` of the batch
        program (:class:`_Program`) over the mesh (each device runs it on its own shard of grasp
        indices; no communication), compiled once for all devices."""
        import jax
        from jax.sharding import PartitionSpec

        try:
            from jax import shard_map
        except ImportError:  # older jax
            from jax.experimental.shard_map import shard_map

        key = _static_key(cell)
        if key not in self._progs:
            prog = _Program(self.cfg, cell, self.hand, self.setup, self.s0)
            try:  # the solver's scan carries start replicated and become per-device: skip the check
                sm = shard_map(prog, mesh=self.mesh, in_specs=(PartitionSpec(), PartitionSpec("grasps")),
                               out_specs=PartitionSpec("grasps"), check_vma=False)
            except TypeError:  # older jax: check_rep
                sm = shard_map(prog, mesh=self.mesh, in_specs=(PartitionSpec(), PartitionSpec("grasps")),
                               out_specs=PartitionSpec("grasps"), check_rep=False)
            self._progs[key] = jax.jit(sm)
        return self._progs[key]

    def run_cell(self, cell, on_chunk=None) -> dict:
        """Per-grasp results of one cell (NumPy arrays with leading axis ``grasps``).

        Each chunk's grasp indices are a global array sharded over the mesh (``NamedSharding``,
        built with ``make_array_from_callback`` so that it also works across processes).
        """
        import jax
        from jax.sharding import NamedSharding, PartitionSpec

        f = self.program(cell)
        sh = NamedSharding(self.mesh, PartitionSpec("grasps"))
        prm = _traced(cell, self.dtype)
        B, C = self.cfg.grasps, self.chunk
        outs = []
        for start in range(0, B, C):
            idx = np.arange(start, start + C, dtype=np.int32)  # past B: computed, then dropped
            arr = jax.make_array_from_callback((C,), sh, lambda sl, idx=idx: idx[sl])
            out = f(prm, arr)
            outs.append({k: _gather(v)[: min(C, B - start)] for k, v in out.items()})
            if on_chunk is not None:
                on_chunk(min(start + C, B), B)
        return {k: np.concatenate([o[k] for o in outs], 0) for k in outs[0]}


def summarize(res: dict, success_mm: float) -> dict:
    """One cell's metrics from its per-grasp arrays (NaN-safe: a non-finite error counts as a
    failure and is left out of the percentiles, never silently dropped from the success rate)."""
    from .solve import Status

    pe = np.asarray(res["point_err"], float) * 1e3  # (B, n) mm
    ne = np.rad2deg(np.asarray(res["normal_err"], float))
    st = np.asarray(res["status"])
    ok = np.isfinite(pe).all(1) & (st == Status.CONVERGED) & (pe.max(1) < success_mm) & ~np.asarray(res["infeasible"])
    fin = pe[np.isfinite(pe)]
    nfin = ne[np.isfinite(ne)]

    def pct(x, q):
        return float(np.percentile(x, q)) if x.size else float("nan")

    return dict(
        point_err_median_mm=pct(fin, 50), point_err_p90_mm=pct(fin, 90), normal_err_median_deg=pct(nfin, 50),
        normal_err_p90_deg=pct(nfin, 90), success_rate=float(ok.mean()), converged_rate=float((st == Status.CONVERGED).mean()),
        mean_iterations=float(np.mean(res["iterations"])), infeasible=int(np.sum(res["infeasible"])),
    )


def run_study(cfg: StudyConfig, out_dir: str, devices=None, progress=None, log=print) -> list[dict]:
    """Run (or resume) every cell; returns one row per cell (factors + metrics + seconds).

    ``progress(done_grasps, total_grasps, label)`` is called after every chunk.  Cells whose
    result file exists under ``out_dir/cells`` are loaded, not recomputed.
    """
    from .io import save_npz

    os.makedirs(os.path.join(out_dir, "cells"), exist_ok=True)
    all_cells = cells(cfg)
    runner = None
    rows = []
    total = len(all_cells) * cfg.grasps
    for ci, cell in enumerate(all_cells):
        h = cfg.hash_of(cell)
        path = os.path.join(out_dir, "cells", f"{h}.npz")
        label = f"cell {ci + 1}/{len(all_cells)}"
        if os.path.isfile(path):
            with np.load(path) as z:
                res = {k: z[k] for k in ("point_err", "normal_err", "status", "iterations", "infeasible")}
                secs = float(z["seconds"])
            resumed = True
        else:
            if runner is None:
                runner = _Runner(cfg, devices)
            t0 = time.time()
            res = runner.run_cell(cell, on_chunk=None if progress is None else
                                  (lambda d, b, ci=ci, label=label: progress(ci * cfg.grasps + d, total, label)))
            secs = time.time() - t0
            save_npz(path, dict(res, seconds=np.asarray(secs), cell=np.asarray(json.dumps(cell, default=str))), name="OUT")
            resumed = False
        if resumed and progress is not None:
            progress((ci + 1) * cfg.grasps, total, label + " (resumed)")
        row = {"cell": h, **{k: cell[k] for k in cfg.factors}, "grasps": cfg.grasps, **summarize(res, cfg.success_mm),
               "seconds": secs}
        rows.append(row)
        write_csv(rows, os.path.join(out_dir, "results.csv"), cfg)
    return rows


def write_csv(rows, path, cfg: StudyConfig):
    """Tidy CSV: one row per cell (atomic rewrite, so an interrupted study leaves a valid file)."""
    import csv

    cols = ["cell", *cfg.factors, "grasps", *METRICS, "seconds"]
    tmp = path + ".tmp"
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cols, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.items()})
    os.replace(tmp, path)


def plots(rows, cfg: StudyConfig, out_dir: str) -> list[str]:
    """PNG per swept factor: median (line) and p90 (dashed) contact-point error against the factor,
    one line per level of the next swept factor (others pooled by their median); and the success
    rate against every noise factor."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [k for k in cfg.factors if len(cfg.factors[k]) > 1]
    written = []

    def xs_of(f):
        lv = cfg.factors[f]
        num = all(isinstance(v, (int, float)) for v in lv)
        return lv, num

    for f in names:
        others = [g for g in names if g != f]
        g = others[0] if others else None
        lv, num = xs_of(f)
        fig, axes = plt.subplots(1, 2, figsize=(10, 4))
        for glevel in (cfg.factors[g] if g else [None]):
            sel = [r for r in rows if g is None or r[g] == glevel]
            med = [np.median([r["point_err_median_mm"] for r in sel if r[f] == v]) for v in lv]
            p90 = [np.median([r["point_err_p90_mm"] for r in sel if r[f] == v]) for v in lv]
            succ = [np.median([r["success_rate"] for r in sel if r[f] == v]) for v in lv]
            x = lv if num else np.arange(len(lv))
            lab = f"{g} = {glevel}" if g else "median"
            (line,) = axes[0].plot(x, med, "o-", label=lab)
            axes[0].plot(x, p90, "--", color=line.get_color(), alpha=0.6)
            axes[1].plot(x, succ, "o-", color=line.get_color(), label=lab)
        for ax in axes:
            if not num:
                ax.set_xticks(np.arange(len(lv)), [str(v) for v in lv])
            elif min(lv) > 0 and max(lv) / min(lv) > 20:
                ax.set_xscale("log")
            ax.set_xlabel(f)
            ax.grid(alpha=0.3)
        if all(r["point_err_median_mm"] > 0 for r in rows):
            axes[0].set_yscale("log")
        axes[0].set_ylabel("contact-point error [mm] (median: line, p90: dashed)")
        axes[1].set_ylabel(f"success rate (converged, error < {cfg.success_mm:g} mm)")
        axes[1].set_ylim(-0.02, 1.02)
        axes[0].legend(fontsize=8)
        fig.suptitle(f"{cfg.name}: {cfg.grasps} grasps per cell, source {cfg.source}")
        fig.tight_layout()
        p = os.path.join(out_dir, f"error_vs_{f}.png")
        fig.savefig(p, dpi=110)
        plt.close(fig)
        written.append(p)
    return written
