"""Evaluation protocols, training from a config, recorded data and adaptation (ctcr_est.experiments)."""

from __future__ import annotations

import argparse
import dataclasses
import json
import math

import numpy as np
import pytest

import ctcr_est as ce
import learn
from ctcr_est import experiments as ex
from ctcr_est.cli_learn import add_adapt, add_evaluate, add_train

TINY_NET = learn.NetworkOptions(hidden=32, max_cascades=2)
TINY_TRAIN = learn.TrainingOptions(max_epochs=4, progress=False, num_threads=1)


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="ctcr-est")
    sub = parser.add_subparsers(dest="command")
    for add in (add_train, add_evaluate, add_adapt):
        add(sub)
    return parser


def _run(argv: list[str]) -> int:
    args = _parser().parse_args(argv)
    args.progress = False
    return args.func(args)


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory: pytest.TempPathFactory) -> tuple[object, object]:
    folder = tmp_path_factory.mktemp("tiny")
    spec = ex.DatasetSpec("scenario2", 1, 40, 0.0, 7)
    ds = ex.dataset_for(spec, "paper_2tube", folder)
    res = ex.train_model(
        [ds], network=TINY_NET, training=TINY_TRAIN, out=folder / "tiny.safetensors"
    )
    return res, ds


# ------------------------------------------------------------------------------ tables
def test_result_table_markdown_marks_cells_above_the_paper() -> None:
    cells = (
        ex.Cell("a", "x", 0.010, 0.001, 10, paper=0.020),
        ex.Cell("a", "y", 0.030, 0.002, 10, paper=0.020),
        ex.Cell("b", "x", 0.5, 0.1, 10),
    )
    t = ex.ResultTable("3", "T", "caption", ("a", "b"), ("x", "y"), cells, {"noise": 1e-4})
    md = t.to_markdown()
    assert "| a | 0.0100 ± 0.0010 (0.02) | **0.0300 ± 0.0020 (0.02)** |" in md
    assert "| b | 0.5000 ± 0.1000 (none)" not in md and "| b | 0.5000 ± 0.1000 |  |" in md
    assert "0.1 mm" in md
    assert t.cell("a", "y").meets_paper is False and t.cell("b", "x").meets_paper is None
    with pytest.raises(ce.ConfigurationError, match="no cell"):
        t.cell("c", "x")
    json.dumps(t.to_dict())


def test_table_scenarios_protocol(tmp_path) -> None:
    t = ex.table_scenarios(
        scenarios=("scenario1",),
        peaks=(1, 2),
        n=30,
        data_dir=tmp_path,
        network=TINY_NET,
        training=TINY_TRAIN,
    )
    assert len(t.cells) == 2 * 3 * 2
    assert t.rows == (
        "scenario1 MLP",
        "scenario1 DDCA-transfer",
        "scenario1 DDCA-transfer-opt",
        "scenario1 MLP (raw)",
        "scenario1 DDCA-transfer (raw)",
        "scenario1 DDCA-transfer-opt (raw)",
    )
    for c in t.cells:
        assert c.n_test == 12 and math.isfinite(c.error) and c.error > 0
    assert t.cell("scenario1 DDCA-transfer-opt", "N = 2").paper == 0.041
    assert t.cell("scenario1 DDCA-transfer-opt (raw)", "N = 2").paper == 0.041
    # DDCA-transfer has exactly one cascade per dataset, the MLP depth N
    assert t.cell("scenario1 DDCA-transfer", "N = 2").info["cascades_per_dataset"] == [1, 1]
    assert t.cell("scenario1 MLP", "N = 2").info["depth"] == 2
    # headline rows train on the union so far, the raw rows keep the paper's protocol
    assert t.cell("scenario1 DDCA-transfer", "N = 2").info["cumulative"] is True
    assert t.cell("scenario1 DDCA-transfer (raw)", "N = 2").info["cumulative"] is False
    # the datasets were cached and are reused
    assert len(list(tmp_path.iterdir())) == 2
    # figures of the table (Table III as grouped bars)
    pngs = ex.plot_result_table(t, tmp_path / "plots")
    assert len(pngs) == 1 and pngs[0].stat().st_size > 10_000


