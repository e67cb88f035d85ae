"""Study configuration: the factors, the TOML schema (every error names its key) and the cells."""

from __future__ import annotations

import hashlib
import itertools
import json
import math
import os
import tomllib
from dataclasses import dataclass, field

__all__ = [
    "FACTORS",
    "ESTIMATORS",
    "SOURCES",
    "MODEL_FACTORS",
    "MODEL_SWEEPS",
    "TIP_SHAPES",
    "SOLVERS",
    "CONTACTS",
    "METRICS",
    "StudyConfig",
    "load_config",
    "parse_config",
    "cells",
    "config_error",
]

# name: (default, kind, sources).  kind: "int" static, "str" static, "sfloat" (a positive number,
# static), "float" traced (>= 0), "pfloat" traced (> 0), "init" (float traced, or the string
# "global": multi-start global search, static).
FACTORS = {
    "m": (10, "int", ("synth", "hand")),
    "init_error_deg": (10.0, "init", ("synth", "hand")),
    "contact_assumed": ("rolling-twist", "str", ("synth", "hand")),
    "contact_true": ("rolling-twist", "str", ("synth", "hand")),
    "omega": (0.5, "float", ("synth", "hand", "rolling")),  # rad/s: object angular velocity scale
    "speed": (0.02, "float", ("synth", "hand", "rolling")),  # m/s: velocity of the grasp centre
    # synth only
    "fingers": (3, "int", ("synth",)),
    "tip_shape": ("sphere", "str", ("synth",)),
    "tip_radius": (0.012, "float", ("synth",)),  # m
    "object_radius": (0.03, "float", ("synth",)),  # m
    "twist_noise": (0.0, "float", ("synth",)),  # rad/s (linear parts scaled by speed / omega)
    "pose_noise_rad": (0.0, "float", ("synth",)),
    "pose_noise_m": (0.0, "float", ("synth",)),
    # hand (and rolling logs)
    "qpos_noise": (0.0, "float", ("hand", "rolling", "physics")),  # rad: encoder noise on every chain joint
    "qvel_noise": (0.0, "float", ("hand", "rolling", "physics")),  # rad/s
    "qpos_jitter": (0.05, "float", ("hand",)),  # rad: random grasp configurations about the keyframe
    "point_jitter_deg": (15.0, "float", ("hand",)),  # random contact points about the keyframe's
    # the hand model's error (contactjax.model_error): the truth is made with the true tips and
    # joints, the estimator is given the nominal ones
    # (rolling and physics logs: the truth is the scene's hand, the estimator's model is off by as much)
    "tip_radius_error_mm": (0.0, "float", ("synth", "hand", "rolling", "physics")),  # every tip grown by this (mm)
    # every tip's centre moved this far, in a random direction per grasp and tip
    "tip_offset_mm": (0.0, "float", ("synth", "hand", "rolling", "physics")),
    # each joint's zero offset ~ N(0, level^2), per grasp
    "joint_offset_deg": (0.0, "float", ("hand", "rolling", "physics")),
    # whole logs (rolling and physics)
    "estimator": ("smooth", "str", ("rolling", "physics")),  # ESTIMATORS
    "seconds": (10.0, "sfloat", ("rolling", "physics")),  # log length (25 ms samples)
    "window": (40, "int", ("rolling", "physics")),  # samples: identify's windows, and track's start window
    "motion": ("rich", "str", ("rolling",)),  # contactjax.sim.kinematic.MOTIONS
    # physics logs only (contactjax.sim.physics: the fingers squeeze, a random wrench moves the object)
    "squeeze": (0.115, "float", ("physics",)),  # rad added to every actuated joint's target, closing
    "wrench": (1.0, "float", ("physics",)),  # scale of the random wrench (1: up to 0.5 N, 0.04 N m)
    "friction": (1.0, "pfloat", ("physics",)),  # sliding friction of the tips and the object
    "solref": (0.005, "pfloat", ("physics",)),  # s: contact time constant (clamped to 2 physics steps)
    "impratio": (100.0, "pfloat", ("physics",)),  # friction rows' impedance over the normal's
}
# factor defaults that differ by source (the rolling motions of benchmarks/bench_smooth.py)
SOURCE_DEFAULTS = {"rolling": {"omega": 0.1, "speed": 0.01}}
SOURCES = ("synth", "hand", "rolling", "physics")
#: the model-error factors: at their default 0 they leave a cell's identity (and results) as before
MODEL_FACTORS = ("tip_radius_error_mm", "tip_offset_mm", "joint_offset_deg")
#: how a study sweeps the model-error factors: "crossed" (the full factorial, as every other
#: factor) or "one-at-a-time" (each model error's levels alone, the others at their base value,
#: crossed with the other factors: the cells a sensitivity and its figure use)
MODEL_SWEEPS = ("crossed", "one-at-a-time")
#: estimators of the rolling-log source: the whole-log smoother (no initial guess), the online
#: observer started by identify on the first ``window`` samples (contactjax.logs.track_log's
#: default), and identify (global search) on every ``window`` samples
ESTIMATORS = ("smooth", "track", "identify")
TIP_SHAPES = ("sphere", "ellipsoid", "capsule")
# "batch": contactjax.identify picks its structure-of-arrays kernel for cells that assume rolling
# with twist (much faster on the CPU, benchmarks/RESULTS.md "bench_study"); other contact
# models, and every cell with "vmap", use the vmapped per-grasp path.  Both find the same
# minimum (tests/test_batch.py); covariances are not part of a study's results.
SOLVERS = ("batch", "vmap")
CONTACTS = ("rolling-twist", "rolling", "sliding")
METRICS = (
    "point_err_median_mm",
    "point_err_p90_mm",
    "normal_err_median_deg",
    "normal_err_p90_deg",
    "success_rate",
    "converged_rate",
    "mean_iterations",
    "infeasible",
    # grasps per solver status other than converged (contactjax.solution.Status), so that a study
    # shows why its grasps failed, not only how many
    "n_max_iterations",
    "n_degenerate",
    "n_underdetermined",
    "n_nonfinite_input",
    "n_inconsistent",
    "n_nonfinite_result",
    "n_ambiguous",
    "n_infeasible",
    # rolling logs: RMS contact error over every sample, finger and grasp, the RMS of the smoother
    # model's Cramér-Rao bound (contactjax.smoother.bound) over the same, and their ratio
    "rmse_mm",
    "crb_rms_mm",
    "efficiency",
    # physics logs: grasps that lost a contact or dropped the object (both in ``infeasible`` and left
    # out of the errors), and the contacts' slip as a percentage of their speed over the tips
    "n_lost_contact",
    "n_dropped",
    "slip_pct",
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
    hand_calibration: str | None = None
    solver: str = "batch"
    model_errors: str = "crossed"
    path: str = field(default="", compare=False)

    def hash_of(self, cell: dict) -> str:
        """Identity of one cell's results: everything that changes them (not chunk or path)."""
        key = dict(
            v=1,
            solver=self.solver,
            source=self.source,
            grasps=self.grasps,
            seed=self.seed,
            dtype=self.dtype,
            max_iter=self.max_iter,
            n_starts=self.n_starts,
            hand=self.hand_model and [model_digest(self.hand_model), list(self.hand_tips), self.hand_keyframe],
            cell={k: cell[k] for k in sorted(cell) if not (k in MODEL_FACTORS and cell[k] == 0)},
        )
        if self.source == "synth":  # its grasps are drawn with another threefry form (program.Program.measure)
            key["draw"] = "threefry, not partitionable"
        if self.hand_model and self.hand_object != "object":  # the logs' object body (rolling, physics)
            key["object"] = self.hand_object
        if self.hand_calibration:  # the calibrated hand is another hand
            with open(self.hand_calibration, "rb") as f:
                key["calibration"] = hashlib.sha1(f.read()).hexdigest()
        return hashlib.sha1(json.dumps(key, sort_keys=True, default=str).encode()).hexdigest()[:16]


def model_digest(path: str) -> str:
    """Identity of a compiled MJCF model: a hash of every numeric array of ``mujoco.MjModel``
    (geometry, inertia, joints, meshes, keyframes, names) and of its physics options, so that
    included files and meshes count and the file's location does not (the arrays of asset
    paths are left out).  A model that does not compile is identified by its file's bytes (the
    runner reports the compile error).  Compiled on every call (milliseconds): a cache keyed on
    the top-level file would miss an edit to an included one."""
    import mujoco
    import numpy as np

    h = hashlib.sha1()
    try:
        m = mujoco.MjModel.from_xml_path(path)
    except Exception:  # noqa: BLE001 -- reported where the runner loads the hand
        with open(path, "rb") as f:
            h.update(b"uncompiled:" + f.read())
        return h.hexdigest()[:16]
    for obj, skip in ((m, ("paths", "npaths")), (m.opt, ())):
        for k in sorted(dir(obj)):
            if k.startswith("_") or k in skip or k.endswith("_pathadr"):
                continue
            v = getattr(obj, k)
            if isinstance(v, (np.ndarray, int, float)):
                h.update(k.encode() + np.ascontiguousarray(v).tobytes())
    return h.hexdigest()[:16]


def config_error(msg):
    return ValueError(f"CONFIG: {msg}")


def _check_level(name, v):
    kind = FACTORS[name][1]
    if kind == "int":
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise config_error(f"{name} = {v!r}: must be a positive integer")
    elif kind == "float":
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
            raise config_error(f"{name} = {v!r}: must be a non-negative number")
        v = float(v)
    elif kind == "init":
        if v == "global":
            return v
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or not 0 <= v < 90:
            raise config_error(f'{name} = {v!r}: must be an angle in [0, 90) degrees or "global"')
        v = float(v)
    elif kind == "pfloat":
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
            raise config_error(f"{name} = {v!r}: must be a positive number")
        v = float(v)
    elif kind == "sfloat":
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
            raise config_error(f"{name} = {v!r}: must be a positive number")
        v = float(v)
    elif kind == "str":
        from ..sim.kinematic import MOTIONS

        allowed = {"tip_shape": TIP_SHAPES, "estimator": ESTIMATORS, "motion": MOTIONS}.get(name, CONTACTS)
        if v not in allowed:
            raise config_error(f"{name} = {v!r}: must be one of {', '.join(allowed)}")
    if name == "fingers" and v < 2:
        raise config_error("fingers must be >= 2")
    return v


def load_config(path: str) -> StudyConfig:
    """Read and validate a study TOML file; every error names the key (ValueError)."""
    try:
        with open(path, "rb") as f:
            raw = tomllib.load(f)
    except FileNotFoundError:
        raise ValueError(f"CONFIG: no such file: {path}") from None
    except IsADirectoryError:
        raise ValueError(f"CONFIG: {path} is a folder, not a TOML file") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"CONFIG: {path} is not valid TOML: {e}") from None
    return parse_config(raw, path)


