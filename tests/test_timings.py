"""The stage breakdown (contactjax.timings, `--timings` on every verb): stages nest and add up,
the compilations JAX reports land in the stage that caused them, a persistent-cache hit is
counted, and nothing is recorded outside a record."""

import os

import jax
import jax.numpy as jnp
import numpy as np
from conftest import compiled_programs

from contactjax import timings


def test_stages_nest_count_compilations_and_cache_hits(tmp_path):
    f = jax.jit(lambda x: jnp.sin(x) @ jnp.cos(x).T)
    x = jnp.asarray(np.random.default_rng(0).normal(size=(7, 5)))
    with timings.stage("nothing is recorded"):
        f(x).block_until_ready()
    assert timings.active() is None
    with timings.record() as t:
        with timings.stage("outer"):
            with timings.stage("compile"):
                g = jax.jit(lambda x: jnp.tanh(x).sum(0) * 3.0)
                timings.ready(g(x))
            timings.ready(g(x))  # cached in memory: no compilation
    assert list(t.stages) == ["outer", "compile"]
    inner, outer = t.stages["compile"], t.stages["outer"]
    assert inner.trace > 0 and inner.xla > 0 and sum(v[0] for v in inner.programs.values()) >= 1
    assert outer.xla == 0 and outer.wall >= 0 and inner.wall > 0
    assert t.total >= inner.wall + outer.wall - 1e-9
    text = t.report()
    assert "compile" in text and "total (stages)" in text


# `--timings` on the CLI: test_cli's test_identify_model_std prints and checks the stages of its run


def test_a_second_hand_of_the_same_structure_compiles_nothing():
    """identify's program takes the tips' sizes and centres as traced arguments: a second hand of
    the same structure (other tip radii and centres) runs the compiled program of the first."""
    import contactjax as cj
    from contactjax.synth import random_grasp

    def tips_of(r, c):
        return [cj.Sphere(jnp.asarray(r), jnp.asarray(c)) for _ in range(3)]

    a, b = tips_of(0.012, [0.0, 0.0, 0.0]), tips_of(0.009, [0.001, -0.002, 0.0005])
    ga = random_grasp(jax.random.PRNGKey(5), a, 6)
    gb = random_grasp(jax.random.PRNGKey(6), b, 6)
    with timings.record() as t:
        with timings.stage("first hand"):
            sa = timings.ready(cj.identify(a, ga.poses, ga.twists, init=ga.true_u + 0.05))
        with timings.stage("second hand"):
            sb = timings.ready(cj.identify(b, gb.poses, gb.twists, init=gb.true_u + 0.05))
    first, second = t.stages["first hand"], t.stages["second hand"]
    assert any("identify" in k for k in first.programs), first.programs
    assert not any("identify" in k for k in second.programs), second.programs
    np.testing.assert_allclose(sa.point_local, ga.true_point_local, atol=1e-9)
    np.testing.assert_allclose(sb.point_local, gb.true_point_local, atol=1e-9)


def test_a_second_log_length_of_the_same_bucket_compiles_nothing():
    """track_log runs the log padded to its length's bucket (``runtime.length_bucket``): a log of
    another length in the same bucket runs the compiled programs of the first (kinematics, the
    observer), and the padding changes nothing: the shorter log's estimates equal the longer's over
    their common samples, bit for bit (the observer is causal).  identify_log's windows: test_cli's
    windowed identify."""
    from contactjax.hands import Hand
    from contactjax.logs import track_log
    from contactjax.runtime import length_bucket

    assets = os.path.join(os.path.dirname(__file__), "..", "assets")
    hand = Hand.from_mjcf(os.path.join(assets, "scenes", "dlr3_sphere.xml"), "f1_tip,f2_tip,f3_tip")
    with np.load(os.path.join(assets, "logs", "dlr3_sphere_probe.npz")) as z:
        q, v, u = z["qpos"], z["qvel"], z["true_u"]
    long_T, short_T = 16, 11
    assert length_bucket(long_T) == length_bucket(short_T)
    with timings.record() as first:
        a, _, _ = track_log(hand, q[:long_T], v[:long_T], init=u)
    with timings.record() as second:
        b, _, _ = track_log(hand, q[:short_T], v[:short_T], init=u)

    def programs(t, stages):
        return compiled_programs(*(t.stages[s] for s in stages))

    stages = ("kinematics", "track")
    assert all(programs(first, [s]) for s in stages), first.report()  # each compiled the first time
    assert not programs(second, stages), second.report()
    for x, y in zip(a, b):
        if x is not None:
            np.testing.assert_array_equal(np.asarray(x)[:short_T], np.asarray(y))
