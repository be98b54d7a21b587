"""The drift benchmark's factor scores (benchmarks/bench_tunnel_drift.py ``factor_bias``): the marginal along-track
slope and the conditional one (x given the true lateral offset and heading), on factors whose errors are known."""

import math
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

from bench_tunnel_drift import factor_bias  # noqa: E402
from fgslam.backend import EdgeKind  # noqa: E402


def _edges(gt, pairs, err_xyt, cov):
    out = []
    for (i, j), e in zip(pairs, err_xyt):
        truth = np.array([gt[j, 0] - gt[i, 0], 0.0, 0.0])  # straight poses along x, heading 0
        out.append(SimpleNamespace(kind=EdgeKind.BETWEEN, i=i, j=j, measured_xyt=truth + e, covariance=cov))
    return SimpleNamespace(backend=SimpleNamespace(edges=out))


@pytest.mark.parametrize("rho", [0.0, 0.8])
def test_conditional_slope_removes_the_heading_part(rho) -> None:
    """Every factor: x error +0.5 % of its baseline plus the x shift its heading error drags through the
    covariance (``Σ_xθ/Σ_θθ · e_θ``). The marginal slope sees both; the conditional one only the +0.5 %."""
    rng = np.random.default_rng(0)
    gt = np.column_stack([np.arange(60) * 0.25, np.zeros(60), np.zeros(60)])
    pairs = [(i, i + int(rng.integers(3, 9))) for i in range(0, 50)]
    sx, sy, st = 0.13, 0.02, 0.01
    cov = np.array([[sx**2, 0.0, rho * sx * st], [0.0, sy**2, 0.0], [rho * sx * st, 0.0, st**2]])
    lever = cov[0, 2] / cov[2, 2]
    errs = []
    for i, j in pairs:
        base = gt[j, 0] - gt[i, 0]
        th = float(rng.normal(-0.002, 0.001))  # a heading bias of −2 mrad
        errs.append(np.array([0.005 * base + lever * th, float(rng.normal(0, 0.01)), th]))
    f = factor_bias(_edges(gt, pairs, errs, cov), gt)
    assert f["n"] == len(pairs)
    assert f["conditional_slope_pct"] == pytest.approx(0.5, abs=1e-9)
    assert f["theta_mrad"] == pytest.approx(1e3 * np.mean([e[2] for e in errs]))
    marginal = 100 * sum(e[0] * (gt[j, 0] - gt[i, 0]) for e, (i, j) in zip(errs, pairs)) / sum(
        (gt[j, 0] - gt[i, 0]) ** 2 for i, j in pairs)
    assert f["slope_pct"] == pytest.approx(marginal)
    if rho == 0.0:
        assert f["slope_pct"] == pytest.approx(0.5)  # uncorrelated: the two agree
    else:
        assert f["slope_pct"] < 0.5 - 0.3  # the heading bias hides most of the along-track bias
        assert f["heading_part_m"] == pytest.approx(-lever * np.mean([e[2] for e in errs]))


def test_degenerate_factors_are_left_out() -> None:
    gt = np.column_stack([np.arange(10) * 0.25, np.zeros(10), np.zeros(10)])
    cov = np.diag([2.0**2, 0.02**2, 0.01**2])  # σ_x 2 m: flagged degenerate along the track
    f = factor_bias(_edges(gt, [(0, 5)], [np.array([0.1, 0, 0])], cov), gt)
    assert f["n"] == 0 and math.isnan(f["conditional_slope_pct"])
