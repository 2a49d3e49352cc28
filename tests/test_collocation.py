"""The CasADi collocation forward model against the shooting reference, and its API."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

import ctcr_est as ce
from solvers.collocation import (
    CollocationOptions,
    CollocationSolution,
    build_equations,
    get_model,
    solve_collocation,
)
from solvers.shooting import solve_shooting

MARKER_TOL = 1e-6  # m: the goal for the default mesh
ROBOT_SEEDS = [("paper_2tube", s) for s in range(4)] + [("nitinol_3tube", s) for s in range(4)]


def random_case(
    robot: ce.Robot, rng: np.random.Generator, alpha_max: float = np.pi / 2, retract: float = 0.5
) -> tuple[ce.Configuration, ce.GaussianLoads, np.ndarray]:
    """A valid nested configuration (betas up to ``retract`` of each tube), 0-3 Gaussian loads
    with |a| <= 1 N/m, mu in (0.1 S, 0.9 S), c = 1000, and (70 %) a tip force up to 0.05 N."""
    m = robot.n_tubes
    L = robot.lengths
    alpha = rng.uniform(0.0, alpha_max, m)
    beta = np.zeros(m)
    beta[m - 1] = -rng.uniform(0.0, retract) * L[m - 1]
    for i in range(m - 2, -1, -1):
        lo = max(beta[i + 1] + L[i + 1] - L[i], -retract * L[i])
        hi = beta[i + 1]
        beta[i] = rng.uniform(lo, hi) if hi > lo else hi
    q = ce.Configuration(alpha=tuple(alpha), beta=tuple(beta))
    S = robot.length(q)
    n = int(rng.integers(0, 4))
    mag = rng.uniform(0.0, 1.0, n)
    ang = rng.uniform(0.0, 2 * np.pi, n)
    loads = ce.GaussianLoads(
        ax=tuple(mag * np.cos(ang)),
        ay=tuple(mag * np.sin(ang)),
        mu=tuple(rng.uniform(0.1 * S, 0.9 * S, n)),
        c=(1000.0,) * n,
    )
    d = rng.normal(size=3)
    tip = d / np.linalg.norm(d) * rng.uniform(0.0, 0.05) if rng.random() < 0.7 else np.zeros(3)
    return q, loads, tip


def marker_error(robot: ce.Robot, q, loads, tip) -> tuple[float, float]:
    """Max marker-position difference (m) vs shooting: (Shape.position, model.positions)."""
    S = robot.length(q)
    s_markers = np.linspace(0.0, S, 13)[1:]
    ref = solve_shooting(robot, q, loads, tip, np.zeros(3)).position(s_markers)
    shape = ce.solve_shape(robot, q, loads, method="collocation", tip_force=tip)
    model = get_model(robot, q, loads.n)
    sol = model.solve(q, loads, tip)
    e_shape = float(np.abs(shape.position(s_markers) - ref).max())
    e_poly = float(np.abs(model.positions(sol, s_markers) - ref).max())
    return e_shape, e_poly


@pytest.mark.parametrize(("name", "seed"), ROBOT_SEEDS)
def test_markers_match_shooting(name: str, seed: int) -> None:
    robot = ce.load_robot(name)
    q, loads, tip = random_case(robot, np.random.default_rng(100 + seed))
    e_shape, e_poly = marker_error(robot, q, loads, tip)
    assert e_poly <= MARKER_TOL, f"collocation polynomial markers off by {e_poly * 1e6:.3f} um"
    assert e_shape <= MARKER_TOL, f"Shape.position markers off by {e_shape * 1e6:.3f} um"


@pytest.mark.slow
@pytest.mark.parametrize("name", ["paper_2tube", "nitinol_3tube"])
def test_markers_match_shooting_many(name: str) -> None:
    robot = ce.load_robot(name)
    rng = np.random.default_rng(2024)
    errors = [max(marker_error(robot, *random_case(robot, rng))) for _ in range(50)]
    assert max(errors) <= MARKER_TOL, f"max marker error {max(errors) * 1e6:.3f} um"


def test_paper_example_and_rotation_report() -> None:
    robot = ce.load_robot("paper_2tube")
    q = ce.Configuration(alpha=(0.0, 0.5), beta=(0.0, 0.0))
    loads = ce.GaussianLoads(ax=[0.6], ay=[-0.2], mu=[0.12], c=[1000.0])
    shape = ce.solve_shape(robot, q, loads)  # collocation is the default
    ref = ce.solve_shape(robot, q, loads, method="shooting")
    assert shape.info.method == "collocation"
    assert shape.info.converged and shape.info.residual < 1e-9
    n = shape.s.size
    assert shape.p.shape == (n, 3) and shape.R.shape == (n, 3, 3)
    assert shape.uz.shape == (n, 2) and shape.theta.shape == (n, 2)
    assert np.all(np.diff(shape.s) > 0) and shape.s[0] == 0.0
    assert shape.length == pytest.approx(robot.length(q), abs=1e-15)
    assert np.abs(shape.tip - ref.tip).max() < MARKER_TOL
    # internal loads match too (N, N m): base force balances the distributed load
    assert np.abs(shape.n[0] - ref.n[0]).max() < 1e-6
    assert np.abs(shape.m[0] - ref.m[0]).max() < 1e-7
    extra = shape.info.extra
    assert extra["orthonormality_defect"] < 1e-12
    assert 0.0 <= extra["quat_norm_defect"] < 1e-5
    for key in ("status", "mesh"):
        assert key in extra
    assert shape.info.unknowns is not None and shape.info.model_key is not None  # warm start


def test_model_cache_reuses_built_function() -> None:
    robot = ce.load_robot("paper_2tube")
    q1 = ce.Configuration(alpha=(0.1, 0.7), beta=(-0.010, -0.005))
    q2 = ce.Configuration(alpha=(0.4, 1.2), beta=(-0.012, -0.004))
    assert robot.topology(q1) == robot.topology(q2)
    m1 = get_model(robot, q1, 2)
    m2 = get_model(robot, q2, 2)
    assert m1 is m2 and m1._rf is m2._rf
    assert get_model(robot, robot.topology(q1), 2) is m1
    assert get_model(robot, q1, 1) is not m1
    assert get_model(robot, q1, 2, tip_load=False) is not m1
    other = get_model(robot, q1, 2, CollocationOptions(max_rotation_step=0.3))
    assert other._rf is m1._rf  # solving options do not rebuild


def test_warm_start_and_raw_positions() -> None:
    robot = ce.load_robot("paper_2tube")
    q = ce.Configuration(alpha=(0.2, 1.0), beta=(-0.02, -0.01))
    loads = ce.GaussianLoads(ax=[0.5, -0.3], ay=[0.2, 0.4], mu=[0.05, 0.12], c=[1000.0, 1000.0])
    model = get_model(robot, q, 2)
    sol = model.solve(q, loads, [0.0, 0.02, 0.0])
    assert isinstance(sol, CollocationSolution) and sol.status == "direct"
    again = model.solve(q, loads, [0.0, 0.02, 0.0], warm=sol)
    assert again.status == "warm"
    np.testing.assert_allclose(again.w, sol.w, atol=1e-8)
    # a nearby load from the raw vector, and from a shooting Shape
    near = loads.scaled(1.1)
    warm_w = model.solve(q, near, [0.0, 0.02, 0.0], warm=sol.w)
    ref = solve_shooting(robot, q, near, np.array([0.0, 0.02, 0.0]))
    warm_shape = model.solve(q, near, [0.0, 0.02, 0.0], warm=ref)
    assert warm_w.status == "warm" and warm_shape.status == "warm"
    np.testing.assert_allclose(warm_w.w, warm_shape.w, atol=1e-7)
    # positions: base at 0, the polynomial reproduces the points, Shape agrees
    shape = model.to_shape(sol)
    np.testing.assert_allclose(model.positions(sol, [0.0]), np.zeros((1, 3)), atol=1e-15)
    np.testing.assert_allclose(model.positions(sol, sol.s_points), shape.p, atol=1e-12)
    np.testing.assert_allclose(model.point_positions(sol), shape.p, atol=1e-15)
    with pytest.raises(ce.ConfigurationError, match="s_query"):
        model.positions(sol, [shape.length + 1e-3])
    # solve_shape takes warm= as well
    shape2 = ce.solve_shape(robot, q, loads, tip_force=[0.0, 0.02, 0.0], warm=shape)
    assert shape2.info.extra["status"] == "warm"


def test_equations_builder_layout() -> None:
    robot = ce.load_robot("nitinol_3tube")
    q = ce.Configuration(alpha=(0.0, 1.0, 2.0), beta=(-0.10, -0.06, -0.03))
    loads = ce.GaussianLoads(ax=[0.3], ay=[-0.2], mu=[0.2], c=[1000.0])
    model = get_model(robot, q, 1)
    sol = model.solve(q, loads)
    counts = tuple(int(c) for c in model.layout.seg_intervals)
    assert max(counts) > 2  # the 0.2 m first segment gets more than `intervals`
    eqs = build_equations(robot, robot.topology(q), 1, seg_intervals=counts)

    g = ca.Function("g", [eqs.w, eqs.params], [eqs.g])
    states = ca.Function("x", [eqs.w, eqs.params], [eqs.states])
    assert eqs.g.shape == (eqs.layout.nw, 1) and eqs.layout.nw == sol.w.size
    assert float(ca.norm_inf(g(sol.w, sol.params))) < 1e-9
    X = np.asarray(states(sol.w, sol.params))
    assert X.shape == (eqs.layout.nx, eqs.layout.n_points)
    Ls = eqs.scales["length"]
    np.testing.assert_allclose(X[0:3].T * Ls, model.point_positions(sol), atol=1e-14)
    idx = eqs.layout.state_index
    assert np.all(idx[:, 0:3] == -1) and np.all(idx[0] == -1)
    np.testing.assert_array_equal(X[3:, 1:], sol.w[idx[1:, 3:]].T)
    A = model.interpolation_matrix(np.linspace(0, robot.length(q), 13)[1:], sol.params)
    assert A.shape == (12, eqs.layout.n_points)
    np.testing.assert_allclose(A.sum(axis=1), 1.0, atol=1e-12)


def test_near_pi_rotation_with_retraction_matches_shooting() -> None:
    robot = ce.load_robot("paper_2tube")
    q = ce.Configuration(alpha=(0.0, 3.0), beta=(-0.03, -0.02))
    loads = ce.GaussianLoads(ax=[0.4], ay=[0.1], mu=[0.08], c=[1000.0])
    ref = solve_shooting(robot, q, loads)
    shape = solve_collocation(robot, q, loads, options=CollocationOptions(continuation="always"))
    assert shape.info.extra["status"] == "continuation"
    assert shape.info.continuation_steps >= 2
    assert np.abs(shape.tip - ref.tip).max() < MARKER_TOL


def test_failure_raises_solver_error() -> None:
    robot = ce.load_robot("paper_2tube")
    q = ce.Configuration(alpha=(0.0, 1.0), beta=(0.0, 0.0))
    loads = ce.GaussianLoads(ax=[1.0], ay=[0.5], mu=[0.1], c=[1000.0])
    opts = CollocationOptions(continuation="never", max_iter=1, linear_solver="qr")
    with pytest.raises(ce.SolverError) as info:
        solve_collocation(robot, q, loads, options=opts)
    err = info.value
    assert err.status == "not_converged" and err.iterations >= 1 and err.residual > opts.tol


def test_bad_input_is_rejected() -> None:
    robot = ce.load_robot("paper_2tube")
    q = ce.Configuration(alpha=(0.0, 0.5), beta=(0.0, 0.0))
    with pytest.raises(ce.ConfigurationError, match="degree"):
        CollocationOptions(degree=0)
    with pytest.raises(ce.ConfigurationError, match="scheme"):
        CollocationOptions(scheme="gauss")
    with pytest.raises(ce.ConfigurationError, match="unknown option"):
        ce.solve_shape(robot, q, method="collocation", intervalz=3)
    model = get_model(robot, q, 0)
    with pytest.raises(ce.LoadError, match="N = 0"):
        model.solve(q, ce.GaussianLoads(ax=[0.1], ay=[0.0], mu=[0.1], c=[1000.0]))
    retracted = ce.Configuration(alpha=(0.0, 0.5), beta=(-0.05, -0.04))
    assert robot.topology(retracted) != model.topology
    with pytest.raises(ce.ConfigurationError, match="topology"):
        model.solve(retracted)
    with pytest.raises(ce.ConfigurationError, match="warm"):
        model.solve(q, warm=np.zeros(3))
    with pytest.raises(ce.LoadError, match="mu"):
        ce.solve_shape(robot, q, ce.GaussianLoads(ax=[0.1], ay=[0.0], mu=[0.5], c=[1000.0]))


def test_legendre_scheme_agrees() -> None:
    robot = ce.load_robot("paper_2tube")
    q = ce.Configuration(alpha=(0.3, 1.1), beta=(-0.01, 0.0))
    loads = ce.GaussianLoads(ax=[0.7], ay=[0.3], mu=[0.1], c=[1000.0])
    s = np.linspace(0.0, robot.length(q), 13)[1:]
    ref = solve_shooting(robot, q, loads).position(s)
    opts = CollocationOptions(scheme="legendre", degree=3, intervals=2)
    model = get_model(robot, q, 1, opts)
    sol = model.solve(q, loads)
    assert np.abs(model.positions(sol, s) - ref).max() < MARKER_TOL


@pytest.mark.parametrize(("name", "seed"), ROBOT_SEEDS)
def test_inverse_mesh_markers_match_shooting(name: str, seed: int) -> None:
    """The inverse problem's coarser default mesh keeps the markers within 1 um too."""
    from solvers.inverse import inverse_mesh

    robot = ce.load_robot(name)
    q, loads, tip = random_case(robot, np.random.default_rng(300 + seed))
    s_markers = np.linspace(0.0, robot.length(q), 13)[1:]
    ref = solve_shooting(robot, q, loads, tip, np.zeros(3)).position(s_markers)
    model = get_model(robot, q, loads.n, inverse_mesh(), tip_load=True)
    sol = model.solve(q, loads, tip)
    err = float(np.abs(model.positions(sol, s_markers) - ref).max())
    assert err <= MARKER_TOL, f"inverse-mesh markers off by {err * 1e6:.3f} um"


