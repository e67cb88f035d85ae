import os

# Tests compile far more than they compute: XLA's LLVM backend at -O0 about halves identify's
# compile time and leaves HLO optimization (and so the numerics) as they are (benchmarks/RESULTS.md,
# "Test suite").  Set before jax is imported, so the CLI subprocesses inherit it.
os.environ.setdefault("JAX_DISABLE_MOST_OPTIMIZATIONS", "1")


def _fast_codegen_flag():
    """XLA's CPU codegen without the (newer, MLIR) fusion emitters: identify compiles in well
    under half the time at -O0 (benchmarks/RESULTS.md, "Test suite"); and in one LLVM module, not
    split for parallel codegen threads that a process pinned to one core cannot use (RESULTS.md, "Test
    suite tiers", 2026-12-25).  XLA aborts a process on a flag it
    does not know, so a throw-away interpreter tries them first (once: the xdist workers and the
    CLI subprocesses inherit the environment, and the marker)."""
    if os.environ.get("CONTACTJAX_TEST_FLAGS_CHECKED"):
        return
    import subprocess
    import sys

    flag = "--xla_cpu_use_fusion_emitters=false --xla_cpu_parallel_codegen_split_count=1"
    env = dict(os.environ, XLA_FLAGS=(os.environ.get("XLA_FLAGS", "") + " " + flag).strip(), JAX_PLATFORMS="cpu")
    probe = subprocess.run(
        [sys.executable, "-c", "import jax; jax.numpy.zeros(1).block_until_ready()"],
        env=env,
        capture_output=True,
        timeout=120,
    )
    if probe.returncode == 0:
        os.environ["XLA_FLAGS"] = env["XLA_FLAGS"]
    os.environ["CONTACTJAX_TEST_FLAGS_CHECKED"] = "1"


_fast_codegen_flag()

import jax  # noqa: E402
import pytest  # noqa: E402

from contactjax.runtime import pin_to_one_core  # noqa: E402

# exactness tests run in float64; float32 tests ask for it explicitly
jax.config.update("jax_enable_x64", True)

# CI runs studies at a small size; CONTACTJAX_TEST_SCALE=4 runs them 4x larger
SCALE = float(os.environ.get("CONTACTJAX_TEST_SCALE", "1"))


def batch(n):
    return max(1, int(n * SCALE))


def full_tier(why: str):
    """Mark a test (or one parameter) for the full tier only: ``CONTACTJAX_TEST_SCALE >= 2``.

    CI runs the fast tier (every unit, each end-to-end path once at its smallest size); a variant
    whose path another CI test already covers, or a Monte-Carlo oracle too large for CI, goes
    here with ``why`` naming the CI test that keeps the path covered.  Run the full tier before
    an issue is called resolved (DEVELOPMENT.md, "Testing")."""
    return pytest.mark.skipif(SCALE < 2, reason=f"full tier (CONTACTJAX_TEST_SCALE >= 2): {why}")


def dense_block_tridiagonal(D, C):
    """The dense (T N, T N) matrix of the block-tridiagonal H with diagonal blocks D (T, N, N) and
    upper blocks C (T-1, N, N) (contactjax.block_tridiagonal's layout): the tests' oracle."""
    import numpy as np

    T, N = D.shape[:2]
    H = np.zeros((T * N, T * N))
    for k in range(T):
        H[k * N : (k + 1) * N, k * N : (k + 1) * N] = D[k]
        if k < T - 1:
            H[k * N : (k + 1) * N, (k + 1) * N : (k + 2) * N] = C[k]
            H[(k + 1) * N : (k + 2) * N, k * N : (k + 1) * N] = C[k].T
    return H


def compiled_programs(*stages):
    r"""{name: [compilations, XLA s]} of the programs the given :class:`contactjax.timings.Stage`\ s
    compiled, less the host's eager glue: the lumped "small" ones and those named after a single
    jax.lax / jax.numpy operation (an eager op on a loaded machine can pass the report's 0.1 s line,
    which made "compiles nothing" checks flaky).  The library's own programs keep their names."""
    import jax.numpy as jnp

    eager = set(dir(jax.lax)) | set(dir(jnp))
    out = {}
    for st in stages:
        for k, v in st.programs.items():
            if k.startswith("small") or (k.startswith("jit(") and k[4:-1] in eager):
                continue
            out[k] = v
    return out


