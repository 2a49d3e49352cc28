"""The shooting reference solver against independent results (analytical and cross-implementation).

Every test cites where its reference numbers come from. Lengths in m, forces in N.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
from scipy.integrate import simpson

import ctcr_est as ce


def _shoot(robot: ce.Robot, q: Any, loads: Any = None, **kw: Any) -> ce.Shape:
    """The shooting reference solver (``solve_shape``'s default method may be another)."""
    return ce.solve_shape(robot, q, loads, method="shooting", **kw)


def _wrap(x: np.ndarray | float) -> np.ndarray:
    """Angles wrapped to (-pi, pi]."""
    return np.pi - np.mod(np.pi - np.asarray(x, dtype=float), 2.0 * np.pi)


def _rz(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


# ---------------------------------------------------------------------------------------------
# 1. Large-deflection cantilever (elastica) under a perpendicular dead tip load.
#    Bisshopp & Drucker, "Large deflection of cantilever beams", Q. Appl. Math. 3 (1945) 272-275;
#    Mattiasson, "Numerical results from large deflection beam and frame problems analysed by
#    means of elliptic integrals", Int. J. Numer. Meth. Eng. 17 (1981) 145-153, Table 1.
#    (PL^2/EI, vertical tip deflection / L, horizontal shortening / L)
# ---------------------------------------------------------------------------------------------
ELASTICA_TABLE = [
    (1.0, 0.30172, 0.05643),
    (2.0, 0.49346, 0.16064),
    (5.0, 0.71379, 0.38763),
    (10.0, 0.81061, 0.55500),
]


@pytest.mark.parametrize(("load", "v_ref", "h_ref"), ELASTICA_TABLE)
def test_elastica_tip_load(rod: ce.Robot, load: float, v_ref: float, h_ref: float) -> None:
    """Tip deflection of a straight rod under a dead perpendicular tip force.

    The tables print 5 digits, so each value carries up to 5e-6 L of rounding: the comparison
    accepts rel. error 1e-4 OR abs. error 5e-6 L, whichever is larger.
    """
    L = rod.tubes[0].L
    EI = rod.bending_stiffness[0]
    P = load * EI / L**2
    shape = _shoot(rod, rod.default_configuration(), None, tip_force=(P, 0.0, 0.0))
    assert shape.info.converged
    tip = shape.tip
    vertical = tip[0] / L
    shortening = (L - tip[2]) / L
    assert vertical == pytest.approx(v_ref, rel=1e-4, abs=5e-6)
    assert shortening == pytest.approx(h_ref, rel=1e-4, abs=5e-6)
    assert abs(tip[1]) < 1e-12 * L  # the load keeps the rod in the x-z plane


# ---------------------------------------------------------------------------------------------
# 2. Uniformly loaded cantilever, small deflection: tip deflection w L^4 / (8 EI)
#    (Euler-Bernoulli beam theory, e.g. Timoshenko & Gere, "Mechanics of Materials", table of
#    cantilever deflections). The uniform density is one very wide Gaussian.
# ---------------------------------------------------------------------------------------------
def _uniform_load(w: float, L: float) -> ce.GaussianLoads:
    # c = 1e-4 1/m^2, mu = L/2: exp(-c (L/2)^2) >= 1 - 2.5e-5 over [0, L] for L = 1 m
    return ce.GaussianLoads(ax=[w], ay=[0.0], mu=[0.5 * L], c=[1e-4])


@pytest.mark.parametrize("load", [0.01, 0.1])
def test_uniform_load_small_deflection(rod: ce.Robot, load: float) -> None:
    L = rod.tubes[0].L
    EI = rod.bending_stiffness[0]
    w = load * EI / L**3
    shape = _shoot(rod, rod.default_configuration(), _uniform_load(w, L))
    linear = w * L**4 / (8.0 * EI)
    assert shape.tip[0] == pytest.approx(linear, rel=5e-3)


def test_uniform_follower_load_large_deflection_sign(rod: ce.Robot) -> None:
    """At w L^3 / EI = 2 the follower load stays normal to the deflected rod: its lateral
    component shrinks as the rod turns, so the tip deflects less than the linear formula."""
    L = rod.tubes[0].L
    EI = rod.bending_stiffness[0]
    w = 2.0 * EI / L**3
    shape = _shoot(rod, rod.default_configuration(), _uniform_load(w, L))
    linear = w * L**4 / (8.0 * EI)
    assert 0.9 * linear < shape.tip[0] < linear


# ---------------------------------------------------------------------------------------------
# 3. Global static equilibrium (Newton-Euler balance of the whole rod, free body from s = 0):
#    n(0) = int f ds + F_tip,  m(0) = int p x f ds + p(S) x F_tip + M_tip.
# ---------------------------------------------------------------------------------------------
def _integrals(
    robot: ce.Robot, q: ce.Configuration, shape: ce.Shape, loads: ce.GaussianLoads
) -> tuple[np.ndarray, np.ndarray]:
    """Composite Simpson per segment (f is only C^1 across segment boundaries)."""
    f = shape.distributed_force(loads)
    pf = np.cross(shape.p, f)
    force = np.zeros(3)
    moment = np.zeros(3)
    for seg in robot.segments(q):
        sel = (shape.s >= seg.s0 - 1e-12) & (shape.s <= seg.s1 + 1e-12)
        force += simpson(f[sel], x=shape.s[sel], axis=0)
        moment += simpson(pf[sel], x=shape.s[sel], axis=0)
    return force, moment


EQUILIBRIUM_CASES = {
    "paper_1load": (
        "paper_2tube",
        (0.0, 0.5),
        (0.0, 0.0),
        dict(ax=[0.6], ay=[-0.2], mu=[0.12], c=[1000.0]),
        (0.0, 0.0, 0.0),
        (0.0, 0.0, 0.0),
    ),
    "paper_2loads_tip_retracted": (
        "paper_2tube",
        (1.0, -2.0),
        (-0.03, -0.01),
        dict(ax=[0.6, -0.3], ay=[-0.2, 0.5], mu=[0.05, 0.12], c=[1000.0, 500.0]),
        (0.01, -0.02, 0.005),
        (5e-4, 0.0, -3e-4),
    ),
    "paper_3loads_rotated": (
        "paper_2tube",
        (2.5, 4.0),
        (-0.06, -0.02),
        dict(ax=[0.6, -0.3, 0.9], ay=[-0.2, 0.5, 0.1], mu=[0.03, 0.07, 0.1], c=[1e3, 2e3, 800.0]),
        (0.0, 0.02, 0.0),
        (0.0, 0.0, 1e-3),
    ),
    "nitinol_3tube": (
        "nitinol_3tube",
        (0.0, 1.0, 2.5),
        (-0.3, -0.2, -0.1),
        dict(ax=[0.5], ay=[0.3], mu=[0.1], c=[1000.0]),
        (0.05, 0.0, 0.02),
        (0.0, 1e-3, 0.0),
    ),
}


@pytest.mark.parametrize("case", list(EQUILIBRIUM_CASES))
def test_global_equilibrium(case: str) -> None:
    """To 1e-8 of the total force / moment. The solver stops at a scaled boundary residual
    below ``tol`` (in units of sum(EI)/S^2 and sum(EI)/S, which exceed the load here), so this
    check asks for ``tol=1e-11``; the default is covered by the next test."""
    name, alpha, beta, load_kw, tip_force, tip_moment = EQUILIBRIUM_CASES[case]
    robot = ce.load_robot(name)
    q = ce.Configuration(alpha=alpha, beta=beta)
    loads = ce.GaussianLoads(**load_kw)
    shape = _shoot(
        robot, q, loads, tip_force=tip_force, tip_moment=tip_moment, n_points=4001, tol=1e-11
    )
    force, moment = _integrals(robot, q, shape, loads)
    F_tip, M_tip = np.asarray(tip_force), np.asarray(tip_moment)
    total_force = force + F_tip
    total_moment = moment + np.cross(shape.p[-1], F_tip) + M_tip
    err_n = np.linalg.norm(shape.n[0] - total_force) / np.linalg.norm(total_force)
    err_m = np.linalg.norm(shape.m[0] - total_moment) / np.linalg.norm(total_moment)
    assert err_n < 1e-8
    assert err_m < 1e-8


@pytest.mark.parametrize("case", ["paper_2loads_tip_retracted", "nitinol_3tube"])
def test_equilibrium_default_tolerance(case: str) -> None:
    """With default options: the internal balance n(0) - n(S) = int f holds to integration
    accuracy, and the tip conditions n(S) = F_tip, m(S) = M_tip to the documented tolerance
    ``tol`` (1e-9) in the solver's force and moment scales sum(EI)/S^2 and sum(EI)/S."""
    name, alpha, beta, load_kw, tip_force, tip_moment = EQUILIBRIUM_CASES[case]
    robot = ce.load_robot(name)
    q = ce.Configuration(alpha=alpha, beta=beta)
    loads = ce.GaussianLoads(**load_kw)
    shape = _shoot(robot, q, loads, tip_force=tip_force, tip_moment=tip_moment, n_points=2001)
    force, moment = _integrals(robot, q, shape, loads)
    balance_n = shape.n[0] - force - shape.n[-1]
    balance_m = shape.m[0] - moment - np.cross(shape.p[-1], shape.n[-1]) - shape.m[-1]
    assert np.linalg.norm(balance_n) < 1e-10 * np.linalg.norm(force)
    assert np.linalg.norm(balance_m) < 1e-10 * np.linalg.norm(moment)
    K, S = robot.bending_stiffness.sum(), shape.length
    assert np.max(np.abs(shape.n[-1] - tip_force)) < 1e-9 * K / S**2
    assert np.max(np.abs(shape.m[-1] - tip_moment)) < 1e-9 * K / S


# ---------------------------------------------------------------------------------------------
# 4. Three-tube Nitinol robot: cross-implementation table of issue #2 (tip positions of
#    independent Rucker-Jones-Webster implementations), within 5 um.
# ---------------------------------------------------------------------------------------------
NITINOL_TABLE = {
    "aligned": ((0.0, 0.0, 0.0), None, (0.0, -0.0335823, 0.1554559)),
    "rotated": ((0.0, math.pi / 2, math.pi), None, (0.0084158, 0.0128340, 0.1610398)),
    "tip_force": ((0.0, 0.0, 0.0), (0.1, 0.0, 0.0), (0.0036706, -0.0335496, 0.1554051)),
}


@pytest.mark.parametrize("case", list(NITINOL_TABLE))
def test_nitinol_3tube_table(nitinol_3tube: ce.Robot, case: str) -> None:
    alpha, tip_force, ref = NITINOL_TABLE[case]
    q = ce.Configuration(alpha=alpha, beta=(-0.3, -0.2, -0.1))
    shape = _shoot(nitinol_3tube, q, None, tip_force=tip_force)
    assert np.max(np.abs(shape.tip - np.asarray(ref))) < 5e-6


def test_nitinol_3tube_file_matches_table(nitinol_3tube: ce.Robot) -> None:
    shipped = ce.load_robot("nitinol_3tube")
    assert shipped.n_tubes == 3
    for a, b in zip(shipped.tubes, nitinol_3tube.tubes):
        for key, value in b.to_dict().items():
            assert getattr(a, key) == pytest.approx(value, rel=1e-12, abs=1e-15), key


# ---------------------------------------------------------------------------------------------
# 5. Torsional snapping of two fully overlapped curved tubes, zero transmission length.
#    The relative twist psi obeys psi'' = (1 + nu) k1 k2 sin(psi) when J = 2I, psi'(L) = 0;
#    the solution is unique and continuous in the base rotation for
#    lambda = (1 + nu) k1 k2 L^2 < pi^2 / 4 and bifurcates above (Dupont, Lock, Itkowitz & Butler,
#    "Design and control of concentric-tube robots", IEEE T-RO 26(2) 2010; Gilbert, Rucker &
#    Webster, "Concentric tube robots: the state of the art and future directions", ISRR 2013 /
#    Springer 2016).  Linearising about psi = pi gives the largest slope of the tip twist over
#    the base twist below the limit: d psi(L) / d psi(0) = 1 / cos(sqrt(lambda)).
# ---------------------------------------------------------------------------------------------
def _snap_pair(make_pair: Callable[..., ce.Robot], fraction: float) -> tuple[ce.Robot, float]:
    L, nu = 0.1, 0.3
    lam = fraction * math.pi**2 / 4.0
    kappa = math.sqrt(lam / ((1.0 + nu) * L**2))
    return make_pair(kappa, kappa, length=L, nu=nu), lam


def _tip_twist(robot: ce.Robot, rel: np.ndarray) -> np.ndarray:
    out = []
    for a in rel:
        q = ce.Configuration(alpha=(0.0, float(a)), beta=(0.0, 0.0))
        out.append(_shoot(robot, q, None, n_points=11).theta[-1, 1])
    return np.asarray(out)


def _max_secant_slope(rel: np.ndarray, tip: np.ndarray) -> float:
    jumps = np.abs(_wrap(np.diff(tip)))
    return float(np.max(jumps / np.diff(rel)))


def test_snapping_below_limit_is_continuous(overlapped_pair: Callable[..., ce.Robot]) -> None:
    robot, lam = _snap_pair(overlapped_pair, 0.9)
    slope_max = 1.0 / math.cos(math.sqrt(lam))  # 12.4 at 0.9 pi^2/4
    # coarse over [0, 2 pi), refined on both sides of pi where the slope peaks
    rel = np.unique(
        np.r_[
            np.linspace(0.0, 2 * np.pi, 5),
            np.pi + np.array([-0.2, -0.05, -0.01, 0.01, 0.05, 0.2]),
        ]
    )
    tip = _tip_twist(robot, rel)
    # mean value theorem: no secant between neighbours may be steeper than the peak slope
    assert _max_secant_slope(rel, tip) <= 1.001 * slope_max
    # and the peak is really approached next to pi (the check above is not vacuous)
    assert _max_secant_slope(rel, tip) >= 0.9 * slope_max


def test_snapping_above_limit_jumps(overlapped_pair: Callable[..., ce.Robot]) -> None:
    robot, lam = _snap_pair(overlapped_pair, 1.15)
    eps = 0.01
    tip = _tip_twist(robot, np.array([np.pi - eps, np.pi + eps]))
    jump = abs(float(_wrap(tip[1] - tip[0])))
    # two mirror branches: psi(L) = +-(pi - delta) with delta of order 1 rad, a jump far above
    # what any continuous branch with the sub-critical slope could give over 2 eps
    assert jump > 1.0
    assert jump > 5 * (2 * eps) * (1.0 / math.cos(math.sqrt(0.9 * math.pi**2 / 4)))
    assert tip[0] == pytest.approx(-tip[1], abs=1e-8)  # mirror symmetry of the branches


@pytest.mark.slow
@pytest.mark.parametrize(("fraction", "continuous"), [(0.9, True), (0.97, True), (1.15, False)])
def test_snapping_fine_sweep(
    overlapped_pair: Callable[..., ce.Robot], fraction: float, continuous: bool
) -> None:
    robot, lam = _snap_pair(overlapped_pair, fraction)
    rel = np.linspace(0.0, 2 * np.pi, 73)[:-1] + np.pi / 72  # never exactly pi
    tip = _tip_twist(robot, rel)
    if continuous:
        assert _max_secant_slope(rel, tip) <= 1.001 / math.cos(math.sqrt(lam))
    else:
        jumps = np.abs(_wrap(np.diff(tip)))
        k = int(np.argmax(jumps))
        assert rel[k] < np.pi < rel[k + 1]  # the jump straddles pi
        assert jumps[k] > 1.0
        assert jumps[k] > 5 * np.max(np.delete(jumps, k))  # each branch itself is continuous


# ---------------------------------------------------------------------------------------------
# 6. Equilibrium curvature of two overlapped curved tubes without torsion (Webster, Romano &
#    Cowan, "Mechanics of precurved-tube continuum robots", IEEE T-RO 25(1) 2009, eq. for the
#    bending-only model): |u_xy| = |k1 kappa1 e^{i a1} + k2 kappa2 e^{i a2}| / (k1 + k2).
# ---------------------------------------------------------------------------------------------
def _bending_only_curvature(robot: ce.Robot, d_alpha: float) -> float:
    k1, k2 = robot.bending_stiffness
    c1, c2 = robot.kappa
    num = (k1 * c1) ** 2 + (k2 * c2) ** 2 + 2 * k1 * k2 * c1 * c2 * math.cos(d_alpha)
    return math.sqrt(num) / (k1 + k2)


@pytest.mark.parametrize("d_alpha", [0.0, math.pi])
def test_planar_curvature(overlapped_pair: Callable[..., ce.Robot], d_alpha: float) -> None:
    robot = overlapped_pair(15.0, 8.0)
    shape = _shoot(robot, ce.Configuration(alpha=(0.3, 0.3 + d_alpha), beta=(0.0, 0.0)))
    curvature = np.hypot(shape.u[:, 0], shape.u[:, 1])
    np.testing.assert_allclose(curvature, _bending_only_curvature(robot, d_alpha), rtol=1e-9)
    # no torsion: u_z vanishes up to the solver tolerance (1e-9 on the moment in units
    # sum(EI)/S), i.e. 1e-9 sum(EI) / (GJ_1 S) in 1/m
    K, S = robot.bending_stiffness.sum(), shape.length
    np.testing.assert_allclose(
        shape.u[:, 2], 0.0, atol=10 * 1e-9 * K / (robot.torsional_stiffness.min() * S)
    )


@pytest.mark.parametrize("d_alpha", [0.7, 2.0, -2.8])
def test_torsionally_rigid_curvature(
    overlapped_pair: Callable[..., ce.Robot], d_alpha: float
) -> None:
    """G = 1e4 E: the residual twist is O(EI/GJ) = 5e-5, so the bending-only formula holds to
    5e-5 (measured ~5e-6); with the real G it misses by several percent (checked below)."""
    rigid = overlapped_pair(15.0, 8.0, G_factor=1e4)
    q = ce.Configuration(alpha=(0.3, 0.3 + d_alpha), beta=(0.0, 0.0))
    curvature = np.hypot(*_shoot(rigid, q).u[:, :2].T)
    expected = _bending_only_curvature(rigid, d_alpha)
    np.testing.assert_allclose(curvature, expected, rtol=5e-5)
    soft = overlapped_pair(15.0, 8.0)
    soft_curvature = np.hypot(*_shoot(soft, q).u[:, :2].T)
    assert np.max(np.abs(soft_curvature / expected - 1.0)) > 1e-2


# ---------------------------------------------------------------------------------------------
# 7. Rotational symmetry about the base z axis: turning every alpha by gamma turns the whole
#    solution by Rz(gamma) (the body-frame load turns with it; the world tip force must be turned).
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("loaded", [False, True])
def test_common_rotation_rotates_shape(paper_2tube: ce.Robot, loaded: bool) -> None:
    gamma = 1.1
    alpha, beta = np.array([0.4, 2.0]), (-0.02, -0.01)
    loads = ce.GaussianLoads(ax=[0.5], ay=[-0.3], mu=[0.1], c=[1000.0]) if loaded else None
    tip_force = np.array([0.01, -0.005, 0.002]) if loaded else np.zeros(3)
    base = _shoot(paper_2tube, ce.Configuration(alpha=alpha, beta=beta), loads, tip_force=tip_force)
    Rz = _rz(gamma)
    turned = _shoot(
        paper_2tube,
        ce.Configuration(alpha=alpha + gamma, beta=beta),
        loads,
        tip_force=Rz @ tip_force,
    )
    np.testing.assert_allclose(turned.s, base.s, rtol=0, atol=1e-15)
    np.testing.assert_allclose(turned.p, base.p @ Rz.T, rtol=0, atol=1e-10)
    np.testing.assert_allclose(turned.R, np.einsum("ij,njk->nik", Rz, base.R), atol=1e-9)
    np.testing.assert_allclose(turned.theta, base.theta, atol=1e-8)
