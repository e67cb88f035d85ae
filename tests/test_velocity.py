"""Joint velocities from joint positions (contactjax.velocity): exactness on polynomials with
irregular timestamps, quaternion joints against MuJoCo C's own integration, the stated noise gain,
and bad arguments."""

import mujoco
import numpy as np
import pytest

from contactjax import velocity

XML = """<mujoco><worldbody><body><freejoint/><geom size=".1"/>
<body pos=".2 0 0"><joint type="ball"/><geom size=".1"/>
<body pos=".2 0 0"><joint type="hinge"/><geom size=".1"/>
<body pos=".2 0 0"><joint type="slide"/><geom size=".1"/></body></body></body></body></worldbody></mujoco>"""


def layout(m):
    return tuple((int(m.jnt_type[j]), int(m.jnt_qposadr[j]), int(m.jnt_dofadr[j])) for j in range(m.njnt))


def irregular_time(T, seed, dt=0.025, jitter=0.4):
    rng = np.random.default_rng(seed)
    return np.cumsum(dt * (1 + jitter * rng.uniform(-1, 1, T)))


@pytest.mark.parametrize("degree", [1, 2, 3])
def test_exact_on_polynomials_with_irregular_time(degree):
    """A polynomial of the fit's degree is differentiated exactly at every sample, the ends included."""
    t = irregular_time(200, degree)
    rng = np.random.default_rng(10 + degree)
    c = rng.normal(size=(degree + 1, 2))
    q = sum(c[k] * (t[:, None] - 2.0) ** k for k in range(degree + 1))
    v = sum(k * c[k] * (t[:, None] - 2.0) ** (k - 1) for k in range(1, degree + 1))
    lay = ((3, 0, 0), (2, 1, 1))  # a hinge and a slide
    np.testing.assert_allclose(velocity.differentiate(q, t, lay, window=7, degree=degree), v, atol=1e-9)


def test_quaternion_joints_against_mujoco_integration():
    """Free (world linear, local angular velocity), ball (local angular velocity), hinge and slide
    joints: a log integrated by MuJoCo C (mj_integratePos, fine substeps) at irregular times, then
    differentiated: the velocities MuJoCo integrated come back."""
    m = mujoco.MjModel.from_xml_string(XML)
    rng = np.random.default_rng(0)
    t = irregular_time(300, 1, dt=0.02)
    f = rng.uniform(0.5, 2.0, size=m.nv)
    ph = rng.uniform(0, 2 * np.pi, size=m.nv)

    def qvel(s):
        return 0.8 * np.sin(f * s + ph)

    q = m.qpos0.copy()
    Q, V = [q.copy()], [qvel(t[0])]
    for a, b in zip(t[:-1], t[1:]):
        h = (b - a) / 100
        for j in range(100):
            mujoco.mj_integratePos(m, q, qvel(a + (j + 0.5) * h), h)
        Q.append(q.copy())
        V.append(qvel(b))
    Q, V = np.asarray(Q), np.asarray(V)
    Q[::7, 3:7] *= -1  # the same rotations with the other quaternion sign: must not matter
    est = velocity.differentiate(Q, t, layout(m))
    assert est.shape == V.shape
    err = np.abs(est - V)[5:-5]
    assert err.max() < 2e-4, err.max(0)


def test_noise_gain_matches_monte_carlo():
    t = irregular_time(120, 3)
    sigma = 5e-5
    rng = np.random.default_rng(4)
    lay = ((3, 0, 0),)
    samples = np.stack([velocity.differentiate(sigma * rng.normal(size=(120, 1)), t, lay)[:, 0] for _ in range(2000)])
    gain = velocity.noise_gain(t)
    np.testing.assert_allclose(samples.std(0) / sigma, gain, rtol=0.08)
    uniform = velocity.noise_gain(np.arange(100) * 0.025)
    assert abs(uniform[50] - 13.53) < 0.01  # the figure the module docstring states


@pytest.mark.parametrize(
    "kw,match",
    [
        (dict(time=np.r_[0.0, 0.1, 0.1, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9]), "times: must increase strictly"),
        (dict(time=np.arange(5) * 0.1), "times: expected shape"),
        (dict(window=20), "fewer than the differentiation window"),
        (dict(window=4, degree=4), "degree: expected an integer in 1 .. window - 1"),
        (dict(window=1), "window: expected an integer >= 2"),
        (dict(time=np.r_[np.nan, np.arange(1, 10) * 0.1]), "times: non-finite"),
    ],
)
def test_bad_arguments(kw, match):
    args = dict(time=np.arange(10) * 0.1, window=5, degree=3)
    args.update(kw)
    with pytest.raises(ValueError, match=match):
        velocity.differentiate(np.zeros((10, 1)), args["time"], ((3, 0, 0),), args["window"], args["degree"])
