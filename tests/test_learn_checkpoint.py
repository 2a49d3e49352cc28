"""learn.checkpoint: safetensors + JSON metadata round trips, mismatches, corrupt files."""

from __future__ import annotations

import json
import struct
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import safetensors.torch
import torch

import ctcr_est as ce
from ctcr_est.errors import CheckpointMismatchError, DataFileError
from learn import (
    FORMAT_VERSION,
    ForceModel,
    NetworkOptions,
    TrainingData,
    TrainingOptions,
    adapt,
    load_checkpoint,
    read_checkpoint_metadata,
    save_checkpoint,
    train_ddca,
    train_mlp,
)

K = 5


def make_data(n: int, seed: int, world: bool = False) -> TrainingData:
    """A smooth random map from Gaussian-bump profiles to markers (no solver)."""
    rng = np.random.default_rng(seed)
    q = np.concatenate([rng.uniform(0.0, 1.5, (n, 2)), rng.uniform(-0.01, 0.0, (n, 2))], 1)
    s = np.linspace(0.0, 1.0, 50)
    amp = rng.uniform(-1.0, 1.0, (n, 1, 2))
    mu = rng.uniform(0.2, 1.0, (n, 1))
    f = (
        amp[:, :, None, :] * np.exp(-30.0 * (s[None, None, :, None] - mu[:, :, None, None]) ** 2)
    ).sum(1)
    A = np.random.default_rng(99).normal(size=(6, 3 * K))
    latent = np.concatenate([f.mean(1), (f * s[None, :, None]).mean(1), np.cos(q[:, :2])], 1)
    t = np.linspace(0.0, 1.0, K + 1)[1:]
    markers = 0.05 * np.tanh(latent @ A).reshape(n, K, 3) + np.stack([0 * t, 0 * t, t], -1)
    f_world = np.concatenate([f, np.zeros_like(f[..., :1])], -1) if world else None
    return TrainingData(markers, q, f, f_world=f_world, name="synthetic")


OPTS = TrainingOptions(max_epochs=8, batch_size=32, progress=False, num_threads=1)


@pytest.fixture(scope="module")
def robot() -> ce.Robot:
    return ce.load_robot("paper_2tube")


@pytest.fixture(scope="module")
def ddca(robot: ce.Robot) -> ForceModel:
    return train_ddca(
        [make_data(120, 1), make_data(120, 2)],
        robot=robot,
        mode="transfer_opt",
        network=NetworkOptions(hidden=24, max_cascades=2),
        training=OPTS,
        marker_layout={"K": K, "rule": "uniform", "s": [0.02, 0.04, 0.06, 0.08, 0.1]},
        scenario={"name": "scenario1", "peaks": [1, 2]},
    )


def _assert_same_outputs(a: ForceModel, b: ForceModel, data: TrainingData) -> None:
    pa = a.predict_all(data.markers, data.q)
    pb = b.predict_all(data.markers, data.q)
    assert pa.shape == pb.shape
    np.testing.assert_array_equal(pa, pb)
    np.testing.assert_array_equal(
        a.predictor()(data.markers[0], data.q[0]), b.predictor()(data.markers[0], data.q[0])
    )


def test_ddca_round_trip_is_exact(ddca: ForceModel, robot: ce.Robot, tmp_path: Path) -> None:
    path = save_checkpoint(ddca, tmp_path / "model")
    assert path.name == "model.safetensors"
    assert [p.name for p in tmp_path.iterdir()] == ["model.safetensors"]  # no temp files left
    back = load_checkpoint(path, robot=robot, marker_layout=ddca.marker_layout)
    _assert_same_outputs(ddca, back, make_data(20, 7))
    assert back.kind == "ddca" and back.n_cascades == ddca.n_cascades
    assert back.network == ddca.network
    assert back.scenario == {"name": "scenario1", "peaks": [1, 2]}
    assert back.robot.hash == robot.hash and back.robot.name == robot.name
    np.testing.assert_array_equal(back.residual_cov, ddca.residual_cov)
    np.testing.assert_array_equal(back.norm.x_std, ddca.norm.x_std)
    assert back.norm.y_scale == ddca.norm.y_scale
    assert len(back.history) == len(ddca.history)
    assert back.history[0]["train_loss"] == ddca.history[0]["train_loss"]


def test_metadata_contents(ddca: ForceModel, robot: ce.Robot, tmp_path: Path) -> None:
    path = save_checkpoint(ddca, tmp_path / "m.safetensors")
    meta = read_checkpoint_metadata(path)
    assert meta["format_version"] == FORMAT_VERSION
    arch = meta["architecture"]
    assert arch["kind"] == "ddca" and arch["n_cascades"] == ddca.n_cascades
    assert arch["hidden_sizes"] == [24] * ddca.n_cascades
    assert arch["cascade_inputs"] == [arch["n_inputs"] + 100 * k for k in range(ddca.n_cascades)]
    assert (arch["n_outputs"], arch["encoding"], arch["target_frame"]) == (100, "raw", "body")
    assert meta["robot"]["hash"] == robot.hash
    assert meta["robot"]["config"] == robot.to_dict()
    assert meta["marker_layout"]["K"] == K
    assert {"torch", "numpy", "ctcr_est", "safetensors"} <= set(meta["versions"])
    assert meta["training"]["mode"] == "transfer_opt"
    cov = ddca.residual_cov
    assert cov.shape == (ddca.n_cascades, 100, 100)
    np.testing.assert_allclose(cov, np.swapaxes(cov, 1, 2))
    assert (np.linalg.eigvalsh(cov) > -1e-10).all()


