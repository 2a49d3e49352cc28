"""ctcr_est.figures: every figure is written, non-trivial, and bad input is refused."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

import ctcr_est as ce

mpl_image = pytest.importorskip("matplotlib.image")

from ctcr_est import figures  # noqa: E402 - after the importorskip


def _check_png(path: Path, min_w: int = 600, min_h: int = 400) -> np.ndarray:
    assert path.exists()
    assert path.stat().st_size > 10_000  # a blank canvas compresses to far less
    img = mpl_image.imread(path)
    h, w = img.shape[:2]
    assert w >= min_w and h >= min_h, (w, h)
    rgb = img[..., :3]
    # a real drawing has many colours and a noticeable share of non-white pixels
    assert (rgb < 0.9).any(axis=-1).mean() > 0.02
    codes = (rgb.reshape(-1, 3) * 31).round().astype(int) @ np.array([1024, 32, 1])
    assert np.unique(codes).size > 20
    return img


def _profiles(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    s = np.linspace(0.0, 0.185, 50)
    loads = ce.GaussianLoads(ax=[0.6, -0.3], ay=[-0.2, 0.4], mu=[0.06, 0.12], c=[1000.0, 1000.0])
    truth = loads.profile(s)
    estimates = {
        "ddca": truth + rng.normal(scale=0.03, size=truth.shape),
        "hybrid": truth + rng.normal(scale=0.01, size=truth.shape),
    }
    return s, truth, estimates


def test_profile_comparison(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    s, truth, est = _profiles(rng)
    bands = {"hybrid": np.full_like(truth, 0.05)}
    out = figures.plot_profile_comparison(s, truth, est, bands, path=tmp_path / "fig" / "p.png")
    assert out == tmp_path / "fig" / "p.png"
    _check_png(out)
    # real data: no truth
    _check_png(figures.plot_profile_comparison(s, None, est, path=tmp_path / "p2.png"))


def test_profile_comparison_band_changes_the_picture(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    s, truth, est = _profiles(rng)
    a = figures.plot_profile_comparison(s, truth, est, path=tmp_path / "a.png")
    b = figures.plot_profile_comparison(
        s, truth, est, {"ddca": np.full_like(truth, 0.1)}, path=tmp_path / "b.png"
    )
    ia, ib = mpl_image.imread(a), mpl_image.imread(b)
    assert ia.shape == ib.shape
    assert np.abs(ia - ib).max() > 0.1


def test_error_vs_markers(tmp_path: Path) -> None:
    counts = figures.PAPER_TABLE_II["counts"]
    ours = {
        "ddca": [0.05, 0.03, 0.025, 0.024, np.nan],
        "hybrid": [0.02, 0.015, 0.012, 0.011, 0.013],
    }
    std = {"hybrid": [0.002] * 5}
    out = figures.plot_error_vs_markers(
        counts, ours, figures.PAPER_TABLE_II["error"], path=tmp_path / "m.png", errors_std=std
    )
    _check_png(out)
    # the paper's values at other counts than ours
    out2 = figures.plot_error_vs_markers(
        [6, 12, 24],
        {"ddca": [0.03, 0.02, 0.021]},
        {"DDCA": figures.PAPER_TABLE_II["error"]},
        paper_counts=counts,
        path=tmp_path / "m2.png",
    )
    _check_png(out2)


def test_scenario_bars(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    ours = {
        sc: {
            p: {"ddca": float(v) + rng.uniform(-0.01, 0.01), "MLP": float(v) + 0.01}
            for p, v in zip((1, 2, 3), (0.03, 0.04, 0.05))
        }
        for sc in ("scenario1", "scenario2", "scenario3")
    }
    ours["scenario3"][3]["MLP"] = float("nan")  # not evaluated: no bar
    out = figures.plot_scenario_bars(ours, figures.PAPER_TABLE_III, path=tmp_path / "bars.png")
    img = _check_png(out, min_w=1200)
    out2 = figures.plot_scenario_bars(ours, path=tmp_path / "bars_nopaper.png")
    assert mpl_image.imread(out2).shape == img.shape  # same layout, fewer bars
    assert not np.array_equal(mpl_image.imread(out2), img)


def test_tracking(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    t = np.linspace(0.0, 2.0, 120)
    truth = np.column_stack([0.05 + 0.02 * np.sin(3 * t), 120 + 10 * np.cos(2 * t)])
    raw = truth + rng.normal(scale=[0.01, 8.0], size=truth.shape)
    raw[10:14] = np.nan  # frames without an estimate
    tracked = truth + rng.normal(scale=[0.003, 2.0], size=truth.shape)
    smoothed = truth + rng.normal(scale=[0.001, 1.0], size=truth.shape)
    out = figures.plot_tracking(
        t, raw, tracked, smoothed, truth, std=np.full_like(truth, 0.01), path=tmp_path / "t.png"
    )
    _check_png(out)
    err = np.abs(tracked[:, 0] - truth[:, 0])
    out1 = figures.plot_tracking(
        t, None, err, None, None, ylabels="profile error (N/m)", path=tmp_path / "t1.svg"
    )
    assert out1.read_text().lstrip().startswith("<?xml")


def test_bad_input(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    s, truth, est = _profiles(rng)
    with pytest.raises(ce.LoadError, match="ddca"):
        figures.plot_profile_comparison(s, truth, {"ddca": truth[:10]}, path=tmp_path / "x.png")
    with pytest.raises(ce.ConfigurationError, match="bands"):
        figures.plot_profile_comparison(s, truth, est, {"mlp": truth}, path=tmp_path / "x.png")
    with pytest.raises(ce.ConfigurationError, match="suffix"):
        figures.plot_profile_comparison(s, truth, est, path=tmp_path / "x")
    with pytest.raises(ce.ConfigurationError, match=r"errors\['ddca'\]"):
        figures.plot_error_vs_markers([9, 12], {"ddca": [0.1]}, path=tmp_path / "x.png")
    with pytest.raises(ce.ConfigurationError, match="counts"):
        figures.plot_error_vs_markers([9, 9], {"ddca": [0.1, 0.2]}, path=tmp_path / "x.png")
    with pytest.raises(ce.ConfigurationError, match="scenario1"):
        figures.plot_scenario_bars({"scenario1": {1: {"ddca": -0.1}}}, path=tmp_path / "x.png")
    with pytest.raises(ce.ConfigurationError, match="tracked"):
        figures.plot_tracking([0, 1], [1, 2], None, None, None, std=[0, 0], path=tmp_path / "x.png")
    with pytest.raises(ce.ConfigurationError, match="columns"):
        figures.plot_tracking([0, 1], [1, 2], np.ones((2, 2)), None, None, path=tmp_path / "x.png")
    assert not (tmp_path / "x.png").exists()


def test_no_pyplot_import(tmp_path: Path) -> None:
    """The figures draw on their own Agg canvas: pyplot (global state, windows) stays unloaded."""
    if "matplotlib.pyplot" in sys.modules:
        pytest.skip("pyplot already imported by another test in this process")
    rng = np.random.default_rng(0)
    s, truth, est = _profiles(rng)
    figures.plot_profile_comparison(s, truth, est, path=tmp_path / "p.png")
    assert "matplotlib.pyplot" not in sys.modules
