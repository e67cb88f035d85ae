"""The paper's section-5 reproduction (contactjax.reproduce, `contactjax demo`): convergence from
the paper's 33 deg start, tracking through rolling, the learned curvature, the table and figures 7-9."""

import os

import numpy as np
import pytest

from contactjax import reproduce

pytestmark = pytest.mark.xdist_group("observer")  # shares the session's demo run (conftest)


def test_reproduction_converges_and_tracks_rolling(demo, tmp_path):
    """The paper's scenario, noise-free: from finger 2's latitude 16 deg off (33 deg), every
    parameter of every finger ends within 1 deg (the issue's target; the paper: 5-7 and ~20 deg)
    while the contacts roll over 10-30 deg of latitude on the tips."""
    sim, err = demo["paper"]["sim"], demo["paper"]["err"]
    lat = np.degrees(sim["true_u"][:, :, 1])
    assert np.all(lat.max(0) - lat.min(0) > 5.0)  # the contacts really move: tracking is tested
    assert abs(err[0, 1, 1] - (33.0 - lat[0, 1])) < 1e-6  # the offset start
    assert np.max(np.abs(err[-1])) < 1.0
    assert np.max(np.abs(err[-400:])) < 1.0  # ... and stays there through the last 10 s of rolling
    assert np.max(demo["paper"]["point_err"][-400:]) < 2e-4  # m
    # the object's curvature (a 30 mm sphere: 33.3 1/m) was never given; it is learned
    kappa = demo["paper"]["est"].curvature[-1]
    assert np.all(np.abs(kappa - 1 / 0.03) < 6.0)
    # the whole-log smoother started at the observer's trajectory (full tier: the session's demo
    # runs it at CONTACTJAX_TEST_SCALE >= 2): on the exact log every sample's contact within
    # 0.01 mm (the smoother issue's target), also in the first 7.5 s where the observer is still
    # converging (about 1 mm off)
    if "smooth" in demo:
        sm = demo["smooth"]["point_err"]  # (levels, T, n)
        assert sm.shape[0] == len(reproduce.NOISE_LEVELS)
        assert np.max(sm[0]) < 1e-5, np.max(sm[0])  # m
        assert np.max(demo["paper"]["point_err"][:300]) > 100 * np.max(sm[0][:300])
        assert np.all(np.isfinite(sm))
    # the table and the figures are produced
    text = reproduce.table(demo)
    assert "latitude error at 30 s" in text and "typical" in text
    assert ("smoother @30s" in text) == ("smooth" in demo)
    paths = reproduce.figures(demo, str(tmp_path))
    assert [os.path.basename(p) for p in paths] == ["fig7_landscape.png", "fig8_latitude.png", "fig9_error.png"]
    assert all(os.path.getsize(p) > 10_000 for p in paths)
    # fig. 7: a single sample's L nearly vanishes next to the truth (exact data; the grid point
    # nearest to it, in the column through the true longitude) and is 10^4 times larger elsewhere
    ls = demo["landscape"]
    for j in range(4):
        col = ls["L"][j][:, ls["lon"].shape[1] // 2]
        near = np.argmin(np.abs(ls["lat"] - ls["truth"][j, 1]))
        assert col[near - 1 : near + 2].min() < 1e-4 * ls["L"][j].max()
