"""The study runner: cells one after another, each chunked and sharded over a device mesh; resumable."""

from __future__ import annotations

import json
import math
import os
import time

import numpy as np

from ..sim.grasps import load_hand_grasp
from .config import StudyConfig, cells, config_error
from .program import Program, static_key, traced
from .report import summarize, write_csv

__all__ = ["mesh", "Runner", "run_study"]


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


def _is_main() -> bool:
    """Process 0 (or the only process) writes the study's files."""
    import jax

    return jax.process_index() == 0


def _agree(flag: bool) -> bool:
    """Process 0's decision, the same in every process (a collective under ``jax.distributed``):
    whether a cell is resumed must not differ between processes, or their collectives diverge."""
    import jax

    if jax.process_count() == 1:
        return bool(flag)
    from jax.experimental import multihost_utils

    return bool(multihost_utils.broadcast_one_to_all(np.asarray(bool(flag))))


class Runner:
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
        # log_scene: the rolling or physics source's scene (after the hand), for its program
        self.hand = self.setup = self.s0 = self.log_scene = None
        self.notes = []
        model = cfg.hand_model
        if cfg.hand_calibration and cfg.source in ("hand", "rolling", "physics"):
            from ..sim.grasps import calibrated_scene

            try:
                model, note = calibrated_scene(
                    cfg.hand_model, cfg.hand_tips, cfg.hand_calibration, cfg.hand_keyframe, cfg.hand_object
                )
            except ValueError as e:
                raise config_error(f"[hand] {e}") from None
            self.notes.append(note)
        if cfg.source in ("rolling", "physics"):
            if cfg.source == "rolling":
                from .rolling import load_rolling_scene as load
            else:
                from .physics import load_physics_scene as load
            try:
                self.hand, *self.log_scene = load(model, cfg.hand_tips, cfg.hand_keyframe, cfg.hand_object)
            except ValueError as e:
                raise config_error(f"[hand] {e}") from None
        elif cfg.source == "hand":
            try:
                self.hand, self.setup, self.s0 = load_hand_grasp(
                    model, cfg.hand_tips, cfg.hand_keyframe, cfg.hand_object
                )
            except ValueError as e:
                raise config_error(f"[hand] {e}") from None

    def program(self, cell):
        """The chunk program of this cell's static configuration: ``shard_map`` of the batch
        program (:class:`.program.Program`) over the mesh (each device runs it on its own shard of grasp
        indices; no communication), compiled once for all devices.  Rolling and physics logs: the
        logs' program, then the estimator's (:class:`.rolling.RollingProgram`,
        :class:`.physics.PhysicsProgram`)."""
        key = static_key(cell)
        if key in self._progs:
            return self._progs[key]
        if self.cfg.source in ("rolling", "physics"):  # the logs' program is shared by every estimator's cells
            if self.cfg.source == "rolling":
                from . import rolling as source

                prog = source.RollingProgram(self.cfg, cell, self.hand, *self.log_scene)
            else:
                from . import physics as source

                prog = source.PhysicsProgram(self.cfg, cell, self.hand, *self.log_scene)
            lkey = ("logs",) + tuple((k, v) for k, v in key if k in source.LOG_FACTORS)
            if lkey not in self._progs:
                self._progs[lkey] = self._sharded(prog.logs)
            logs, est = self._progs[lkey], self._sharded(prog.estimate)
            self._progs[key] = lambda prm, idx: est(prm, logs(prm, idx))
        else:
            self._progs[key] = self._sharded(Program(self.cfg, cell, self.hand, self.setup, self.s0))
        return self._progs[key]

    def _sharded(self, fn):
        """jit of ``shard_map(fn)`` over the mesh: params replicated, the second argument (grasp
        indices, or a pytree of per-grasp arrays) and the outputs split along the grasp axis."""
        import jax
        from jax.sharding import PartitionSpec

        try:
            from jax import shard_map
        except ImportError:  # older jax
            from jax.experimental.shard_map import shard_map

        kw = dict(
            mesh=self.mesh, in_specs=(PartitionSpec(), PartitionSpec("grasps")), out_specs=PartitionSpec("grasps")
        )
        try:  # the solver's scan carries start replicated and become per-device: skip the check
            sm = shard_map(fn, **kw, check_vma=False)
        except TypeError:  # older jax: check_rep
            sm = shard_map(fn, **kw, check_rep=False)
        return jax.jit(sm)

    def run_cell(self, cell, on_chunk=None) -> dict:
        """Per-grasp results of one cell (NumPy arrays with leading axis ``grasps``).

        Each chunk's grasp indices are a global array sharded over the mesh (``NamedSharding``,
        built with ``make_array_from_callback`` so that it also works across processes).
        """
        import jax
        from jax.sharding import NamedSharding, PartitionSpec

        f = self.program(cell)
        sh = NamedSharding(self.mesh, PartitionSpec("grasps"))
        prm = traced(cell, self.dtype)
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


