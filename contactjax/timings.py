"""Where a run's time goes: a stage breakdown with the programs that compiled (issue 43).

contactjax's computations take milliseconds to seconds; a first run waits mostly for JAX to trace
and XLA to compile.  :func:`record` collects, per named stage (:func:`stage`), the wall time and
what JAX reported in it through :mod:`jax.monitoring`: tracing, lowering and XLA compilation
seconds, the programs compiled (by name) and the persistent-cache hits and misses.  Stages are
marked in the library (``logs.identify_log``: kinematics, identify, the model report) and the CLI
(loading the model and the log, writing); outside :func:`record` a stage costs nothing.

    from contactjax import timings
    with timings.record() as t:
        res = contactjax.logs.identify_log(hand, qpos, qvel)
    print(t.report())

The CLI prints the same table with ``--timings`` on every verb.  A stage's wall time includes its
compilation; work JAX dispatches asynchronously is counted where it is waited for (the stages in
the library end where their results are converted to NumPy).
"""

from __future__ import annotations

import contextlib
import os
import time
from dataclasses import dataclass, field

__all__ = ["Stage", "Timings", "record", "stage", "staged", "ready", "active", "process_age"]

_EVENTS = {
    "/jax/core/compile/jaxpr_trace_duration": "trace",
    "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower",
    "/jax/core/compile/backend_compile_duration": "xla",
}


@dataclass
class Stage:
    """One stage: ``wall`` seconds; ``trace``, ``lower``, ``xla`` seconds of JAX's compilation in
    it; ``programs`` {name: [compilations, XLA seconds]} of the programs XLA compiled (those over
    0.1 s by name, the rest counted as "small"); ``cache_hits`` / ``cache_misses`` of the
    persistent compilation cache."""

    name: str
    wall: float = 0.0
    trace: float = 0.0
    lower: float = 0.0
    xla: float = 0.0
    programs: dict = field(default_factory=dict)
    cache_hits: int = 0
    cache_misses: int = 0


class Timings:
    """The stages of one :func:`record` (in the order they began; a stage entered twice adds up)."""

    def __init__(self):
        self.stages: dict[str, Stage] = {}
        self._open: list[Stage] = []
        self._t0 = time.perf_counter()
        self.total = None

    def _current(self) -> Stage:
        if self._open:
            return self._open[-1]
        return self.stages.setdefault("(outside any stage)", Stage("(outside any stage)"))

    def _duration(self, event, secs, fun_name=None):
        kind = _EVENTS.get(event)
        if kind is None:
            return
        st = self._current()
        setattr(st, kind, getattr(st, kind) + secs)
        if kind == "xla":
            name = fun_name or "?"
            name = name if secs >= 0.1 else "small programs (< 0.1 s each)"
            p = st.programs.setdefault(name, [0, 0.0])
            p[0] += 1
            p[1] += secs

    def _event(self, event):
        if event == "/jax/compilation_cache/cache_hits":
            self._current().cache_hits += 1
        elif event == "/jax/compilation_cache/cache_misses":
            self._current().cache_misses += 1

    def report(self, top: int = 3) -> str:
        """A table: per stage wall, trace, lower and XLA seconds, persistent-cache hits / misses, and
        its ``top`` longest-compiling programs."""
        head = f"{'stage':<28}{'wall s':>8}{'trace s':>9}{'lower s':>9}{'XLA s':>8}{'cache hit/miss':>16}"
        rows = [head + "  programs compiled"]
        tot = Stage("total")
        for st in self.stages.values():
            progs = sorted(st.programs.items(), key=lambda kv: -kv[1][1])
            named = ", ".join(f"{k} {v[1]:.1f} s" + (f" x{v[0]}" if v[0] > 1 else "") for k, v in progs[:top])
            more = len(progs) - top
            named += f" (+{more} more)" if more > 0 else ""
            rows.append(
                f"{st.name:<28}{st.wall:8.2f}{st.trace:9.2f}{st.lower:9.2f}{st.xla:8.2f}"
                f"{f'{st.cache_hits}/{st.cache_misses}':>16}  {named or '-'}"
            )
            for k in ("wall", "trace", "lower", "xla", "cache_hits", "cache_misses"):
                setattr(tot, k, getattr(tot, k) + getattr(st, k))
        total = self.total if self.total is not None else time.perf_counter() - self._t0
        rows.append(
            f"{'total (stages)':<28}{tot.wall:8.2f}{tot.trace:9.2f}{tot.lower:9.2f}{tot.xla:8.2f}"
            f"{f'{tot.cache_hits}/{tot.cache_misses}':>16}  wall of the whole run {total:.2f} s"
        )
        return "\n".join(rows)


_ACTIVE: list[Timings] = []
_LISTENING = False


def _listen():
    """Register the jax.monitoring listeners once per process; they report to the innermost
    active :func:`record` (and do nothing without one)."""
    global _LISTENING
    if _LISTENING:
        return
    from jax import monitoring

    def on_duration(event, secs, fun_name=None, **_):
        if _ACTIVE:
            _ACTIVE[-1]._duration(event, secs, fun_name)

    def on_event(event, **_):
        if _ACTIVE:
            _ACTIVE[-1]._event(event)

    monitoring.register_event_duration_secs_listener(on_duration)
    monitoring.register_event_listener(on_event)
    _LISTENING = True


def active() -> Timings | None:
    """The innermost :func:`record` in progress, or None."""
    return _ACTIVE[-1] if _ACTIVE else None


@contextlib.contextmanager
def record():
    """Collect the stages of the enclosed code (a :class:`Timings`; its ``report()`` is the table)."""
    _listen()
    t = Timings()
    _ACTIVE.append(t)
    try:
        yield t
    finally:
        t.total = time.perf_counter() - t._t0
        _ACTIVE.remove(t)


@contextlib.contextmanager
def stage(name: str):
    """Mark the enclosed code as the stage ``name`` of the active :func:`record` (nothing without
    one).  Nested stages count their time in the inner one only."""
    t = active()
    if t is None:
        yield
        return
    st = t.stages.setdefault(name, Stage(name))
    outer = t._open[-1] if t._open else None
    t._open.append(st)
    t0 = time.perf_counter()
    try:
        yield
    finally:
        dt = time.perf_counter() - t0
        st.wall += dt
        t._open.pop()
        if outer is not None:
            outer.wall -= dt  # the outer stage's own time only


def process_age() -> float | None:
    """Seconds since this process started (Linux: /proc), or None: the interpreter's start and the
    imports before the first stage."""
    try:
        with open("/proc/self/stat") as f:
            start_ticks = float(f.read().rsplit(")", 1)[1].split()[19])
        with open("/proc/uptime") as f:
            uptime = float(f.read().split()[0])
        return uptime - start_ticks / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return None


def ready(x):
    """``x``, waited for where a :func:`record` is active (so that a stage's wall time holds its
    own work, not the next stage's wait); unchanged and not waited for otherwise."""
    if _ACTIVE:
        import jax

        jax.block_until_ready(x)
    return x


def staged(name: str):
    """Decorator: every call of the function is the stage ``name`` (:func:`stage`)."""
    import functools

    def wrap(f):
        @functools.wraps(f)
        def inner(*args, **kwargs):
            with stage(name):
                return f(*args, **kwargs)

        return inner

    return wrap