def _compilation_cache(config):
    """One XLA compilation cache per test session, shared by the xdist workers: a program that
    two tests (or workers) compile is compiled once.  The controller makes the folder (a fresh
    one, so CI timings stay honest) and the workers inherit it through the environment."""
    import tempfile

    from contactjax.runtime import enable_compilation_cache

    if getattr(config, "workerinput", None) is None and "CONTACTJAX_CACHE" not in os.environ:
        os.environ["CONTACTJAX_CACHE"] = tempfile.mkdtemp(prefix="contactjax-xla-")
    enable_compilation_cache(os.environ["CONTACTJAX_CACHE"])


def pytest_configure(config):
    """Pin each test process to one core before XLA starts its thread pools (at the first
    computation, after this hook): on our 2-core CPUs large vmapped XLA computations have
    stalled forever at 0 % CPU with the default threading, and single-core pinning avoided every
    stall seen (DEVELOPMENT.md, "Known hazards").  Each pytest-xdist worker takes its own core,
    so `pytest -n 2` still uses both."""
    workerinput = getattr(config, "workerinput", None)
    if workerinput is not None:
        wid = workerinput["workerid"]
        pin_to_one_core(int(wid[2:]) if wid[2:].isdigit() else 0)
    elif not getattr(config.option, "numprocesses", None):
        pin_to_one_core(0)  # a plain (non-xdist) run
    # else: the xdist controller runs no tests; pinning it would pin the workers it spawns
    _compilation_cache(config)


@pytest.fixture(scope="session")
def demo():
    """The paper's section-5 run (simulator + batched observer, one noise seed): shared by the
    tests marked ``xdist_group("observer")`` (test_reproduce, test_observer, the track CLI test),
    which one worker runs, so it is computed and compiled once.  The whole-log smoother's rows
    (started at the observer's trajectory, 1 201 samples: its own compilation) only in the full
    tier: CI runs the smoother's body from its candidates' starts (test_smoother's no-guess recovery)
    and in fixed_lag's windows."""
    from contactjax import reproduce

    return reproduce.run(noise_seeds=1, smoother=SCALE >= 2)


def _compile_log():
    """``CONTACTJAX_COMPILE_LOG=DIR``: every test process appends one JSON line per trace,
    lowering and XLA compilation (program name, seconds, the test that caused it) to
    DIR/<pid>.jsonl, for ``python scripts/compile_report.py DIR``: which programs the suite
    compiles, how often and for how long (the suite compiles far more than it computes)."""
    folder = os.environ.get("CONTACTJAX_COMPILE_LOG")
    if not folder:
        return
    import json

    from jax import monitoring

    os.makedirs(folder, exist_ok=True)
    out = open(os.path.join(folder, f"{os.getpid()}.jsonl"), "a", buffering=1)
    stages = {
        "/jax/core/compile/jaxpr_trace_duration": "trace",
        "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower",
        "/jax/core/compile/backend_compile_duration": "xla",
    }

    def on_duration(event, secs, fun_name=None, **_):
        stage = stages.get(event)
        if stage is not None:
            test = os.environ.get("PYTEST_CURRENT_TEST", "").rsplit(" ", 1)[0]
            out.write(json.dumps(dict(test=test, stage=stage, fun=fun_name, s=round(secs, 4))) + "\n")

    def on_event(event, **_):
        if event == "/jax/compilation_cache/cache_hits":
            test = os.environ.get("PYTEST_CURRENT_TEST", "").rsplit(" ", 1)[0]
            out.write(json.dumps(dict(test=test, stage="cache_hit", fun=None, s=0.0)) + "\n")

    monitoring.register_event_duration_secs_listener(on_duration)
    monitoring.register_event_listener(on_event)


_compile_log()


#: test files by their fast-tier seconds (CI, 2026-12-25), largest first: xdist hands out tests
#: in collection order, so the long ones start first and the short ones fill the workers' ends
#: (collected alphabetically, the studies ran last and left one worker idle)
_LONGEST_FIRST = (
    "test_study_physics.py",
    "test_study_rolling.py",
    "test_smoother.py",
    "test_cli.py",
    "test_identify.py",
    "test_batch.py",
    "test_fused.py",
    "test_honest.py",
    "test_study.py",
    "test_design.py",
    "test_observer.py",
    "test_physics.py",
)


def pytest_collection_modifyitems(config, items):
    """Longest test files first (:data:`_LONGEST_FIRST`), each file's tests in their own order."""
    rank = {name: i for i, name in enumerate(_LONGEST_FIRST)}
    items.sort(key=lambda it: rank.get(os.path.basename(str(it.fspath)), len(rank)))