def _load_cell(path, grasps, source):
    """(results, seconds) of a finished cell file, or None if it is unreadable (a run stopped while
    writing, a disk error) or does not hold ``grasps`` results: then the cell is recomputed."""
    keys = ("point_err", "normal_err", "status", "iterations", "infeasible")
    keys += {"rolling": ("crb",), "physics": ("crb", "lost_contact", "dropped", "slip", "roll_speed")}.get(source, ())
    try:
        with np.load(path) as z:
            res = {k: z[k] for k in keys}
            secs = float(z["seconds"])
    except Exception:  # noqa: BLE001 - any damage to the file means: compute the cell again
        return None
    if any(len(res[k]) != grasps for k in keys):
        return None
    return res, secs


def run_study(cfg: StudyConfig, out_dir: str, devices=None, progress=None, log=print) -> list[dict]:
    """Run (or resume) every cell; returns one row per cell (factors + metrics + seconds).

    ``progress(done_grasps, total_grasps, label)`` is called after every chunk.  Cells whose
    result file exists under ``out_dir/cells`` are loaded, not recomputed, and ``log(line)`` says so.

    Under ``jax.distributed`` (several processes, one call each, the same ``cfg`` and ``out_dir``):
    the grasp axis spans every process's devices, process 0 decides which cells are resumed (for
    all), and only process 0 writes files; ``out_dir`` must be a folder every process sees.
    """
    import jax

    from ..io import save_npz

    all_cells = cells(cfg)
    # the hand is loaded (and checked) before anything is written: a bad [hand] leaves no folder
    runner = Runner(cfg, devices) if cfg.source in ("hand", "rolling", "physics") else None
    for note in runner.notes if runner is not None and _is_main() else ():
        log(f"  note: {note}")
    os.makedirs(os.path.join(out_dir, "cells"), exist_ok=True)
    rows = []
    total = len(all_cells) * cfg.grasps
    for ci, cell in enumerate(all_cells):
        h = cfg.hash_of(cell)
        path = os.path.join(out_dir, "cells", f"{h}.npz")
        label = f"cell {ci + 1}/{len(all_cells)}"
        res = _load_cell(path, cfg.grasps, cfg.source) if os.path.isfile(path) else None
        if not _agree(res is not None):  # process 0 decides for all (multi-process studies)
            if res is None and os.path.isfile(path) and _is_main():
                log(f"  {label}: {os.path.relpath(path, out_dir)} is unreadable or incomplete; recomputing the cell")
            res = None
        elif res is None:
            raise ValueError(
                f"OUT: {path} is not readable in process {jax.process_index()}: a multi-process study needs an "
                f"--out folder that every process sees"
            )
        if res is not None:
            res, secs = res
            resumed = True
        else:
            if runner is None:
                runner = Runner(cfg, devices)
            t0 = time.time()
            res = runner.run_cell(
                cell,
                on_chunk=None
                if progress is None
                else (lambda d, b, ci=ci, label=label: progress(ci * cfg.grasps + d, total, label)),
            )
            secs = time.time() - t0
            if _is_main():
                save_npz(
                    path,
                    dict(res, seconds=np.asarray(secs), cell=np.asarray(json.dumps(cell, default=str))),
                    name="OUT",
                )
            resumed = False
        if resumed and _is_main():
            log(f"  {label}: loaded from {os.path.relpath(path, out_dir)} (resumed)")
            if progress is not None:
                progress((ci + 1) * cfg.grasps, total, label + " (resumed)")
        row = {
            "cell": h,
            **{k: cell[k] for k in cfg.factors},
            "grasps": cfg.grasps,
            **summarize(res, cfg.success_mm),
            "seconds": secs,
        }
        rows.append(row)
        if _is_main():
            write_csv(rows, os.path.join(out_dir, "results.csv"), cfg)
    return rows