def parse_config(raw: dict, path: str = "") -> StudyConfig:
    unknown = set(raw) - {"study", "hand", "base", "factors"}
    if unknown:
        raise config_error(f"unknown table(s) {sorted(unknown)}; expected [study], [hand], [base], [factors]")
    for tbl in ("study", "hand", "base", "factors"):
        if tbl in raw and not isinstance(raw[tbl], dict):
            raise config_error(f"{tbl} = {raw[tbl]!r}: must be a table ([{tbl}])")
    st = dict(raw.get("study", {}))
    known = {
        "name",
        "source",
        "grasps",
        "chunk",
        "seed",
        "dtype",
        "max_iter",
        "n_starts",
        "success_mm",
        "solver",
        "model_errors",
    }
    if set(st) - known:
        raise config_error(f"[study] unknown key(s) {sorted(set(st) - known)}")
    source = st.get("source", "synth")
    if source not in SOURCES:
        raise config_error(f"[study] source = {source!r}: must be one of {', '.join(map(repr, SOURCES))}")

    def pos_int(k, d, least=1):
        v = st.get(k, d)
        if isinstance(v, bool) or not isinstance(v, int) or v < least:
            what = "a positive integer" if least == 1 else f"an integer >= {least}"
            raise config_error(f"[study] {k} = {v!r}: must be {what}")
        return v

    dtype = st.get("dtype", "float64")
    if dtype not in ("float32", "float64"):
        raise config_error(f"[study] dtype = {dtype!r}: must be float32 or float64")
    solver = st.get("solver", "batch")
    if solver not in SOLVERS:
        raise config_error(f"[study] solver = {solver!r}: must be one of {', '.join(map(repr, SOLVERS))}")
    model_errors = st.get("model_errors", "crossed")
    if model_errors not in MODEL_SWEEPS:
        raise config_error(
            f"[study] model_errors = {model_errors!r}: must be one of {', '.join(map(repr, MODEL_SWEEPS))}"
        )
    success = st.get("success_mm", 1.0)
    if isinstance(success, bool) or not isinstance(success, (int, float)) or not success > 0:
        raise config_error(f"[study] success_mm = {success!r}: must be a positive number")
    base = {k: v[0] for k, v in FACTORS.items() if source in v[2]}
    base.update(SOURCE_DEFAULTS.get(source, {}))
    for tbl in ("base", "factors"):
        for k in raw.get(tbl, {}):
            if k not in FACTORS:
                raise config_error(f"[{tbl}] unknown factor {k!r}; known: {', '.join(FACTORS)}")
            if source not in FACTORS[k][2]:
                which = " or ".join(repr(x) for x in FACTORS[k][2])
                raise config_error(f"[{tbl}] factor {k!r} applies to source {which} only (this study: {source!r})")
    for k, v in raw.get("base", {}).items():
        base[k] = _check_level(k, v)
    factors = {}
    for k, levels in raw.get("factors", {}).items():
        if not isinstance(levels, list) or not levels:
            raise config_error(f"[factors] {k} must be a non-empty list of levels")
        factors[k] = [_check_level(k, v) for v in levels]
        if len(set(map(str, factors[k]))) != len(factors[k]):
            raise config_error(f"[factors] {k} has repeated levels")
    if "omega" in base and "speed" in base:
        om, sp = factors.get("omega", [base["omega"]]), factors.get("speed", [base["speed"]])
        if any(float(o) == 0 for o in om) and any(float(v) == 0 for v in sp):
            raise config_error("omega = speed = 0 in some cell: its grasps would not move (no information, NaN errors)")
    hand_model, tips, keyframe, obj, calibration = None, (), "grasp", "object", None
    if source in ("hand", "rolling", "physics"):
        h = dict(raw.get("hand", {}))
        known = {"model", "tips", "keyframe", "object", "calibration"}
        if set(h) - known:
            raise config_error(f"[hand] unknown key(s) {sorted(set(h) - known)}")
        if "model" not in h or "tips" not in h:
            raise config_error("[hand] needs model (MJCF path, relative to the config file) and tips (geom names)")
        hand_model = h["model"]
        if not isinstance(hand_model, str):
            raise config_error(f"[hand] model = {hand_model!r}: must be a path (a string)")
        if not (
            isinstance(h["tips"], str) or (isinstance(h["tips"], list) and all(isinstance(t, str) for t in h["tips"]))
        ):
            raise config_error(
                f"[hand] tips = {h['tips']!r}: must be geom or body names (a string or a list of strings)"
            )
        for k in ("keyframe", "object"):
            if k in h and not isinstance(h[k], str):
                raise config_error(f"[hand] {k} = {h[k]!r}: must be a name (a string)")
        if "calibration" in h:
            calibration = h["calibration"]
            if not isinstance(calibration, str):
                raise config_error(f"[hand] calibration = {calibration!r}: must be a path (a string)")
            if path and not os.path.isabs(calibration):
                calibration = os.path.join(os.path.dirname(os.path.abspath(path)), calibration)
            if not os.path.isfile(calibration):
                raise config_error(f"[hand] calibration: no such file: {calibration}")
        if path and not os.path.isabs(hand_model):
            hand_model = os.path.join(os.path.dirname(os.path.abspath(path)), hand_model)
        if not os.path.isfile(hand_model):
            raise config_error(f"[hand] model: no such file: {hand_model}")
        tips = tuple(h["tips"].split(",") if isinstance(h["tips"], str) else h["tips"])
        keyframe = h.get("keyframe", "grasp")
        obj = h.get("object", "object")
        for k in ("contact_true",) if source == "hand" else ():
            levels = factors.get(k, [base[k]])
            if any(v != "rolling-twist" for v in levels):
                raise config_error(f"{k}: the hand source generates rolling-with-twist motions only")
    elif raw.get("hand"):
        raise config_error('[hand] is only used with source = "hand", "rolling" or "physics"')
    if source in ("rolling", "physics"):
        _check_rolling_lengths(base, factors)
    return StudyConfig(
        name=str(st.get("name", os.path.splitext(os.path.basename(path))[0] or "study")),
        source=source,
        grasps=pos_int("grasps", 1024),
        # physics: MJX rollouts run fastest in small batches (benchmarks/RESULTS.md, "MJX physics rollouts")
        chunk=pos_int("chunk", 32 if source == "physics" else 1024),
        seed=pos_int("seed", 0, least=0),
        dtype=dtype,
        max_iter=pos_int("max_iter", 60 if source in ("rolling", "physics") else 20),  # the smoother's default
        n_starts=pos_int("n_starts", 32),
        success_mm=float(success),
        base=base,
        factors=factors,
        hand_model=hand_model,
        hand_tips=tips,
        hand_keyframe=keyframe,
        hand_object=obj,
        hand_calibration=calibration,
        solver=solver,
        model_errors=model_errors,
        path=path,
    )


