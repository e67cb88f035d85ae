import os

# Pin each test process to one core before XLA starts its thread pools: on our 2-core CPUs,
# large vmapped XLA computations have stalled forever at 0 % CPU with the default threading,
# and single-core pinning avoided every stall seen (DEVELOPMENT.md, "Known hazards").  Under
# pytest-xdist each worker takes its own core, so the two cores are still both used.
from contactjax.runtime import pin_to_one_core

_worker = os.environ.get("PYTEST_XDIST_WORKER", "gw0")
pin_to_one_core(int(_worker[2:]) if _worker.startswith("gw") else 0)

import jax  # noqa: E402

# exactness tests run in float64; float32 tests ask for it explicitly
jax.config.update("jax_enable_x64", True)

# CI runs studies at a small size; CONTACTJAX_TEST_SCALE=4 runs them 4x larger
SCALE = float(os.environ.get("CONTACTJAX_TEST_SCALE", "1"))


def batch(n):
    return max(1, int(n * SCALE))
