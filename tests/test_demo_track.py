"""`ctcr-est demo` and `ctcr-est track` end to end, small."""

from __future__ import annotations

import numpy as np

import ctcr_est as ce
from ctcr_est.cli import main


def test_demo_writes_table_rrd_and_figures(tmp_path, capsys):
    out = tmp_path / "demo"
    code = main(
        ["demo", "--out", str(out), "--duration", "1.0", "--rate", "60", "--hybrid-every", "20"]
    )
    assert code == 0
    text = capsys.readouterr().out
    for needle in (
        "DDCA per frame",
        "DDCA + Kalman",
        "RTS",
        "hybrid",
        "demo.rrd",
        "demo_profile.png",
    ):
        assert needle in text
    for name in ("demo.rrd", "demo_profile.png", "demo_tracking.png"):
        assert (out / name).stat().st_size > 1000
    from rerun.chunk import RrdReader  # the recording reads back and has the robot in it

    paths = {str(c.entity_path) for c in RrdReader(out / "demo.rrd").store().stream()}
    assert any(p.startswith("/robot/tubes") for p in paths)
    assert any(p.startswith("/robot/forces/truth") for p in paths)


def test_demo_without_matplotlib_skips_the_figures_and_keeps_the_rest(tmp_path, monkeypatch,
                                                                      caplog):  # fmt: skip
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec",
                        lambda name, *a: None if name == "matplotlib" else real(name, *a))  # fmt: skip
    result = ce.demo.run_demo(tmp_path / "demo", duration_s=0.5, rate_hz=40.0, hybrid_every=20,
                              rerun=False)  # fmt: skip
    assert "figures skipped" in caplog.text
    assert not list((tmp_path / "demo").glob("*.png"))
    assert result.rows  # the table was still made


def test_track_a_recording_file(tmp_path, capsys):
    robot = ce.load_robot("paper_2tube")
    q = ce.Configuration(alpha=(0.3, 0.9), beta=(0.0, 0.0))
    traj, truth = ce.mocap.simulate_recording(robot, q, 0.5, 60, seed=1)
    rec = traj.to_npz(tmp_path / "take.npz")
    out = tmp_path / "tracked.npz"
    rrd = tmp_path / "t.rrd"
    code = main(["track", str(rec), "--alpha", "0.3,0.9", "--beta", "0,0", "--smooth",
                 "--out", str(out), "--rerun", str(rrd)])  # fmt: skip
    assert code == 0
    text = capsys.readouterr().out
    assert "frames/s" in text and "gated" in text
    tracked = ce.TrackedProfile.load(out)
    assert tracked.mean.shape == (len(traj), 50, 2) and np.all(np.isfinite(tracked.mean))
    assert rrd.stat().st_size > 1000
    from rerun.chunk import RrdReader  # complete file (footer written) while main() has returned

    paths = {str(c.entity_path) for c in RrdReader(rrd).store().stream()}
    assert any(p.startswith("/robot") for p in paths)


def test_track_rejects_bad_configuration(tmp_path, capsys):
    robot = ce.load_robot("paper_2tube")
    traj, _ = ce.mocap.simulate_recording(robot, robot.default_configuration(), 0.2, 30, seed=1)
    rec = traj.to_npz(tmp_path / "take.npz")
    code = main(["track", str(rec), "--beta", "0.01,0", "--out", str(tmp_path / "t.npz")])
    assert code == 2
    assert "q.beta[0]" in capsys.readouterr().err


def test_bench_prints_every_operation(capsys):
    assert main(["bench", "--repeats", "2"]) == 0
    text = capsys.readouterr().out
    for needle in ("shooting", "collocation", "estimate, ddca", "estimate, hybrid", "ipopt"):
        assert needle in text
    assert main(["bench", "--repeats", "1"]) == 2
