"""Monte-Carlo sensitivity studies (``contactjax study CONFIG.toml``).

A study is a full-factorial sweep over *factors* (noise, number of samples m, motion amplitude,
tip shape and size, object size, number of fingers, true vs assumed contact model, initial-guess
error); every *cell* of the sweep runs ``grasps`` random grasps through one jitted, vmapped
program: draw the grasp -> make its measurements -> identify the batch
(:func:`contactjax.identify` on the batch: its structure-of-arrays kernel for rolling with twist;
``[study] solver = "vmap"`` uses the vmapped per-grasp path for all) -> errors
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

Layout: :mod:`.config` (TOML, factors, cells), :mod:`.program` (the traced chunk program of one
static configuration), :mod:`.runner` (sharding, chunking, resume), :mod:`.report` (metrics, CSV,
figures); grasp generation lives in :mod:`contactjax.sim.grasps`.
"""

from __future__ import annotations

from .config import CONTACTS, FACTORS, METRICS, SOLVERS, TIP_SHAPES, StudyConfig, cells, load_config, parse_config
from .report import plots, summarize, write_csv
from .runner import Runner, mesh, run_study

__all__ = [
    "StudyConfig",
    "load_config",
    "parse_config",
    "cells",
    "run_study",
    "Runner",
    "mesh",
    "summarize",
    "write_csv",
    "plots",
    "FACTORS",
    "CONTACTS",
    "METRICS",
    "SOLVERS",
    "TIP_SHAPES",
]