def test_table_scenarios_hybrid_row_and_saved_models(tmp_path) -> None:
    models = tmp_path / "models"
    t = ex.table_scenarios(
        scenarios=("scenario3",),
        peaks=(1,),
        methods=("DDCA-transfer-opt",),
        encodings=("response",),
        hybrid=True,
        save_models=models,
        n=20,
        data_dir=tmp_path,
        network=TINY_NET,
        training=TINY_TRAIN,
    )
    assert t.rows == ("scenario3 DDCA-transfer-opt", "scenario3 hybrid")
    ddca = t.cell("scenario3 DDCA-transfer-opt", "N = 1")
    hyb = t.cell("scenario3 hybrid", "N = 1")
    assert hyb.n_test == 8 and hyb.info["n_loads"] == 1 and math.isfinite(hyb.error)
    # noise-free markers: Ipopt from the learned prior beats the (barely trained) network
    assert hyb.error < ddca.error
    path = models / "scenario3_N1_ddca-transfer-opt.safetensors"
    assert sorted(p.name for p in models.iterdir()) == [path.name]
    est = ce.Estimator.load(path, mode="ddca")
    assert est.model.network.encoding == "response"


def test_cli_evaluate_subset_saves_each_cells_model(tmp_path, capsys, monkeypatch) -> None:
    monkeypatch.setattr(ex, "default_training", lambda: TINY_TRAIN)
    monkeypatch.setattr(
        "ctcr_est.experiments.table3.resolve_options",
        lambda net, tr, progress: (TINY_NET, TINY_TRAIN),
    )
    rc = _run(
        ["evaluate", "--table", "3", "--scenarios", "scenario3", "--peaks", "1", "--n", "20",
         "--workers", "1", "--data", str(tmp_path / "data"), "--save-models", str(tmp_path / "m")]
    )  # fmt: skip
    assert rc == 0
    names = sorted(p.name for p in (tmp_path / "m").iterdir())
    assert names == sorted(
        f"scenario3_N1_{row}.safetensors"
        for row in ("mlp", "ddca-transfer", "ddca-transfer-opt", "mlp-raw", "ddca-transfer-raw",
                    "ddca-transfer-opt-raw")
    )  # fmt: skip
    assert "scenario3 DDCA-transfer-opt (raw)" in capsys.readouterr().out
    with pytest.raises(ce.ConfigurationError, match="encodings"):
        _run(["evaluate", "--table", "3", "--encodings", "pixels"])
    with pytest.raises(ce.ConfigurationError, match="does not take"):
        _run(["evaluate", "--table", "2", "--hybrid"])


def test_table_peaks_and_markers_and_encodings(tmp_path) -> None:
    t = ex.table_peaks7(max_peaks=2, n=30, data_dir=tmp_path, network=TINY_NET, training=TINY_TRAIN)
    assert set(t.cells[0].info["error_per_peak_count"]) == {"N = 1", "N = 2"}
    t2 = ex.table_markers(
        counts=(6, 3), n=30, data_dir=tmp_path, network=TINY_NET, training=TINY_TRAIN
    )
    assert [c.column for c in t2.cells] == ["l = 6", "l = 3"]
    pngs = ex.plot_result_table(t2, tmp_path / "plots")
    assert pngs[0].name == "table2_markers.png" and pngs[0].stat().st_size > 10_000
    te = ex.table_encodings(
        n=30, data_dir=tmp_path, network=TINY_NET, training=TINY_TRAIN, offset=(5e-3, 0.0, 0.0)
    )
    raw = [te.cell("raw", c).error for c in te.columns]
    inv = [te.cell("invariant", c).error for c in te.columns]
    assert te.rows == ("raw", "invariant", "deflection", "response")
    # a constant shift changes nothing in the invariant encoding, everything in the raw one
    assert inv[0] == pytest.approx(inv[1], rel=1e-9)
    assert raw[0] != pytest.approx(raw[1], rel=1e-3)


def test_run_table_rejects_bad_input() -> None:
    with pytest.raises(ce.ConfigurationError, match="table"):
        ex.run_table("4")
    with pytest.raises(ce.ConfigurationError, match="noise"):
        ex.run_table("2", noise=-1.0)
    with pytest.raises(ce.ConfigurationError, match="methods"):
        ex.table_scenarios(methods=("SVM",))


