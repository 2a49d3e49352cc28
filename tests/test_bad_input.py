"""Bad input raises the right CtcrError subclass, and the message names the field and value."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

import ctcr_est as ce
from ctcr_est.forward import METHODS


def _shoot(robot: ce.Robot, q: Any, loads: Any = None, **kw: Any) -> ce.Shape:
    """The shooting reference solver (``solve_shape``'s default method may be another)."""
    return ce.solve_shape(robot, q, loads, method="shooting", **kw)


GOOD_TUBE: dict[str, Any] = dict(
    L_s=0.1, L_c=0.05, kappa=10.0, d_out=2e-3, d_in=1.6e-3, E=50e9, nu=0.3
)
NAN, INF = float("nan"), float("inf")


def _tube(**changes: Any) -> ce.Tube:
    return ce.Tube(**{**GOOD_TUBE, **changes})


# ------------------------------------------------------------------------------------ tubes


@pytest.mark.parametrize(
    ("changes", "pattern"),
    [
        (dict(d_in=2e-3), r"d_in.*0\.002.*d_out"),
        (dict(d_in=3e-3), r"d_in.*0\.003"),
        (dict(d_in=-1e-4), r"tube\.d_in.*-0\.0001"),
        (dict(L_s=-0.1), r"tube\.L_s.*-0\.1"),
        (dict(L_c=-0.01), r"tube\.L_c.*-0\.01"),
        (dict(L_s=0.0, L_c=0.0), r"L_s \+ L_c.*L_s=0\.0, L_c=0\.0"),
        (dict(d_out=0.0, d_in=0.0), r"tube\.d_out.*0\.0"),
        (dict(d_out=-1e-3, d_in=0.0), r"tube\.d_out.*-0\.001"),
        (dict(E=0.0), r"tube\.E.*0\.0"),
        (dict(E=-5.0), r"tube\.E.*-5\.0"),
        (dict(nu=0.5), r"tube\.nu.*0\.5"),
        (dict(nu=-1.0), r"tube\.nu.*-1\.0"),
        (dict(nu=0.7), r"tube\.nu.*0\.7"),
        (dict(nu=None, G=-1.0), r"tube\.G.*-1\.0"),
        (dict(nu=None, G=0.0), r"tube\.G.*0\.0"),
        (dict(G=20e9), r"exactly one of tube\.nu and tube\.G.*nu=0\.3.*G=2"),
        (dict(nu=None), r"exactly one of tube\.nu and tube\.G.*nu=None.*G=None"),
        (dict(E="stiff"), r"tube\.E.*stiff"),
        (dict(kappa=True), r"tube\.kappa.*True"),
    ],
)
def test_bad_tube(changes: dict[str, Any], pattern: str) -> None:
    with pytest.raises(ce.ConfigurationError, match=pattern):
        _tube(**changes)


@pytest.mark.parametrize("field", ["L_s", "L_c", "kappa", "d_out", "d_in", "E", "nu"])
@pytest.mark.parametrize("value", [NAN, INF, -INF])
def test_non_finite_tube_field(field: str, value: float) -> None:
    with pytest.raises(ce.ConfigurationError, match=rf"tube\.{field}\b.*{value!r}"):
        _tube(**{field: value})


@pytest.mark.parametrize("value", [NAN, INF])
def test_non_finite_shear_modulus(value: float) -> None:
    with pytest.raises(ce.ConfigurationError, match=rf"tube\.G\b.*{value!r}"):
        _tube(nu=None, G=value)


def test_bad_robot() -> None:
    inner = _tube(d_out=2e-3, d_in=1e-3)
    outer = _tube(d_out=3e-3, d_in=1.8e-3)  # bore smaller than the inner tube
    with pytest.raises(ce.ConfigurationError, match=r"nest.*d_out=0\.002.*d_in=0\.0018"):
        ce.Robot(tubes=(inner, outer))
    with pytest.raises(ce.ConfigurationError, match="robot.tubes"):
        ce.Robot(tubes=())
    with pytest.raises(ce.ConfigurationError, match=r"robot\.tubes\[0\]"):
        ce.Robot(tubes=(GOOD_TUBE,))  # type: ignore[arg-type]


def test_robot_toml_bad_value_names_file_and_tube(tmp_path: Any) -> None:
    path = tmp_path / "neg.toml"
    path.write_text(
        "[[tube]]\nL_s = 0.1\nL_c = 0.0\nkappa = 0.0\nd_out = 1e-3\nd_in = 0.0\nE = -1e9\n"
        "nu = 0.3\n"
    )
    with pytest.raises(ce.ConfigurationError, match=r"neg\.toml.*tube 1.*tube\.E.*-1000000000"):
        ce.load_robot(path)
    path.write_text("[[tube]]\nL_s = 0.1\n")
    with pytest.raises(ce.ConfigurationError, match=r"lacks key.*d_out"):
        ce.load_robot(path)


# ---------------------------------------------------------------------------- configurations


def test_beta_positive() -> None:
    with pytest.raises(ce.ConfigurationError, match=r"q\.beta\[1\].*0\.01"):
        ce.Configuration(alpha=(0.0, 0.0), beta=(0.0, 0.01))


@pytest.mark.parametrize(
    ("field", "alpha", "beta"),
    [
        ("alpha", (0.0, NAN), (0.0, 0.0)),
        ("alpha", (INF, 0.0), (0.0, 0.0)),
        ("beta", (0.0, 0.0), (-NAN, 0.0)),
        ("beta", (0.0, 0.0), (-INF, 0.0)),
    ],
)
def test_non_finite_configuration(field: str, alpha: Any, beta: Any) -> None:
    with pytest.raises(ce.ConfigurationError, match=rf"q\.{field}\[\d\].*(nan|inf)"):
        ce.Configuration(alpha=alpha, beta=beta)


def test_configuration_shape_errors() -> None:
    with pytest.raises(ce.ConfigurationError, match=r"q\.alpha has 2.*q\.beta has 3"):
        ce.Configuration(alpha=(0.0, 0.0), beta=(0.0, 0.0, 0.0))
    with pytest.raises(ce.ConfigurationError, match="2m entries.*got 3"):
        ce.Configuration.from_vector([0.0, 0.0, 0.0])
    with pytest.raises(ce.ConfigurationError, match=r"q\[2\].*nan"):
        ce.Configuration.from_vector([0.0, 0.0, NAN, 0.0])
    with pytest.raises(ce.ConfigurationError, match="q must be a sequence.*'abc'"):
        ce.Configuration.coerce("abc")


def test_non_nested_inner_starts_ahead(paper_2tube: ce.Robot) -> None:
    """Tube 1 must start behind tube 2: beta_1 <= beta_2."""
    q = ce.Configuration(alpha=(0.0, 0.0), beta=(-0.01, -0.02))
    with pytest.raises(ce.ConfigurationError, match=r"non-nested.*beta\[0\]=-0\.01.*beta\[1\]"):
        paper_2tube.check_configuration(q)
    with pytest.raises(ce.ConfigurationError, match="non-nested"):
        _shoot(paper_2tube, q)


def test_non_nested_inner_ends_first(paper_2tube: ce.Robot) -> None:
    """Tube 1 (0.185 m) retracted by 0.07 m ends before tube 2 (0.124 m): 0.115 < 0.124."""
    q = ce.Configuration(alpha=(0.0, 0.0), beta=(-0.07, 0.0))
    with pytest.raises(ce.ConfigurationError, match=r"non-nested.*tube 1 ends at 0\.11"):
        paper_2tube.check_configuration(q)
    with pytest.raises(ce.ConfigurationError, match="non-nested"):
        _shoot(paper_2tube, q)


def test_fully_retracted_tube(paper_2tube: ce.Robot) -> None:
    q = ce.Configuration(alpha=(0.0, 0.0), beta=(-0.2, -0.13))
    with pytest.raises(ce.ConfigurationError, match=r"beta\[0\]=-0\.2.*retracts tube 1"):
        _shoot(paper_2tube, q)


def test_wrong_number_of_tubes(paper_2tube: ce.Robot) -> None:
    q = ce.Configuration(alpha=(0.0, 0.0, 0.0), beta=(0.0, 0.0, 0.0))
    with pytest.raises(ce.ConfigurationError, match=r"q has 3 tubes.*'paper_2tube' has 2"):
        _shoot(paper_2tube, q)
    with pytest.raises(ce.ConfigurationError, match="q has 1 tubes"):
        _shoot(paper_2tube, [0.0, 0.0])


# ------------------------------------------------------------------------------------- loads


def test_mu_outside_support(paper_2tube: ce.Robot) -> None:
    q = ce.Configuration(alpha=(0.0, 0.0), beta=(-0.02, 0.0))  # S = 0.165 m
    for mu in (0.0, -0.01, 0.165, 0.2):
        loads = ce.GaussianLoads(ax=[0.5], ay=[0.0], mu=[mu], c=[1000.0])
        with pytest.raises(ce.LoadError, match=rf"loads\.mu\[0\]={mu!r}.*\(0, 0\.165"):
            _shoot(paper_2tube, q, loads)


@pytest.mark.parametrize("c", [0.0, -1000.0])
def test_non_positive_concentration(c: float) -> None:
    with pytest.raises(ce.LoadError, match=rf"loads\.c\[1\].*{c!r}"):
        ce.GaussianLoads(ax=[0.5, 0.1], ay=[0.0, 0.0], mu=[0.1, 0.05], c=[1000.0, c])


@pytest.mark.parametrize("field", ["ax", "ay", "mu", "c"])
def test_mismatched_load_lengths(field: str) -> None:
    kw = dict(ax=[0.5, 0.1], ay=[0.0, 0.0], mu=[0.1, 0.05], c=[1000.0, 1000.0])
    kw[field] = kw[field][:1] if field != "ax" else kw[field] + [0.2]
    with pytest.raises(ce.LoadError, match=r"loads\.\w+ has \d entries but loads\.ax has \d"):
        ce.GaussianLoads(**kw)


@pytest.mark.parametrize("field", ["ax", "ay", "mu", "c"])
@pytest.mark.parametrize("value", [NAN, INF])
def test_non_finite_loads(field: str, value: float) -> None:
    kw = dict(ax=[0.5, 0.1], ay=[0.0, 0.0], mu=[0.1, 0.05], c=[1000.0, 1000.0])
    kw[field] = [kw[field][0], value]
    with pytest.raises(ce.LoadError, match=rf"loads\.{field}\[1\].*{value!r}"):
        ce.GaussianLoads(**kw)


def test_load_vector_errors() -> None:
    with pytest.raises(ce.LoadError, match="3N or 4N = 6 or 8 entries, got 5"):
        ce.GaussianLoads.from_vector(np.zeros(5), 2)
    with pytest.raises(ce.LoadError, match="needs c"):
        ce.GaussianLoads.from_vector(np.zeros(6), 2)
    with pytest.raises(ce.LoadError, match=r"loads vector\[3\].*nan"):
        ce.GaussianLoads.from_vector([0.0, 0.0, 0.0, NAN], 1)
    with pytest.raises(ce.LoadError, match="unknown load key.*'sigma'"):
        ce.GaussianLoads.coerce({"ax": [1.0], "ay": [0.0], "mu": [0.1], "sigma": [0.02]})
    with pytest.raises(ce.LoadError, match="loads must be GaussianLoads.*str"):
        ce.GaussianLoads.coerce("heavy")


@pytest.mark.parametrize("name", ["tip_force", "tip_moment"])
@pytest.mark.parametrize("value", [NAN, INF, -INF])
def test_non_finite_tip_load(paper_2tube: ce.Robot, name: str, value: float) -> None:
    q = paper_2tube.default_configuration()
    with pytest.raises(ce.LoadError, match=rf"{name}\[2\].*{value!r}"):
        _shoot(paper_2tube, q, **{name: (0.0, 0.0, value)})


def test_tip_load_wrong_length(paper_2tube: ce.Robot) -> None:
    with pytest.raises(ce.LoadError, match="tip_force must have 3 entries, got 2"):
        _shoot(paper_2tube, paper_2tube.default_configuration(), tip_force=(0.1, 0.0))


# ----------------------------------------------------------------------------- solve options


@pytest.mark.parametrize("method", METHODS)
def test_unknown_option(paper_2tube: ce.Robot, method: str) -> None:
    q = paper_2tube.default_configuration()
    with pytest.raises(ce.ConfigurationError, match=r"unknown option.*'n_point'"):
        ce.solve_shape(paper_2tube, q, method=method, n_point=11)


def test_bad_option_values(paper_2tube: ce.Robot) -> None:
    q = paper_2tube.default_configuration()
    with pytest.raises(ce.ConfigurationError, match=r"method.*'newton'"):
        ce.solve_shape(paper_2tube, q, method="newton")
    with pytest.raises(ce.ConfigurationError, match=r"ShootingOptions\.tol.*-1\.0"):
        _shoot(paper_2tube, q, tol=-1.0)
    with pytest.raises(ce.ConfigurationError, match=r"ShootingOptions\.rtol.*nan"):
        _shoot(paper_2tube, q, rtol=NAN)
    with pytest.raises(ce.ConfigurationError, match=r"ShootingOptions\.max_newton.*>= 1.*0"):
        _shoot(paper_2tube, q, max_newton=0)
    with pytest.raises(ce.ConfigurationError, match=r"ShootingOptions\.n_points.*integer.*50\.5"):
        _shoot(paper_2tube, q, n_points=50.5)
    with pytest.raises(ce.ConfigurationError, match=r"ShootingOptions\.max_newton.*'many'"):
        _shoot(paper_2tube, q, max_newton="many")
    with pytest.raises(ce.ConfigurationError, match=r"ShootingOptions\.tol.*True"):
        _shoot(paper_2tube, q, tol=True)
    with pytest.raises(ce.ConfigurationError, match="robot must be a Robot"):
        _shoot("paper_2tube", q)  # type: ignore[arg-type]


def test_impossible_solve_raises_solver_error(rod: ce.Robot) -> None:
    """A tip load of P L^2 / EI = 100 cannot be reached with one Newton step per continuation
    step and at most three halvings of the step: a SolverError that carries the status, the
    iterations and the residual."""
    P = 100.0 * rod.bending_stiffness[0] / rod.tubes[0].L ** 2
    with pytest.raises(ce.SolverError, match="did not converge") as info:
        _shoot(
            rod,
            rod.default_configuration(),
            tip_force=(P, 0.0, 0.0),
            max_newton=1,
            min_step=0.2,
        )
    err = info.value
    assert isinstance(err, ce.CtcrError) and isinstance(err, ValueError)
    assert err.status == "continuation_stalled"
    assert err.iterations >= 1
    assert math.isfinite(err.residual) and err.residual > 1e-9


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("c", 0.0, r"loads\.c\[1\] must lie in \(0, "),
        ("c", -5.0, r"loads\.c\[1\] must lie in \(0, "),
        ("ax", 2e9, r"loads\.ax\[1\] = 2000000000\.0 N/m exceeds"),
        ("ay", -2e9, r"loads\.ay\[1\] = -2000000000\.0 N/m exceeds"),
        ("mu", NAN, r"loads\.mu\[1\]"),
        ("ax", INF, r"loads\.ax\[1\]"),
    ],
)
def test_tuples_of_floats_are_checked_too(field: str, value: float, message: str) -> None:
    """Tuples of floats (the library's own fast path) get the same named errors as lists."""
    kw: dict[str, tuple[float, ...]] = dict(ax=(0.5, 0.1), ay=(0.0, 0.0), mu=(0.1, 0.05),
                                            c=(1000.0, 1000.0))  # fmt: skip
    kw[field] = (kw[field][0], value)
    with pytest.raises(ce.LoadError, match=message):
        ce.GaussianLoads(**kw)


def test_tuples_of_floats_of_other_lengths() -> None:
    with pytest.raises(ce.LoadError, match=r"loads\.mu has 1 entries but loads\.ax has 2"):
        ce.GaussianLoads(ax=(0.5, 0.1), ay=(0.0, 0.0), mu=(0.1,), c=(1000.0, 1000.0))


def test_loads_are_stored_as_plain_floats() -> None:
    g = ce.GaussianLoads(tuple(np.array([0.5])), (np.float64(0.1),), (0.05,), (1000.0,))
    assert all(type(v) is float for f in (g.ax, g.ay, g.mu, g.c) for v in f)
    assert g == ce.GaussianLoads([0.5], [0.1], [0.05], [1000.0])