def _check_rolling_lengths(base, factors):
    """Every cell's log must hold at least one window (of at least 4 samples: identify's minimum for
    three rolling fingers is fewer, but a window that short says little) and 3 samples to smooth."""
    for sec in factors.get("seconds", [base["seconds"]]):
        T = int(round(sec / 0.025)) + 1
        for w in factors.get("window", [base["window"]]):
            if w < 4 or w > T:
                raise config_error(
                    f"window = {w}: must be between 4 samples and the log's {T} samples (seconds = {sec:g}, 25 ms)"
                )


def cells(cfg: StudyConfig) -> list[dict]:
    """Every cell of the sweep: base values overridden by one level per factor; the full factorial,
    except that with ``model_errors = "one-at-a-time"`` the model-error factors are swept one at a
    time (the base, then each level of each above its base, the others at theirs)."""
    names = list(cfg.factors)
    if cfg.model_errors == "one-at-a-time":
        rest = [k for k in names if k not in MODEL_FACTORS]
        model = [k for k in names if k in MODEL_FACTORS]
        combos = [{}] + [{k: v} for k in model for v in cfg.factors[k] if v != cfg.base.get(k, 0.0)]
    else:
        rest, combos = names, [{}]
    out = []
    for levels in itertools.product(*(cfg.factors[k] for k in rest)):
        for extra in combos:
            c = dict(cfg.base)
            c.update(zip(rest, levels))
            c.update(extra)
            out.append(c)
    return out