# ------------------------------------------------------------------------------ training
def test_train_config_round_trip_and_unknown_keys(tmp_path) -> None:
    cfg = ex.load_train_config("configs/training/paper_2tube_default.toml")
    # the workspace dataset keeps the scenario's mixed peak counts and noise
    assert [(d.scenario, d.n_peaks, d.marker_noise) for d in cfg.datasets] == [
        ("workspace", None, None)
    ]
    assert [d.n_peaks for d in cfg.tests] == [1, 2, 3]
    assert not {d.seed for d in cfg.datasets} & {d.seed for d in cfg.tests}
    assert cfg.mode == "single" and cfg.network.encoding == "masked"
    again = ex.TrainConfig(**{**cfg.__dict__})
    assert again.to_dict() == cfg.to_dict()
    assert cfg.to_dict()["kinematics_table"]["n_delta"] == 48
    bad = tmp_path / "bad.toml"
    bad.write_text('robot = "paper_2tube"\nepochs = 3\n')
    with pytest.raises(ce.ConfigurationError, match="epochs"):
        ex.load_train_config(bad)
    bad.write_text('[[dataset]]\nscenario = "scenario2"\nn_peak = 2\n')
    with pytest.raises(ce.ConfigurationError, match="n_peak"):
        ex.load_train_config(bad)
    bad.write_text("[network]\nhiden = 3\n")
    with pytest.raises(ce.ConfigurationError, match="hiden"):
        ex.load_train_config(bad)


def test_cli_train_from_config_writes_checkpoint_config_and_accuracy(tmp_path, capsys) -> None:
    cfg = tmp_path / "t.toml"
    cfg.write_text(
        f"""
robot = "paper_2tube"
model = "ddca"
mode = "transfer_opt"
out = "{tmp_path / "m.safetensors"}"
data_dir = "{tmp_path / "data"}"
[[dataset]]
scenario = "scenario2"
n_peaks = 1
n = 30
seed = 11
[[dataset]]
scenario = "scenario2"
n_peaks = 2
n = 30
seed = 12
[[test]]
scenario = "scenario2"
n_peaks = 2
n = 20
seed = 22
[network]
hidden = 16
max_cascades = 1
[training]
max_epochs = 3
"""
    )
    assert _run(["train", "--config", str(cfg)]) == 0
    out = capsys.readouterr().out
    assert "test scenario2 N=2" in out
    meta = learn.read_checkpoint_metadata(tmp_path / "m.safetensors")
    assert meta["architecture"]["n_cascades"] == 2
    assert meta["training"]["test"][0]["n"] == 20
    resolved = json.loads((tmp_path / "m.safetensors.config.json").read_text())
    assert resolved["config"]["dataset"][1]["seed"] == 12
    assert resolved["robot_hash"] == ce.load_robot("paper_2tube").hash


def test_cli_train_on_dataset_folders(tmp_path, capsys) -> None:
    for N in (1, 2):
        ce.generate_dataset(
            "paper_2tube",
            "scenario1",
            n=20,
            n_peaks=N,
            seed=N,
            out=tmp_path / f"d{N}",
            progress=False,
        )
    argv = [
        "train",
        "--dataset",
        str(tmp_path / "d1"),
        "--dataset",
        str(tmp_path / "d2"),
        "--transfer",
        "--model",
        "mlp",
        "--out",
        str(tmp_path / "mlp"),
    ]
    assert _run(argv) == 0
    meta = learn.read_checkpoint_metadata(tmp_path / "mlp.safetensors")
    assert meta["architecture"]["kind"] == "mlp" and meta["architecture"]["depth"] == 2
    assert (tmp_path / "mlp.safetensors.config.json").is_file()
    # our recipe from the command line: response encoding, linear cascade, cumulative transfer
    argv = ["train", "--dataset", str(tmp_path / "d1"), "--dataset", str(tmp_path / "d2"),
            "--encoding", "response", "--linear-cascade", "--cumulative",
            "--out", str(tmp_path / "ours")]  # fmt: skip
    assert _run(argv) == 0
    meta = learn.read_checkpoint_metadata(tmp_path / "ours.safetensors")
    assert meta["network"]["encoding"] == "response" and meta["network"]["linear_cascade"]
    assert meta["training"]["cumulative"] is True and meta["history"][0]["kind"] == "linear"
    with pytest.raises(ce.ConfigurationError, match="--out"):
        _run(["train", "--dataset", str(tmp_path / "d1")])
    with pytest.raises(ce.ConfigurationError, match="--dataset"):
        _run(["train", "--out", str(tmp_path / "x")])


