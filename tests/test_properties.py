"""Property tests (hypothesis): the shooting solver never returns NaN; packing round trips."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import ctcr_est as ce

PAPER = ce.load_robot("paper_2tube")  # built once: fixtures do not mix with @given
L1, L2 = (float(x) for x in PAPER.lengths)

# deterministic, and no example database written into the working directory
FAST = settings(max_examples=200, deadline=None, derandomize=True, database=None)
SOLVES = settings(
    max_examples=25,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow],
)

fractions = st.floats(0.0, 1.0, allow_nan=False)
angles = st.floats(0.0, 2 * math.pi, allow_nan=False, exclude_max=True)
amplitudes = st.floats(-1.0, 1.0, allow_nan=False)


@st.composite
def paper_configurations(draw: st.DrawFn) -> ce.Configuration:
    """Nested configurations of the paper robot with tube 1 retracted by up to half its length."""
    beta1 = -draw(fractions) * 0.5 * L1
    beta2_max = min(0.0, beta1 + L1 - L2)  # tube 1 must still end beyond tube 2
    beta2 = beta1 + draw(fractions) * (beta2_max - beta1)
    return ce.Configuration(alpha=(draw(angles), draw(angles)), beta=(beta1, beta2))


@st.composite
def loads_on(draw: st.DrawFn, S: float, max_n: int = 3) -> ce.GaussianLoads:
    """0..max_n Gaussians, |a| <= 1 N/m, mu in (0.1 S, 0.9 S), c = 1000 1/m^2."""
    n = draw(st.integers(0, max_n))
    ax = [draw(amplitudes) for _ in range(n)]
    ay = [draw(amplitudes) for _ in range(n)]
    mu = [
        S * (0.1 + 0.8 * draw(st.floats(0.0, 1.0, exclude_min=True, exclude_max=True)))
        for _ in range(n)
    ]
    return ce.GaussianLoads(ax=ax, ay=ay, mu=mu, c=[1000.0] * n)


@st.composite
def loaded_problems(draw: st.DrawFn) -> tuple[ce.Configuration, ce.GaussianLoads]:
    q = draw(paper_configurations())
    return q, draw(loads_on(PAPER.length(q)))


@SOLVES
@given(loaded_problems())
def test_shooting_converges_or_raises(problem: tuple[ce.Configuration, ce.GaussianLoads]) -> None:
    q, loads = problem
    tol = 1e-9  # ShootingOptions.tol default
    try:
        shape = ce.solve_shape(PAPER, q, loads, method="shooting", n_points=51)
    except ce.SolverError as err:
        # loads of at most 1 N/m: only a relative rotation near pi (the snap-through region of
        # the paper robot) may fail; elsewhere a failure is a bug
        assert abs(q.relative_rotations()[1]) > 2.5, f"failed away from snap-through: {err}"
        assert isinstance(err.status, str) and err.status
        assert err.iterations >= 0
        return
    for name in ("s", "p", "R", "n", "m", "u", "uz", "theta"):
        value = getattr(shape, name)
        assert np.all(np.isfinite(value)), name
    assert shape.info.converged
    assert math.isfinite(shape.info.residual) and shape.info.residual <= tol
    assert shape.length == PAPER.length(q)
    assert np.all(np.diff(shape.s) > 0)
    np.testing.assert_array_equal(shape.p[0], 0.0)
    eye = np.einsum("nji,njk->nik", shape.R, shape.R)
    np.testing.assert_allclose(eye, np.broadcast_to(np.eye(3), eye.shape), atol=1e-9)
    assert np.all(np.isfinite(shape.distributed_force(loads)))


@FAST
@given(paper_configurations())
def test_configuration_round_trip_and_wrap(q: ce.Configuration) -> None:
    PAPER.check_configuration(q)  # every drawn configuration is valid
    assert ce.Configuration.from_vector(q.as_vector()) == q
    rel = q.relative_rotations()
    assert rel[0] == 0.0
    assert np.all(rel > -math.pi) and np.all(rel <= math.pi)
    diff = np.asarray(q.alpha) - q.alpha[0] - rel
    np.testing.assert_allclose(np.round(diff / (2 * math.pi)) * 2 * math.pi, diff, atol=1e-9)


@FAST
@given(loads_on(0.185, max_n=5), st.booleans())
def test_load_vector_round_trip(loads: ce.GaussianLoads, with_c: bool) -> None:
    vec = loads.to_vector(include_c=with_c)
    assert vec.shape == ((4 if with_c else 3) * loads.n,)
    back = ce.GaussianLoads.from_vector(vec, loads.n, c=None if with_c else 1000.0)
    assert back == loads
    s = np.linspace(0.0, 0.185, 50)
    out = loads.sorted()
    assert list(out.mu) == sorted(loads.mu)
    np.testing.assert_allclose(out.profile(s), loads.profile(s), rtol=1e-12, atol=1e-15)
