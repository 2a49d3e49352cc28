"""Domain types: tubes, robots and their files, configurations, loads, shapes."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import ctcr_est as ce


def _shoot(robot: ce.Robot, q: Any, loads: Any = None, **kw: Any) -> ce.Shape:
    """The shooting reference solver (``solve_shape``'s default method may be another)."""
    return ce.solve_shape(robot, q, loads, method="shooting", **kw)


# ------------------------------------------------------------------------------------ Tube


def test_tube_derived_quantities() -> None:
    tube = ce.Tube(L_s=0.1, L_c=0.05, kappa=10.0, d_out=2e-3, d_in=1.6e-3, E=50e9, nu=0.25)
    I = math.pi / 64 * ((2e-3) ** 4 - (1.6e-3) ** 4)
    assert tube.L == pytest.approx(0.15, rel=1e-15)
    assert tube.I == pytest.approx(I, rel=1e-14)
    assert tube.J == pytest.approx(2 * I, rel=1e-14)
    assert tube.shear_modulus == pytest.approx(50e9 / (2 * 1.25), rel=1e-15)
    assert tube.bending_stiffness == pytest.approx(50e9 * I, rel=1e-14)
    assert tube.torsional_stiffness == pytest.approx(20e9 * 2 * I, rel=1e-14)
    # solid rod: I = pi d^4 / 64
    rod = ce.Tube(L_s=1.0, L_c=0.0, kappa=0.0, d_out=0.01, d_in=0.0, E=200e9, G=80e9)
    assert rod.I == pytest.approx(math.pi * 1e-8 / 64, rel=1e-14)
    assert rod.shear_modulus == 80e9
    assert rod.nu is None
    assert rod.to_dict()["G"] == 80e9 and "nu" not in rod.to_dict()


def test_tube_to_dict_keys() -> None:
    tube = ce.Tube(L_s=0.1, L_c=0.05, kappa=10.0, d_out=2e-3, d_in=1.6e-3, E=50e9, nu=0.25)
    assert tube.to_dict() == {
        "L_s": 0.1,
        "L_c": 0.05,
        "kappa": 10.0,
        "d_out": 2e-3,
        "d_in": 1.6e-3,
        "E": 50e9,
        "nu": 0.25,
    }
    assert ce.Tube(**tube.to_dict()) == tube


# ------------------------------------------------------------------------------------ Robot


def test_robot_arrays(paper_2tube: ce.Robot) -> None:
    assert paper_2tube.n_tubes == 2
    np.testing.assert_allclose(paper_2tube.lengths, [0.185, 0.124], rtol=1e-14)
    np.testing.assert_allclose(paper_2tube.kappa, [11.26, 11.26])
    np.testing.assert_allclose(
        paper_2tube.bending_stiffness, [t.bending_stiffness for t in paper_2tube.tubes]
    )
    q = paper_2tube.default_configuration()
    assert q.alpha == (0.0, 0.0) and q.beta == (0.0, 0.0)
    assert paper_2tube.length(q) == pytest.approx(0.185)


def test_robot_hash_stable_and_name_independent(rod: ce.Robot) -> None:
    same = ce.Robot(tubes=rod.tubes, name="another name", source="elsewhere")
    assert same.hash == rod.hash
    assert len(rod.hash) == 16 and int(rod.hash, 16) >= 0
    # a fixed value: cached models are named by this hash, so it must not drift between
    # versions or processes (update deliberately, together with the cache format)
    assert rod.hash == "076458356bf6d4ce"
    stiffer = ce.Robot(tubes=(ce.Tube(**{**rod.tubes[0].to_dict(), "E": 210e9}),))
    assert stiffer.hash != rod.hash


def test_robot_toml_round_trip(paper_2tube: ce.Robot, tmp_path: Path) -> None:
    path = tmp_path / "copy.toml"
    path.write_text(paper_2tube.to_toml())
    back = ce.load_robot(path)
    assert back == paper_2tube
    assert back.hash == paper_2tube.hash
    assert back.name == paper_2tube.name and back.source == paper_2tube.source


def test_robot_toml_round_trip_with_G(tmp_path: Path) -> None:
    tube = ce.Tube(L_s=0.2, L_c=0.0, kappa=0.0, d_out=1e-3, d_in=0.0, E=1e9, G=0.4e9)
    robot = ce.Robot(tubes=(tube,), name="g_rod")
    path = tmp_path / "g_rod.toml"
    path.write_text(robot.to_toml())
    assert ce.load_robot(path) == robot


def test_robot_name_from_file_stem(tmp_path: Path) -> None:
    path = tmp_path / "unnamed.toml"
    path.write_text(
        "[[tube]]\nL_s = 0.1\nL_c = 0.0\nkappa = 0.0\nd_out = 1e-3\nd_in = 0.0\nE = 1e9\nnu = 0.3\n"
    )
    assert ce.load_robot(path).name == "unnamed"


@pytest.mark.parametrize(("name", "m"), [("paper_2tube", 2), ("nitinol_3tube", 3), ("rod", 1)])
def test_shipped_robots_load(name: str, m: int) -> None:
    robot = ce.load_robot(name)
    assert robot.name == name
    assert robot.n_tubes == m
    assert robot.source
    assert name in ce.available_robots()


def test_shipped_rod_matches_fixture(rod: ce.Robot) -> None:
    assert ce.load_robot("rod").hash == rod.hash


@pytest.mark.parametrize(
    ("text", "key"),
    [
        ('name = "x"\ncolour = "red"\n[[tube]]\n' + "L_s = 0.1\n", "colour"),
        (
            "[[tube]]\nL_s = 0.1\nL_c = 0.0\nkappa = 0.0\nd_out = 1e-3\nd_in = 0.0\nE = 1e9\n"
            "nu = 0.3\nlenght = 0.2\n",
            "lenght",
        ),
    ],
)
def test_unknown_toml_key_names_key_and_file(tmp_path: Path, text: str, key: str) -> None:
    path = tmp_path / "bad_robot.toml"
    path.write_text(text)
    with pytest.raises(ce.ConfigurationError, match=key) as info:
        ce.load_robot(path)
    assert "bad_robot.toml" in str(info.value)


def test_missing_robot_is_data_file_error(tmp_path: Path) -> None:
    with pytest.raises(ce.DataFileError, match="no_such_robot"):
        ce.load_robot("no_such_robot")
    with pytest.raises(ce.DataFileError, match="absent.toml"):
        ce.load_robot(tmp_path / "absent.toml")
    broken = tmp_path / "broken.toml"
    broken.write_text("name = \n")
    with pytest.raises(ce.DataFileError, match="broken.toml"):
        ce.load_robot(broken)


# ------------------------------------------------------------------------- segment topology


def test_transition_points_retracted_3tube(nitinol_3tube: ce.Robot) -> None:
    q = ce.Configuration(alpha=(0.0, 0.0, 0.0), beta=(-0.3, -0.2, -0.1))
    assert nitinol_3tube.length(q) == pytest.approx(0.163)
    points = nitinol_3tube.transition_points(q)
    expected = [
        (0.049, "curve", 2),
        (0.0805, "curve", 1),
        (0.099, "end", 2),
        (0.113, "curve", 0),
        (0.1305, "end", 1),
    ]
    assert [(k, i) for _, k, i in points] == [(k, i) for _, k, i in expected]
    np.testing.assert_allclose([s for s, _, _ in points], [s for s, _, _ in expected], atol=1e-12)

    segs = nitinol_3tube.segments(q)
    bounds = [0.0, 0.049, 0.0805, 0.099, 0.113, 0.1305, 0.163]
    np.testing.assert_allclose([s.s0 for s in segs], bounds[:-1], atol=1e-12)
    np.testing.assert_allclose([s.s1 for s in segs], bounds[1:], atol=1e-12)
    T, F = True, False
    assert [s.present for s in segs] == [
        (T, T, T),
        (T, T, T),
        (T, T, T),
        (T, T, F),
        (T, T, F),
        (T, F, F),
    ]
    assert [s.curved for s in segs] == [
        (F, F, F),
        (F, F, T),
        (F, T, T),
        (F, T, F),
        (T, T, F),
        (T, F, F),
    ]
    assert all(s.length > 0 for s in segs)
    assert len(set(nitinol_3tube.topology(q))) == len(segs)


def test_segments_curve_starting_behind_base(paper_2tube: ce.Robot) -> None:
    """Retracted so far that both curved parts start behind the base plate."""
    q = ce.Configuration(alpha=(0.0, 0.0), beta=(-0.1, -0.05))
    points = paper_2tube.transition_points(q)
    assert [(k, i) for _, k, i in points] == [("end", 1)]
    assert points[0][0] == pytest.approx(0.074)
    segs = paper_2tube.segments(q)
    assert [(s.present, s.curved) for s in segs] == [
        ((True, True), (True, True)),
        ((True, False), (True, False)),
    ]


def test_segments_merge_close_points(paper_2tube: ce.Robot) -> None:
    """Tube 2's curve starting 1e-12 m after the base is merged into the first segment."""
    q = ce.Configuration(alpha=(0.0, 0.0), beta=(-0.034 + 1e-12, -0.034 + 1e-12))
    segs = paper_2tube.segments(q)
    assert min(s.length for s in segs) > 1e-9


# ------------------------------------------------------------------------- Configuration


def test_configuration_vector_round_trip() -> None:
    q = ce.Configuration(alpha=(0.1, -2.0, 7.0), beta=(-0.3, -0.2, 0.0))
    vec = q.as_vector()
    assert vec.shape == (6,)
    np.testing.assert_array_equal(vec, [0.1, -2.0, 7.0, -0.3, -0.2, 0.0])
    assert ce.Configuration.from_vector(vec) == q
    assert ce.Configuration.coerce(vec) == q
    assert ce.Configuration.coerce(q) is q
    assert q.n_tubes == 3


@pytest.mark.parametrize(
    ("alpha", "expected"),
    [
        ((0.0, 0.5), (0.0, 0.5)),
        ((1.0, 1.0 + math.pi), (0.0, math.pi)),  # +pi stays +pi
        ((1.0, 1.0 - math.pi), (0.0, math.pi)),  # -pi maps to +pi
        ((0.0, 1.5 * math.pi), (0.0, -0.5 * math.pi)),
        ((6.0, 6.0 - 2.5 * math.pi), (0.0, -0.5 * math.pi)),
        ((0.3, 0.3 + 4 * math.pi + 0.2), (0.0, 0.2)),
    ],
)
def test_relative_rotations_wrap(alpha: tuple[float, float], expected: tuple[float, float]) -> None:
    q = ce.Configuration(alpha=alpha, beta=(0.0, 0.0))
    rel = q.relative_rotations()
    assert rel.shape == (2,)
    np.testing.assert_allclose(rel, expected, atol=1e-12)
    assert np.all(rel > -math.pi) and np.all(rel <= math.pi)


# ------------------------------------------------------------------------------ GaussianLoads


def test_profile_shape_and_values() -> None:
    loads = ce.GaussianLoads(ax=[0.6, -0.3], ay=[-0.2, 0.5], mu=[0.05, 0.12], c=[1000.0, 500.0])
    s = np.linspace(0.0, 0.185, 50)
    prof = loads.profile(s)
    assert prof.shape == (50, 2)
    g1 = np.exp(-1000.0 * (s - 0.05) ** 2)
    g2 = np.exp(-500.0 * (s - 0.12) ** 2)
    np.testing.assert_allclose(prof[:, 0], 0.6 * g1 - 0.3 * g2, rtol=1e-14, atol=1e-16)
    np.testing.assert_allclose(prof[:, 1], -0.2 * g1 + 0.5 * g2, rtol=1e-14, atol=1e-16)
    # at a peak far from the other component the amplitude is recovered
    one = ce.GaussianLoads(ax=[0.7], ay=[-0.1], mu=[0.1], c=[1000.0])
    np.testing.assert_allclose(one.profile([0.1]), [[0.7, -0.1]])
    assert ce.GaussianLoads.none().profile(s).shape == (50, 2)
    assert not ce.GaussianLoads.none().profile(s).any()
    assert loads.profile(0.05).shape == (1, 2)


def test_load_vector_round_trip() -> None:
    loads = ce.GaussianLoads(
        ax=[0.6, -0.3, 0.1], ay=[-0.2, 0.5, 0.0], mu=[0.05, 0.12, 0.09], c=[1e3, 1e3, 1e3]
    )
    v4 = loads.to_vector()
    assert v4.shape == (12,)
    np.testing.assert_array_equal(v4[:3], loads.ax)
    np.testing.assert_array_equal(v4[6:9], loads.mu)
    assert ce.GaussianLoads.from_vector(v4, 3) == loads
    v3 = loads.to_vector(include_c=False)
    assert v3.shape == (9,)
    assert ce.GaussianLoads.from_vector(v3, 3, c=1000.0) == loads
    assert ce.GaussianLoads.from_vector(v3, 3, c=[1e3, 1e3, 1e3]) == loads
    assert ce.GaussianLoads.from_vector(np.zeros(0), 0) == ce.GaussianLoads.none()
    assert ce.GaussianLoads.none().to_vector().shape == (0,)


def test_load_sorted() -> None:
    loads = ce.GaussianLoads(
        ax=[1.0, 2.0, 3.0], ay=[4.0, 5.0, 6.0], mu=[0.1, 0.03, 0.07], c=[1, 2, 3]
    )
    out = loads.sorted()
    assert out.mu == (0.03, 0.07, 0.1)
    assert out.ax == (2.0, 3.0, 1.0)
    assert out.ay == (5.0, 6.0, 4.0)
    assert out.c == (2.0, 3.0, 1.0)
    s = np.linspace(0, 0.2, 17)
    np.testing.assert_allclose(out.profile(s), loads.profile(s), rtol=1e-14)
    assert ce.GaussianLoads.none().sorted() == ce.GaussianLoads.none()


def test_load_coerce_and_scaled() -> None:
    d = {"ax": [0.5], "ay": [0.1], "mu": [0.1], "c": [1000.0]}
    loads = ce.GaussianLoads.coerce(d)
    assert loads.to_dict() == {k: [float(x) for x in v] for k, v in d.items()}
    assert ce.GaussianLoads.coerce(None) == ce.GaussianLoads.none()
    assert loads.scaled(2.0).ax == (1.0,) and loads.scaled(2.0).mu == (0.1,)


# -------------------------------------------------------------------------------------- Shape


LOADED = {
    "loads": ce.GaussianLoads(ax=[0.6], ay=[-0.2], mu=[0.12], c=[1000.0]),
    "tip_force": (0.0, 0.01, 0.0),
}


def test_shape_arrays(paper_2tube: ce.Robot) -> None:
    q = ce.Configuration(alpha=(0.0, 1.0), beta=(-0.03, -0.01))
    shape = _shoot(paper_2tube, q, n_points=101, **LOADED)
    n = shape.s.size
    assert n >= 101
    assert shape.p.shape == (n, 3) and shape.R.shape == (n, 3, 3)
    assert shape.n.shape == (n, 3) and shape.m.shape == (n, 3) and shape.u.shape == (n, 3)
    assert shape.uz.shape == (n, 2) and shape.theta.shape == (n, 2)
    assert shape.s[0] == 0.0 and shape.length == pytest.approx(0.155, abs=1e-15)
    np.testing.assert_array_equal(shape.p[0], 0.0)
    # orthonormal frames, unit-speed backbone
    eye = np.einsum("nji,njk->nik", shape.R, shape.R)
    np.testing.assert_allclose(eye, np.broadcast_to(np.eye(3), eye.shape), atol=1e-10)
    seg_len = np.linalg.norm(np.diff(shape.p, axis=0), axis=1)
    assert np.all(seg_len <= np.diff(shape.s) * (1 + 1e-10))
    np.testing.assert_array_equal(shape.tip, shape.p[-1])
    # every segment boundary is a sample
    for seg in paper_2tube.segments(q):
        assert np.min(np.abs(shape.s - seg.s1)) < 1e-15


@pytest.mark.parametrize("n_points", [201, 1001, 4001])
def test_shape_grid_has_no_duplicate_samples(paper_2tube: ce.Robot, n_points: int) -> None:
    """Segment boundaries that coincide with grid points up to round-off must not leave a
    ~1e-17 m interval (it wrecks Simpson's rule and spline fits on the output)."""
    q = ce.Configuration(alpha=(0.0, 0.0), beta=(-0.06, -0.02))  # boundaries at k * S / 1000
    shape = _shoot(paper_2tube, q, n_points=n_points)
    # before the fix: 1.7e-18 m for n_points = 1001 and 4001
    assert np.min(np.diff(shape.s)) > 1e-6 * shape.length / (n_points - 1)


def test_shape_position_interpolation(paper_2tube: ce.Robot) -> None:
    q = ce.Configuration(alpha=(0.0, 1.0), beta=(-0.03, -0.01))
    coarse = _shoot(paper_2tube, q, n_points=201, **LOADED)
    fine = _shoot(paper_2tube, q, n_points=2001, **LOADED)
    # at the nodes: exactly p
    np.testing.assert_allclose(coarse.position(coarse.s), coarse.p, rtol=0, atol=1e-15)
    # between the nodes: against the fine solve's own nodes
    between = ~np.isin(np.round(fine.s, 12), np.round(coarse.s, 12))
    assert between.sum() > 1000
    err = np.abs(coarse.position(fine.s[between]) - fine.p[between]).max()
    assert err < 1e-8
    assert coarse.position([0.05]).shape == (1, 3)
    assert coarse.position(np.array([])).shape == (0, 3)


def test_shape_position_out_of_range(paper_2tube: ce.Robot) -> None:
    shape = _shoot(paper_2tube, paper_2tube.default_configuration(), n_points=21)
    with pytest.raises(ce.CtcrError, match="s_query"):
        shape.position([0.5])
    with pytest.raises(ce.CtcrError, match="s_query"):
        shape.position([-0.01])
    with pytest.raises(ce.CtcrError, match="s_query"):
        shape.position([float("nan")])


def test_shape_files(paper_2tube: ce.Robot, tmp_path: Path) -> None:
    shape = _shoot(paper_2tube, paper_2tube.default_configuration(), n_points=21)
    npz = shape.to_npz(tmp_path / "shape")
    assert npz.name == "shape.npz"
    with np.load(npz) as data:
        np.testing.assert_array_equal(data["p"], shape.p)
        assert bool(data["converged"])
    csv = shape.to_csv(tmp_path / "shape.csv")
    rows = csv.read_text().splitlines()
    assert rows[0].startswith("s_m,px_m,py_m,pz_m")
    assert len(rows) == shape.s.size + 1
    table = np.loadtxt(csv, delimiter=",", skiprows=1)
    np.testing.assert_allclose(table[:, 1:4], shape.p, rtol=1e-11, atol=1e-14)
    assert not list(Path.cwd().glob("shape*"))


def test_solve_info(paper_2tube: ce.Robot) -> None:
    shape = _shoot(paper_2tube, ce.Configuration(alpha=(0.0, 2.0), beta=(0.0, 0.0)))
    info = shape.info
    assert info.method == "shooting"
    assert info.converged and info.residual <= 1e-8
    assert info.iterations >= 1 and info.continuation_steps >= 2  # 2 rad > max_rotation_step
    assert info.elapsed_s > 0


def test_profile_jacobian_matches_central_differences() -> None:
    loads = ce.GaussianLoads((0.3, -0.2), (0.1, 0.4), (0.05, 0.12), (1000.0, 800.0))
    s = np.linspace(0.0, 0.18, 50)
    J = loads.profile_jacobian(s, with_c=True)
    assert J.shape == (50, 2, 8)
    v = loads.to_vector()  # (ax, ay, mu, c): the Jacobian's ordering
    for j in range(8):
        h = 1e-6 if j < 6 else 1e-3
        up, down = v.copy(), v.copy()
        up[j] += h
        down[j] -= h
        fd = (
            ce.GaussianLoads.from_vector(up, 2).profile(s)
            - ce.GaussianLoads.from_vector(down, 2).profile(s)
        ) / (2 * h)
        np.testing.assert_allclose(J[:, :, j], fd, atol=1e-6)
    d1 = loads.profile_jacobian(s, directions="d1")  # (ax, mu): the ay block dropped
    np.testing.assert_array_equal(d1, J[:, :, [0, 1, 4, 5]])
    with pytest.raises(ce.CtcrError, match="directions"):
        loads.profile_jacobian(s, directions="xy")