def test_train_model_rejects_mixed_robots(tmp_path) -> None:
    a = ce.generate_dataset("paper_2tube", "scenario1", n=4, progress=False)
    nominal = ce.load_robot("paper_2tube")
    soft = ce.Robot(tubes=tuple(dataclasses.replace(t, E=t.E / 2) for t in nominal.tubes))
    b = ce.generate_dataset(soft, "scenario1", n=4, progress=False)
    with pytest.raises(ce.CheckpointMismatchError, match="different robots"):
        ex.train_model([a, b], network=TINY_NET, training=TINY_TRAIN)


# ------------------------------------------------------------------------------ recorded data
def _write_recorded(path, n=3, frame="body"):
    s = np.array([[0.09, np.nan], [0.08, 0.11], [0.10, np.nan]])[:n]
    if frame == "body":
        F = np.array([[[0.02, 0.0], [0, 0]], [[0.01, -0.01], [0.03, 0.0]], [[-0.02, 0.0], [0, 0]]])
    else:
        F = np.zeros((3, 2, 3))
    q = np.zeros((n, 4))
    markers = np.zeros((n, 12, 3))
    np.savez(path, markers=markers, q=q, forces=F[:n], s_forces=s)
    return F[:n], s


def test_load_recorded_preserves_the_resultant(tmp_path) -> None:
    robot = ce.load_robot("paper_2tube")
    F, s = _write_recorded(tmp_path / "r.npz")
    td = ex.load_recorded(tmp_path / "r.npz", robot=robot, c=1000.0, n_s=400)
    S = robot.length(ce.Configuration(alpha=(0.0, 0.0), beta=(0.0, 0.0)))
    grid = np.linspace(0.0, S, 400)
    total = ce.metrics.resultant_force(np.broadcast_to(grid, (3, 400)), td.f_body)  # (n, 2) N
    expected = np.nansum(np.where(np.isfinite(s)[..., None], F, 0.0), axis=1)
    # exact up to the Gaussian tails cut off at the base and the tip (>= 3.3 sigma away here:
    # < 5e-4 of each force) and Simpson's error on 400 points
    np.testing.assert_allclose(total, expected, rtol=0, atol=5e-4 * np.abs(F).max())
    assert td.f_body.shape == (3, 400, 2)


def test_load_recorded_world_forces_match_the_simulated_profile(tmp_path) -> None:
    path = ex.simulate_recorded(
        tmp_path / "w.npz",
        n=4,
        modulus_factor=1.0,
        offset=(0, 0, 0),
        marker_noise=0.0,
        frame="world",
        seed=3,
    )
    td = ex.load_recorded(path, robot=ce.load_robot("paper_2tube"), c=1000.0)
    with np.load(path) as z:
        f_true = z["f_body"]
        assert z["forces"].shape[2] == 3
    err = ce.metrics.profile_error(td.f_body, f_true)
    assert float(err.max()) < 1e-3 * float(np.abs(f_true).max())


def test_load_recorded_rejects_bad_files(tmp_path) -> None:
    robot = ce.load_robot("paper_2tube")
    with pytest.raises(ce.DataFileError, match="does not exist"):
        ex.load_recorded(tmp_path / "none.npz", robot=robot)
    np.savez(tmp_path / "a.npz", markers=np.zeros((2, 12, 3)), q=np.zeros((2, 4)))
    with pytest.raises(ce.DataFileError, match="forces"):
        ex.load_recorded(tmp_path / "a.npz", robot=robot)
    np.savez(
        tmp_path / "b.npz",
        markers=np.zeros((2, 12, 3)),
        q=np.zeros((2, 4)),
        forces=np.zeros((2, 1, 2)),
        s_forces=np.array([[0.05], [0.5]]),
    )
    with pytest.raises(ce.MeasurementError, match="s_forces"):
        ex.load_recorded(tmp_path / "b.npz", robot=robot)
    np.savez(
        tmp_path / "c.npz",
        markers=np.zeros((2, 12, 3)),
        q=np.zeros((2, 3)),
        forces=np.zeros((2, 1, 2)),
        s_forces=np.full((2, 1), 0.05),
    )
    with pytest.raises(ce.MeasurementError, match="q must"):
        ex.load_recorded(tmp_path / "c.npz", robot=robot)