@pytest.mark.parametrize("alpha", [(0.293, 6.2725), (5.964, 1.464), (1.008, 5.274)])
def test_a_solution_satisfies_the_equations_of_its_configuration_past_half_a_turn(alpha):
    """Tubes turned more than pi apart: the continuation turns in the relative rotation
    wrapped to (-pi, pi]; its solution must then satisfy q's own equations (the twist shifted by
    the whole turn), or a warm start from it (the hybrid's, from the DDCA mixture's solve) misses
    the base conditions by a full turn."""
    from solvers.inverse import inverse_mesh

    robot = ce.load_robot("paper_2tube")
    q = ce.Configuration.from_vector([*alpha, -0.0645, -0.0053])
    loads = ce.GaussianLoads((0.2,), (-0.3,), (0.5 * robot.length(q),), (1000.0,))
    model = get_model(robot, q, 1, inverse_mesh(), tip_load=True)
    sol = model.solve(q, loads)
    eqs = model.equations
    g = ca.Function("g", [eqs.w, eqs.params], [eqs.g])
    assert np.abs(np.asarray(g(sol.w, sol.params))).max() < 1e-8
    assert np.abs(np.asarray(g(sol.w, model.pack_params(q, loads)))).max() < 1e-8


@pytest.mark.parametrize("degree", [1, 3, 5])
def test_lagrange_weights_interpolate_polynomials(degree: int) -> None:
    """The Lagrange basis is 1 at its own node and 0 at the others, and reproduces every
    polynomial of the nodes' degree at any point (inside or outside the nodes' span)."""
    from solvers.collocation.basis import lagrange_weights

    rng = np.random.default_rng(degree)
    tau = np.sort(rng.uniform(0.0, 1.0, degree + 1))
    np.testing.assert_allclose(lagrange_weights(tau, tau), np.eye(degree + 1), atol=1e-12)
    x = np.linspace(-0.2, 1.2, 17)
    W = lagrange_weights(tau, x)
    assert W.shape == (17, degree + 1)
    coef = rng.normal(size=degree + 1)
    np.testing.assert_allclose(W @ np.polyval(coef, tau), np.polyval(coef, x), atol=1e-10)
    np.testing.assert_allclose(lagrange_weights(tau, 0.3), lagrange_weights(tau, [0.3]))
