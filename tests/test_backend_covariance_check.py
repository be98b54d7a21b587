"""The add_* methods' covariance check on Python floats (``fgslam.backend._clearly_valid_covariance``, issue 13
speed): whenever it accepts, it returns the very array ``fgslam.types.validate_covariance`` returns, and the check
the add_* methods run (``_covariance``) accepts and refuses exactly what ``validate_covariance`` does, also near
the edges (nearly singular, slightly asymmetric, zero or negative diagonal, NaN / inf, overflowing entries)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fgslam.backend import Backend, _clearly_valid_covariance, _covariance
from fgslam.errors import InputError
from fgslam.types import validate_covariance


def _reference(cov: np.ndarray, dim: int):
    try:
        return validate_covariance(cov, dim=dim)
    except InputError:
        return None


def _check(cov: np.ndarray) -> bool:
    dim = cov.shape[0]
    ref = _reference(cov, dim)
    fast = _clearly_valid_covariance(np.asarray(cov, dtype=float))
    if fast is not None:
        assert ref is not None and fast.tobytes() == ref.tobytes()
    if ref is None:
        with pytest.raises(InputError):
            _covariance(cov, dim, "c")
    else:
        assert _covariance(cov, dim, "c").tobytes() == ref.tobytes()
    return fast is not None


_KINDS = ("spd", "perturbed", "symmetric", "zero diagonal", "rank one", "not finite", "diagonal", "huge")


def _matrix(rng: np.random.Generator, dim: int, kind: str) -> np.ndarray:
    a = rng.normal(size=(dim, dim)) * 10.0 ** rng.uniform(-8, 3)
    if kind == "spd":
        return a @ a.T
    if kind == "perturbed":  # asymmetric around the 1e-9 relative tolerance
        return a @ a.T + 10.0 ** rng.uniform(-12, -6) * np.abs(a @ a.T).max() * rng.normal(size=(dim, dim))
    if kind == "symmetric":  # often indefinite
        return a + a.T
    if kind == "zero diagonal":
        c = a @ a.T
        c[rng.integers(dim), :] *= 0.0
        return c
    if kind == "rank one":  # nearly singular: pivots at the rounding level
        v = rng.normal(size=dim)
        return np.outer(v, v) + 10.0 ** rng.uniform(-20, -8) * np.eye(dim)
    if kind == "not finite":
        c = a @ a.T
        c[rng.integers(dim), rng.integers(dim)] = rng.choice([np.nan, np.inf, -np.inf])
        return c
    if kind == "huge":  # the finite-sum test overflows: falls back, validate_covariance decides
        return np.diag(np.full(dim, 1.7e308))
    return np.diag(10.0 ** rng.uniform(-12, 4, size=dim) * rng.choice([1.0, 1.0, -1.0, 0.0], size=dim))


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("kind", _KINDS)
def test_same_decision_and_array_as_validate_covariance(dim, kind):
    rng = np.random.default_rng(hash((dim, kind)) % 2**32)
    fast = sum(_check(_matrix(rng, dim, kind)) for _ in range(400))
    if kind in ("spd", "diagonal"):
        assert fast > 0  # the Python path is taken (else the test would not test it)


# any float, up to the float limit (validate_covariance refuses entries whose symmetrised sum overflows)
@settings(max_examples=300, deadline=None)
@given(st.lists(st.one_of(st.floats(allow_nan=False, allow_infinity=False), st.sampled_from([np.nan, np.inf, -np.inf, 0.0, 1e-300])),
                min_size=9, max_size=9))
def test_any_3x3_floats(values):
    _check(np.array(values).reshape(3, 3))


def test_add_between_records_the_symmetrised_covariance():
    b = Backend()
    b.add_pose(0, [0.0, 0.0, 0.0])
    b.add_pose(1, [1.0, 0.0, 0.0])
    cov = np.array([[1e-2, 1e-4, 0.0], [1e-4 * (1 + 1e-12), 2e-2, 0.0], [0.0, 0.0, 1e-3]])
    fid = b.add_between(0, 1, [1.0, 0.0, 0.0], cov)
    edge = next(e for e in b.edges if e.id == fid)
    assert edge.covariance.tobytes() == validate_covariance(cov).tobytes()
    with pytest.raises(InputError, match="not positive definite"):
        b.add_between(0, 1, [1.0, 0.0, 0.0], np.diag([1.0, -1.0, 1.0]))


@pytest.mark.parametrize("cov", [np.diag([0.0, 9e307, 0.0]), np.diag([1e308, 1e308, 1e308]),
                                 np.array([[1.0, 1e308, 0], [1e308, 1.0, 0], [0, 0, 1.0]])])
def test_entries_near_the_float_limit_are_one_line_errors(cov):
    with pytest.raises(InputError, match="covariance"):
        validate_covariance(cov)