# ------------------------------------------------------------------------------ adaptation
def test_adapt_adds_one_frozen_cascade_and_reports_held_out_errors(
    tiny_model, tmp_path, capsys
) -> None:
    res, _ = tiny_model
    rec = ex.simulate_recorded(tmp_path / "rec.npz", n=20, seed=5)
    argv = [
        "adapt",
        "--checkpoint",
        str(res.checkpoint),
        "--recorded",
        str(rec),
        "--out",
        str(tmp_path / "ad.safetensors"),
    ]
    assert _run(argv) == 0
    text = capsys.readouterr().out
    assert "8 to adapt, 12 held out" in text
    before = res.model
    after = learn.load_checkpoint(tmp_path / "ad.safetensors")
    assert after.n_cascades == before.n_cascades + 1
    for k in range(before.n_cascades):
        for a, b in zip(before.net.cascades[k].parameters(), after.net.cascades[k].parameters()):
            assert np.array_equal(a.detach().numpy(), b.detach().numpy())
    meta = learn.read_checkpoint_metadata(tmp_path / "ad.safetensors")
    assert meta["training"]["adaptation"]["n_test"] == 12


def test_simulate_recorded_applies_the_gap(tmp_path) -> None:
    kw = {"n": 5, "marker_noise": 0.0, "seed": 9}
    a = np.load(ex.simulate_recorded(tmp_path / "a.npz", offset=(0, 0, 0), **kw))
    b = np.load(ex.simulate_recorded(tmp_path / "b.npz", offset=(5e-4, 0, 0), **kw))
    np.testing.assert_allclose(
        b["markers"] - a["markers"], np.broadcast_to([5e-4, 0, 0], (5, 12, 3)), atol=1e-12
    )
    stiff = np.load(
        ex.simulate_recorded(tmp_path / "c.npz", offset=(0, 0, 0), modulus_factor=1.0, **kw)
    )
    # same loads, softer robot: the forces agree, the shapes do not
    np.testing.assert_array_equal(stiff["forces"], a["forces"])
    assert np.abs(stiff["markers"] - a["markers"]).max() > 1e-4


def test_adapt_rejects_mlp_and_bad_fraction(tmp_path) -> None:
    ds = ce.generate_dataset("paper_2tube", "scenario2", n=10, progress=False)
    res = ex.train_model(
        [ds], model="mlp", network=TINY_NET, training=TINY_TRAIN, out=tmp_path / "mlp"
    )
    rec = ex.simulate_recorded(tmp_path / "rec.npz", n=6)
    with pytest.raises(ce.CheckpointMismatchError, match="MLP"):
        ex.adapt_checkpoint(res.checkpoint, rec)
    with pytest.raises(ce.ConfigurationError, match="fraction"):
        ex.adapt_checkpoint(res.checkpoint, rec, fraction=1.5)


def test_saved_table_models_state_their_training_domain(tmp_path) -> None:
    """A Table III model knows its scenario, so the estimator flags configurations outside it."""
    models = tmp_path / "m"
    ex.table_scenarios(
        scenarios=("scenario2",), peaks=(1,), methods=("DDCA-transfer-opt",),
        encodings=("deflection",), save_models=models, n=20, data_dir=tmp_path,
        network=TINY_NET, training=TINY_TRAIN,
    )  # fmt: skip
    est = ce.Estimator.load(models / "scenario2_N1_ddca-transfer-opt-deflection.safetensors",
                            mode="ddca")  # fmt: skip
    q = ce.Configuration(alpha=(0.2, 2.5), beta=(0.0, 0.0))  # scenario 2: alpha < pi/2
    S = est.robot.length(q)
    markers = ce.solve_shape(est.robot, q).position(S * np.arange(1, 13) / 12)
    r = est.estimate(markers, q)
    assert any("alpha[1]" in m for m in r.extra["extrapolation"])