def test_mlp_float64_invariant_world_round_trip(robot: ce.Robot, tmp_path: Path) -> None:
    data = make_data(80, 3, world=True)
    net = NetworkOptions(hidden=16, encoding="invariant", target_frame="world", dtype="float64")
    mlp = train_mlp(data, robot=robot, depth=2, network=net, training=OPTS)
    back = load_checkpoint(save_checkpoint(mlp, tmp_path / "mlp"), robot=robot)
    assert back.kind == "mlp" and back.net.depth == 2
    assert next(back.net.parameters()).dtype == torch.float64
    _assert_same_outputs(mlp, back, make_data(10, 4, world=True))
    assert back.predict(data.markers[:2], data.q[:2]).shape == (2, 50, 3)


def test_adapted_model_round_trip(ddca: ForceModel, tmp_path: Path) -> None:
    adapted = adapt(ddca, make_data(30, 11), training=OPTS)
    back = load_checkpoint(save_checkpoint(adapted, tmp_path / "a"))
    _assert_same_outputs(adapted, back, make_data(10, 12))
    assert back.n_cascades == ddca.n_cascades + 1


def test_other_robot_is_a_mismatch(ddca: ForceModel, tmp_path: Path) -> None:
    path = save_checkpoint(ddca, tmp_path / "m")
    other = ce.load_robot("nitinol_3tube")
    with pytest.raises(CheckpointMismatchError, match=rf"{ddca.robot.hash}.*{other.hash}"):
        load_checkpoint(path, robot=other)
    renamed = ce.Robot(tubes=ddca.robot.tubes, name="renamed")  # same tubes, other name: fine
    assert load_checkpoint(path, robot=renamed).n_cascades == ddca.n_cascades
    t0 = ddca.robot.tubes[0]
    stiffer = ce.Robot(
        tubes=(ce.Tube(**{**t0.to_dict(), "E": 2 * t0.E}), *ddca.robot.tubes[1:]), name="x"
    )
    with pytest.raises(CheckpointMismatchError, match="robot"):
        load_checkpoint(path, robot=stiffer)


def test_other_marker_layout_is_a_mismatch(ddca: ForceModel, tmp_path: Path) -> None:
    path = save_checkpoint(ddca, tmp_path / "m")
    assert load_checkpoint(path, marker_layout=K).n_markers == K
    with pytest.raises(CheckpointMismatchError, match="K=5.*K=12"):
        load_checkpoint(path, marker_layout=12)
    moved = {**ddca.marker_layout, "s": [0.02, 0.04, 0.06, 0.08, 0.11]}
    with pytest.raises(CheckpointMismatchError, match="'s'"):
        load_checkpoint(path, marker_layout=moved)
    with pytest.raises(CheckpointMismatchError, match="'rule'"):
        load_checkpoint(path, marker_layout={"K": K, "rule": "custom", "s": moved["s"]})


def test_truncated_and_corrupt_files_are_data_file_errors(ddca: ForceModel, tmp_path: Path) -> None:
    path = save_checkpoint(ddca, tmp_path / "m")
    data = path.read_bytes()
    cases = {
        "truncated_body": data[: len(data) - 100],
        "truncated_header": data[:200],
        "tiny": data[:5],
        "empty": b"",
        "garbage": b"\x00" * 64 + b"not a checkpoint",
    }
    for name, blob in cases.items():
        bad = tmp_path / f"{name}.safetensors"
        bad.write_bytes(blob)
        with pytest.raises(DataFileError):
            load_checkpoint(bad)
    with pytest.raises(DataFileError, match="does not exist"):
        load_checkpoint(tmp_path / "nope.safetensors")


def _rewrite(
    path: Path,
    out: Path,
    edit_meta: Callable[[dict], None] | None = None,
    edit_tensors: Callable[[dict], None] | None = None,
) -> Path:
    tensors = safetensors.torch.load(path.read_bytes())
    meta = read_checkpoint_metadata(path)
    if edit_meta:
        edit_meta(meta)
    if edit_tensors:
        edit_tensors(tensors)
    out.write_bytes(safetensors.torch.save(tensors, metadata={"ctcr_est": json.dumps(meta)}))
    return out


def test_format_version_and_inconsistent_content(ddca: ForceModel, tmp_path: Path) -> None:
    path = save_checkpoint(ddca, tmp_path / "m")
    newer = _rewrite(path, tmp_path / "v2.safetensors", lambda m: m.update(format_version=2))
    with pytest.raises(CheckpointMismatchError, match="format_version 2"):
        load_checkpoint(newer)
    other = _rewrite(path, tmp_path / "fmt.safetensors", lambda m: m.update(format="x"))
    with pytest.raises(CheckpointMismatchError, match="format"):
        load_checkpoint(other)

    def drop_weight(t: dict) -> None:
        del t["net.cascades.0.out.bias"]

    missing = _rewrite(path, tmp_path / "w.safetensors", edit_tensors=drop_weight)
    with pytest.raises(DataFileError, match="architecture"):
        load_checkpoint(missing)

    def bad_hash(m: dict) -> None:
        m["robot"]["hash"] = "0" * 16

    with pytest.raises(DataFileError, match="hash"):
        load_checkpoint(_rewrite(path, tmp_path / "h.safetensors", bad_hash))


def test_no_pickle_is_involved(
    ddca: ForceModel, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = save_checkpoint(ddca, tmp_path / "m")
    (n,) = struct.unpack("<Q", path.read_bytes()[:8])
    header = json.loads(path.read_bytes()[8 : 8 + n])
    assert "ctcr_est" in header["__metadata__"]

    def refuse(*args: object, **kwargs: object) -> None:
        raise AssertionError("torch.load must not be used")

    monkeypatch.setattr(torch, "load", refuse)
    monkeypatch.setattr("pickle.loads", refuse)
    assert load_checkpoint(path).n_cascades == ddca.n_cascades
