"""``ctcr-est estimate``: marker files, the printed table, the written result and exit codes."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

import ctcr_est as ce
import learn  # noqa: F401 - first party: a broken package fails, not skips
from ctcr_est.cli import main
from ctcr_est.cli_estimate import read_marker_frame

ALPHA, BETA = (0.3, 0.9), (0.0, 0.0)
ARGS = ["--alpha", "0.3,0.9", "--beta", "0,0"]
MU = 0.12  # m, the true peak location


@pytest.fixture(scope="module")
def markers() -> np.ndarray:
    """K = 12 noise-free markers of the paper robot under one Gaussian (0.6 N/m at 120 mm)."""
    robot = ce.load_robot("paper_2tube")
    q = ce.Configuration(alpha=ALPHA, beta=BETA)
    loads = ce.GaussianLoads(ax=[0.6], ay=[0.0], mu=[MU], c=[1000.0])
    shape = ce.solve_shape(robot, q, loads)
    S = robot.length(q)
    return shape.position(S * np.arange(1, 13) / 12)


@pytest.fixture(scope="module")
def pretrained() -> ce.Estimator:
    return ce.Estimator.pretrained("paper_2tube", mode="ddca")


def value(text: str, key: str) -> str:
    """The value printed after ``key`` in the table."""
    for line in text.splitlines():
        if line.startswith(key + " "):
            return line[len(key) :].strip()
    raise AssertionError(f"{key!r} not in output:\n{text}")


def test_npz_ddca_table_and_result_file_match_the_api(tmp_path, capsys, markers, pretrained):
    path = tmp_path / "m.npz"
    np.savez(path, markers=markers)
    out = tmp_path / "result.npz"
    argv = ["estimate", "--pretrained", "paper_2tube", "--markers", str(path), *ARGS]
    code = main([*argv, "--mode", "ddca", "--out", str(out)])
    text = capsys.readouterr().out
    assert code == 0
    # the API with the options the CLI documents (world frames of the fitted mixture)
    est = ce.Estimator(
        pretrained.robot,
        "ddca",
        model=pretrained.model,
        options=ce.EstimatorOptions(ddca_frames="fit"),
    )
    r = est.estimate(markers, ce.Configuration(alpha=ALPHA, beta=BETA))
    saved = np.load(out, allow_pickle=False)
    assert saved["f_body"].shape == (50, 2) and saved["f_world"].shape == (50, 3)
    np.testing.assert_allclose(saved["f_body"], r.f_body, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(saved["resultant"], r.resultant, rtol=1e-6, atol=1e-12)
    printed_F = [float(v) for v in value(text, "resultant (N)").split("(")[0].split(",")]
    np.testing.assert_allclose(printed_F, r.resultant, atol=1e-5)  # printed with 5 decimals
    assert float(value(text, "centroid (mm)")) == pytest.approx(r.centroid * 1e3, abs=0.01)
    assert float(value(text, "residual (mm)")) == pytest.approx(r.residual * 1e3, abs=1e-4)
    assert value(text, "converged").startswith("True (learned")
    assert value(text, "load 1").startswith("peak at s =")


def test_plain_csv_with_header_hybrid_recovers_the_peak(tmp_path, capsys, markers):
    path = tmp_path / "m.csv"
    np.savetxt(path, markers, delimiter=",", header="x,y,z", comments="")
    argv = ["estimate", "--pretrained", "paper_2tube", "--markers", str(path), *ARGS]
    code = main([*argv, "--mode", "hybrid", "--n-loads", "1"])
    text = capsys.readouterr().out
    assert code == 0, text
    assert value(text, "converged").startswith("True (Solve_Succeeded")
    mu_mm = float(value(text, "load 1").split("s =")[1].split("mm")[0])
    # noise-free markers: the peak within a quarter of the Gaussian's sigma (22 mm)
    assert abs(mu_mm - MU * 1e3) < 5.5
    # exact markers: the MAP fit (prior and Tikhonov pull it off zero) stays inside the marker
    # noise the estimator assumes (EstimatorOptions.marker_noise = 0.1 mm)
    assert float(value(text, "residual (mm)")) < 0.1


def test_motive_csv_frame_and_ipopt_without_checkpoint(tmp_path, capsys, markers):
    """A Motive export (mm) read through read_markers, frame 1 of 2, Ipopt on --robot."""
    n = len(markers)
    head = [
        "Format Version,1.23,Take Name,T,Capture Frame Rate,120.000000,Export Frame Rate,"
        "120.000000,Total Exported Frames,2,Rotation Type,Quaternion,Length Units,Millimeters",
        "",
        ",Type," + ",".join(["Marker"] * 3 * n),
        ",Name," + ",".join(f"Robot:M{k + 1:02d}" for k in range(n) for _ in range(3)),
        ",ID," + ",".join(f"1:{k + 1}" for k in range(n) for _ in range(3)),
        ",," + ",".join(["Position"] * 3 * n),
        "Frame,Time (Seconds)," + ",".join(["X", "Y", "Z"] * n),
    ]
    rows = [
        f"{i},{i / 120:.6f},"
        + ",".join(f"{v:.6f}" for v in (markers * 1e3 + 5.0 * (1 - i)).ravel())
        for i in range(2)
    ]
    path = tmp_path / "take.csv"
    path.write_text("\n".join(head + rows) + "\n")
    frame = read_marker_frame(path, frame=1)
    np.testing.assert_allclose(frame.markers, markers, atol=1e-9)
    argv = ["estimate", "--robot", "paper_2tube", "--markers", str(path), *ARGS]
    code = main([*argv, "--mode", "ipopt", "--n-loads", "1", "--frame", "1"])
    text = capsys.readouterr().out
    assert code == 0, text
    assert "frame 1 of 2" in value(text, "markers")
    mu_mm = float(value(text, "load 1").split("s =")[1].split("mm")[0])
    assert abs(mu_mm - MU * 1e3) < 5.5


def test_npz_stack_needs_frame_and_reads_s_markers(tmp_path, markers):
    path = tmp_path / "stack.npz"
    s = np.linspace(0.01, 0.18, 12)
    np.savez(path, markers=np.stack([markers, markers + 1e-3]), s_markers=s)
    got = read_marker_frame(path, frame=-1)
    np.testing.assert_array_equal(got.markers, markers + 1e-3)
    np.testing.assert_array_equal(got.s_markers, s)
    assert "frame 1 of 2" in got.source
    with pytest.raises(ce.ConfigurationError, match="--frame is required"):
        read_marker_frame(path)
    with pytest.raises(ce.ConfigurationError, match="--frame = 2"):
        read_marker_frame(path, frame=2)


def test_not_converged_exits_1_and_still_writes(tmp_path, capsys, markers, monkeypatch):
    path = tmp_path / "m.npz"
    np.savez(path, markers=markers)
    original = ce.Estimator.estimate

    def fallback(self, *args, **kwargs):
        r = original(self, *args, **kwargs)
        return dataclasses.replace(r, converged=False, status="fallback: test")

    monkeypatch.setattr(ce.Estimator, "estimate", fallback)
    out = tmp_path / "r.npz"
    argv = ["estimate", "--pretrained", "paper_2tube", "--markers", str(path), *ARGS]
    assert main([*argv, "--mode", "ddca", "--out", str(out)]) == 1
    assert value(capsys.readouterr().out, "converged").startswith("False (fallback: test")
    assert not bool(np.load(out)["converged"])


@pytest.mark.parametrize(
    "extra, content, code, needle",
    [
        (["--alpha", "0.3"], None, 2, "--alpha"),
        (["--alpha", "0.3,0.9", "--beta", "0.01,0"], None, 2, "q.beta[0]"),
        (["--alpha", "0.3,0.9", "--mode", "ddca", "--no-model"], None, 2, "--checkpoint"),
        (["--alpha", "0.3,0.9", "--mode", "ipopt", "--no-model"], None, 2, "--robot"),
        (["--alpha", "0.3,0.9", "--n-loads", "0"], None, 2, "--n-loads"),
        (["--alpha", "0.3,0.9", "--out", "r.txt"], None, 2, "--out"),
        (["--alpha", "0.3,0.9"], "1,2\n3,4\n", 1, "line 1 has 2 values"),
        (["--alpha", "0.3,0.9"], "x,y,z\n0,0,0.01\nfoo,0,0\n", 1, "line 3"),
        (["--alpha", "0.3,0.9", "--mode", "ddca"], "0,0,0.05\n0,0,0.1\n", 1, "K = 12"),
        (["--alpha", "0.3,0.9", "--markers", "missing.csv"], None, 1, "does not exist"),
        (["--alpha", "0.3,0.9", "--markers", "m.txt"], None, 1, "suffix"),
    ],
)
def test_bad_input_exit_codes_name_the_field(
    extra, content, code, needle, tmp_path, capsys, monkeypatch, markers
):
    monkeypatch.chdir(tmp_path)
    path = Path("m.csv")
    if content is None:
        np.savetxt(path, markers, delimiter=",")
    else:
        path.write_text(content)
    Path("m.txt").write_text("0,0,0\n")
    argv = ["estimate", "--markers", str(path)]
    if "--no-model" in extra:
        extra = [e for e in extra if e != "--no-model"]
    else:
        argv += ["--pretrained", "paper_2tube"]
    if "--markers" in extra:
        argv = [a for a in argv if a not in ("--markers", str(path))]
    assert main(argv + extra) == code
    assert needle in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.csv", "m.txt"]  # nothing written


def test_the_marker_offset_is_printed_and_can_be_switched_off(tmp_path, capsys, markers):
    path = tmp_path / "m.npz"
    shift = np.array([4e-4, 0.0, -3e-4])
    np.savez(path, markers=markers + shift)
    argv = ["estimate", "--robot", "paper_2tube", "--markers", str(path), *ARGS]
    argv += ["--mode", "ipopt", "--n-loads", "1"]
    assert main(argv) == 0
    text = capsys.readouterr().out
    printed = [float(v) for v in value(text, "marker offset (mm)").split("(")[0].split(",")]
    np.testing.assert_allclose(printed, shift * 1e3, atol=2e-3)  # noise-free: the shift
    mu_mm = float(value(text, "load 1").split("s =")[1].split("mm")[0])
    assert abs(mu_mm - MU * 1e3) < 1.0
    residual = float(value(text, "residual (mm)"))
    main([*argv, "--marker-offset", "none"])
    text = capsys.readouterr().out
    assert "marker offset" not in text
    # the shift is then a misfit the loads cannot explain
    assert float(value(text, "residual (mm)")) > 10 * residual


def test_a_ghost_marker_is_reported_and_the_gate_can_be_switched_off(tmp_path, capsys, markers):
    path = tmp_path / "m.npz"
    ghost = markers.copy()
    ghost[6] += [0.05, 0.05, 0.0]  # 71 mm sideways: no backbone reaches it, the reach check passes
    np.savez(path, markers=ghost)
    argv = ["estimate", "--pretrained", "paper_2tube", "--markers", str(path), *ARGS]
    assert main([*argv, "--mode", "ddca"]) == 0
    assert value(capsys.readouterr().out, "rejected markers").startswith("[6]")
    assert main([*argv, "--mode", "ddca", "--marker-gate", "off"]) == 0
    assert "rejected markers" not in capsys.readouterr().out
    with pytest.raises(SystemExit) as exit_info:
        main([*argv, "--marker-gate", "-3"])
    assert exit_info.value.code == 2
    assert "expected a length >= 0 in mm or 'off', got '-3'" in capsys.readouterr().err


def test_worker_estimators_take_the_marker_options() -> None:
    from ctcr_est.frames import EstimatorSpec

    est = EstimatorSpec(mode="ddca", marker_offset="none", marker_gate=None).build()
    assert est.options.marker_gate is None and est.options.marker_offset == "none"
    assert EstimatorSpec(mode="ddca").build().options.marker_gate == 0.01


@pytest.mark.skipif(
    __import__("solvers.compiled").compiled.compiler() is None, reason="no C compiler"
)
def test_compile_wait_compiles_the_nlp_once_and_gives_the_same_estimate(
    tmp_path, capsys, markers, monkeypatch
):
    """``--compile wait``: the NLP's derivatives compiled into the cache before the first
    solve (``-O0`` here, for speed), the printed estimate that of ``--compile off``."""
    import solvers
    from solvers import compiled

    monkeypatch.setenv("CTCR_EST_CFLAGS", "-O0")
    monkeypatch.setattr(compiled, "_settings", dict(compiled._settings, cache_dir=tmp_path / "c"))
    path = tmp_path / "m.npz"
    np.savez(path, markers=markers)
    argv = ["estimate", "--robot", "paper_2tube", "--markers", str(path), *ARGS, "--mode",
            "ipopt", "--n-loads", "1", "--marker-offset", "none"]  # fmt: skip
    texts = {}
    for mode in ("off", "wait"):
        solvers.clear_caches()
        assert main([*argv, "--compile", mode]) == 0
        texts[mode] = capsys.readouterr().out
    solvers.clear_caches()
    libs = list((tmp_path / "c").glob("ctcr_inverse_n1-*.so"))
    assert len(libs) == 1
    keep = ("load 1", "resultant (N)", "residual (mm)")
    assert [value(texts["wait"], k) for k in keep] == [value(texts["off"], k) for k in keep]


def test_an_unknown_contact_width_widens_the_saved_band(tmp_path, capsys, markers) -> None:
    path = tmp_path / "m.npz"
    np.savez(path, markers=markers)
    argv = ["estimate", "--pretrained", "paper_2tube", "--markers", str(path), *ARGS,
            "--mode", "ipopt", "--n-loads", "1", "--marker-offset", "none"]  # fmt: skip
    assert main([*argv, "--out", str(tmp_path / "a.npz")]) == 0
    assert main([*argv, "--band-width-std", "0.5", "--out", str(tmp_path / "b.npz")]) == 0
    with np.load(tmp_path / "a.npz") as a, np.load(tmp_path / "b.npz") as b:
        np.testing.assert_array_equal(a["f_body"], b["f_body"])
        assert a["covariance"].shape == (3, 3) and b["covariance"].shape == (4, 4)
        assert np.mean(b["f_body_std"]) > np.mean(a["f_body_std"])
    capsys.readouterr()
    with pytest.raises(SystemExit) as exit_info:
        main([*argv, "--band-width-std", "nan"])
    assert exit_info.value.code == 2
    assert "--band-width-std" in capsys.readouterr().err


def test_worker_estimators_take_the_band_width() -> None:
    from ctcr_est.frames import EstimatorSpec

    assert EstimatorSpec(mode="ddca", band_width_std=0.5).build().options.band_width_std == 0.5
