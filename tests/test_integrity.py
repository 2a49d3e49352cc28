"""Integrity of checkpoints and dataset shards (issue #15, items 8 and 9).

A bad file is a ``DataFileError`` whose message names the file, the field and what was found;
a file changed after it was written fails its content hash. Files written before the hashes
existed load with a warning and can be sealed.

Two kinds of rewritten file appear below. "Resealed": the content is edited and the digests are
recomputed, as a faulty writer would produce, so that only the check under test can catch it.
"Edited in place": the digests are left as they were, as after a change on disk.
"""

from __future__ import annotations

import hashlib
import json
import logging
import shutil
import struct
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import safetensors.torch
import torch

import ctcr_est as ce
import learn
from ctcr_est.dataset import FIELDS, generate_dataset, load_dataset, seal_dataset
from ctcr_est.errors import ConfigurationError, DataFileError
from learn.checkpoint import _sealed_header, seal_checkpoint  # noqa: E402

SHIPPED = Path(ce.__file__).resolve().parent / "data" / "paper_2tube_ddca.safetensors"


# ---------------------------------------------------------------------------- checkpoints
def _parts(path: Path) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    data = path.read_bytes()
    (n,) = struct.unpack("<Q", data[:8])
    text = json.loads(data[8 : 8 + n])["__metadata__"]["ctcr_est"]
    return safetensors.torch.load(data), json.loads(text)


def _rewrite(
    src: Path,
    out: Path,
    tensors: Callable[[dict[str, torch.Tensor]], None] | None = None,
    meta: Callable[[dict[str, Any]], None] | None = None,
    reseal: bool = True,
) -> Path:
    """``src`` with ``tensors`` and ``meta`` edited; the digests recomputed when ``reseal``."""
    t, m = _parts(src)
    if tensors:
        tensors(t)
    if meta:
        meta(m)
    text = json.dumps(m)
    if reseal:
        text = _sealed_header(text, t)
    out.write_bytes(safetensors.torch.save(t, metadata={"ctcr_est": text}))
    return out


def _set(name: str, index: tuple[int, ...], value: float) -> Callable[[dict], None]:
    def edit(t: dict[str, torch.Tensor]) -> None:
        t[name][index] = value

    return edit


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A copy of the shipped model (DDCA, uncertainty head, kinematics table) in tmp."""
    out = tmp_path_factory.mktemp("ckpt") / "model.safetensors"
    shutil.copyfile(SHIPPED, out)
    return out


def test_shipped_checkpoint_is_sealed_and_loads_without_warning(
    caplog: pytest.LogCaptureFixture,
) -> None:
    _, meta = _parts(SHIPPED)
    assert meta["integrity"]["algorithm"] == "sha256"
    with caplog.at_level(logging.WARNING):
        learn.load_checkpoint(SHIPPED)
    assert caplog.records == []


def test_saved_checkpoint_records_its_content_hash(ckpt: Path, tmp_path: Path) -> None:
    model = learn.load_checkpoint(ckpt)
    path = learn.save_checkpoint(model, tmp_path / "again")
    tensors, meta = _parts(path)
    assert set(meta["integrity"]) == {"algorithm", "tensors", "metadata"}
    # the digest covers every tensor: recomputed independently from the file's own tensors
    h = hashlib.sha256()
    for name in sorted(tensors):
        t = tensors[name].contiguous()
        h.update(json.dumps([name, str(t.dtype)[6:], list(t.shape)]).encode() + b"\0")
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    assert meta["integrity"]["tensors"] == h.hexdigest()
    learn.load_checkpoint(path)


def test_checkpoint_with_nan_weight_is_refused(ckpt: Path, tmp_path: Path) -> None:
    bad = _rewrite(
        ckpt, tmp_path / "w.safetensors", _set("net.cascades.1.hidden.weight", (3, 7), np.nan)
    )
    with pytest.raises(
        DataFileError, match=r"w\.safetensors.*'net\.cascades\.1\.hidden\.weight'.*1 non-finite"
    ):
        learn.load_checkpoint(bad)


@pytest.mark.parametrize(
    "name, index",
    [("residual.cov", (2, 5, 5)), ("residual.mean", (0, 9))],
)
def test_checkpoint_with_nan_residual_statistics_is_refused(
    ckpt: Path, tmp_path: Path, name: str, index: tuple[int, ...]
) -> None:
    bad = _rewrite(ckpt, tmp_path / "r.safetensors", _set(name, index, np.nan))
    with pytest.raises(DataFileError, match=rf"r\.safetensors.*'{name}'.*non-finite"):
        learn.load_checkpoint(bad)


@pytest.mark.parametrize(
    "name, index",
    [("uncertainty.out.weight", (1, 1)), ("kinematics.values", (0, 0, 0, 0))],
)
def test_checkpoint_with_inf_in_head_or_kinematics_table_is_refused(
    ckpt: Path, tmp_path: Path, name: str, index: tuple[int, ...]
) -> None:
    bad = _rewrite(ckpt, tmp_path / "h.safetensors", _set(name, index, np.inf))
    with pytest.raises(DataFileError, match=rf"'{name}'.*non-finite"):
        learn.load_checkpoint(bad)


def test_checkpoint_weights_scaled_after_save_fail_the_hash(ckpt: Path, tmp_path: Path) -> None:
    def scale(t: dict[str, torch.Tensor]) -> None:
        t["net.cascades.0.out.weight"] *= 1000.0

    bad = _rewrite(ckpt, tmp_path / "s.safetensors", scale, reseal=False)
    with pytest.raises(DataFileError, match=r"s\.safetensors.*tensors hash.*modified or corrupted"):
        learn.load_checkpoint(bad)


def test_checkpoint_header_edited_after_save_fails_the_hash(ckpt: Path, tmp_path: Path) -> None:
    def edit(m: dict[str, Any]) -> None:
        m["normalization"]["y_scale"] *= 2.0

    bad = _rewrite(ckpt, tmp_path / "m.safetensors", meta=edit, reseal=False)
    with pytest.raises(DataFileError, match=r"metadata hash.*modified or corrupted"):
        learn.load_checkpoint(bad)


def test_checkpoint_with_malformed_integrity_record_is_refused(ckpt: Path, tmp_path: Path) -> None:
    bad = _rewrite(
        ckpt, tmp_path / "i.safetensors", meta=lambda m: m.update(integrity="x"), reseal=False
    )
    with pytest.raises(DataFileError, match=r"'integrity' is 'x'"):
        learn.load_checkpoint(bad)


def test_checkpoint_statistics_of_wrong_shape_are_refused(ckpt: Path, tmp_path: Path) -> None:
    def grow(t: dict[str, torch.Tensor]) -> None:
        t["norm.x_std"] = torch.cat([t["norm.x_std"], torch.ones(1, dtype=torch.float64)])

    bad = _rewrite(ckpt, tmp_path / "x.safetensors", grow)
    with pytest.raises(DataFileError, match=r"'norm\.x_std' has shape \(53,\).*\(52,\)"):
        learn.load_checkpoint(bad)


def test_checkpoint_with_zero_input_std_is_refused(ckpt: Path, tmp_path: Path) -> None:
    bad = _rewrite(ckpt, tmp_path / "z.safetensors", _set("norm.x_std", (4,), 0.0))
    with pytest.raises(DataFileError, match=r"'norm\.x_std' holds 1 value\(s\) <= 0"):
        learn.load_checkpoint(bad)


def test_checkpoint_weight_of_another_dtype_is_refused(ckpt: Path, tmp_path: Path) -> None:
    def widen(t: dict[str, torch.Tensor]) -> None:
        t["net.cascades.0.out.bias"] = t["net.cascades.0.out.bias"].double()

    bad = _rewrite(ckpt, tmp_path / "d.safetensors", widen)
    with pytest.raises(DataFileError, match=r"'net\.cascades\.0\.out\.bias' is torch\.float64"):
        learn.load_checkpoint(bad)


def test_checkpoint_with_undescribed_tensor_is_refused(ckpt: Path, tmp_path: Path) -> None:
    bad = _rewrite(ckpt, tmp_path / "u.safetensors", lambda t: t.update(extra=torch.zeros(3)))
    with pytest.raises(DataFileError, match=r"does not describe.*'extra'"):
        learn.load_checkpoint(bad)


def test_checkpoint_header_counts_that_contradict_the_weights_are_refused(
    ckpt: Path, tmp_path: Path
) -> None:
    def fewer(m: dict[str, Any]) -> None:
        m["architecture"]["n_cascades"] = 3

    bad = _rewrite(ckpt, tmp_path / "c.safetensors", meta=fewer)
    with pytest.raises(DataFileError, match=r"n_cascades = 3.*4 cascade"):
        learn.load_checkpoint(bad)
    bad = _rewrite(ckpt, tmp_path / "k.safetensors", meta=lambda m: m["marker_layout"].update(K=11))
    with pytest.raises(DataFileError, match=r"marker_layout K = 11.*n_markers = 12"):
        learn.load_checkpoint(bad)


def test_checkpoint_without_hash_loads_with_a_warning(
    ckpt: Path, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    old = _rewrite(
        ckpt, tmp_path / "old.safetensors", meta=lambda m: m.pop("integrity"), reseal=False
    )
    with caplog.at_level(logging.WARNING, logger="learn.checkpoint"):
        model = learn.load_checkpoint(old)
    assert "without content digests" in caplog.text and "old.safetensors" in caplog.text
    assert model.n_cascades == 4
    # old files get the same finiteness checks
    nan = _rewrite(
        old, tmp_path / "oldnan.safetensors", _set("residual.cov", (0, 0, 0), np.nan), reseal=False
    )
    with pytest.raises(DataFileError, match="'residual.cov'.*non-finite"):
        learn.load_checkpoint(nan)


def test_seal_checkpoint_adds_the_hash_and_changes_nothing_else(
    ckpt: Path, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    old = _rewrite(
        ckpt, tmp_path / "old.safetensors", meta=lambda m: m.pop("integrity"), reseal=False
    )
    seal_checkpoint(old)
    (t0, m0), (t1, m1) = _parts(ckpt), _parts(old)
    assert m1 == m0  # the same digests as the shipped file: the same content
    assert t1.keys() == t0.keys() and all(torch.equal(t0[k], t1[k]) for k in t0)
    with caplog.at_level(logging.WARNING):
        learn.load_checkpoint(old)
    assert caplog.records == []


def test_save_checkpoint_refuses_a_model_with_nan(ckpt: Path, tmp_path: Path) -> None:
    model = learn.load_checkpoint(ckpt)
    model.residual_mean[1, 3] = np.nan
    with pytest.raises(ConfigurationError, match=r"'residual\.mean' holds 1 non-finite"):
        learn.save_checkpoint(model, tmp_path / "nan")
    assert not (tmp_path / "nan.safetensors").exists()


# ---------------------------------------------------------------------------- datasets
@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Four samples of scenario1 in two shards, written once."""
    out = tmp_path_factory.mktemp("ds") / "ds"
    generate_dataset(
        "paper_2tube", "scenario1", n=4, shard_size=2, method="collocation",
        progress=False, out=out,
    )  # fmt: skip
    return out


@pytest.fixture
def ds(dataset: Path, tmp_path: Path) -> Path:
    """A fresh copy of the dataset, to damage."""
    return Path(shutil.copytree(dataset, tmp_path / "ds"))


def _manifest(folder: Path) -> dict[str, Any]:
    return json.loads((folder / "manifest.json").read_text())


def _edit_manifest(folder: Path, edit: Callable[[dict[str, Any]], object]) -> None:
    """Apply ``edit`` to the manifest in place (its return value is ignored)."""
    meta = _manifest(folder)
    edit(meta)
    (folder / "manifest.json").write_text(json.dumps(meta))


def _strip_hashes(folder: Path) -> None:
    """Make the dataset look like one written before shard hashes existed."""
    _edit_manifest(folder, lambda m: [s.pop("sha256") for s in m["shards"]])


def _edit_shard(
    folder: Path, edit: Callable[[dict[str, np.ndarray]], None], reseal: bool = True, i: int = 1
) -> Path:
    """Rewrite shard ``i`` with ``edit`` applied; record its new sha256 when ``reseal``."""
    entry = _manifest(folder)["shards"][i]
    path = folder / entry["file"]
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    edit(arrays)
    np.savez_compressed(path, **arrays)
    if reseal:
        digest = hashlib.sha256(path.read_bytes()).hexdigest()
        _edit_manifest(folder, lambda m: m["shards"][i].update(sha256=digest))
    return path


def test_generated_dataset_records_a_hash_per_shard(
    dataset: Path, caplog: pytest.LogCaptureFixture
) -> None:
    shards = _manifest(dataset)["shards"]
    assert len(shards) == 2
    for s in shards:
        assert s["sha256"] == hashlib.sha256((dataset / s["file"]).read_bytes()).hexdigest()
    with caplog.at_level(logging.WARNING):
        assert len(load_dataset(dataset)) == 4
    assert caplog.records == []


def test_manifest_that_is_a_list_is_refused(ds: Path) -> None:
    (ds / "manifest.json").write_text("[]")
    with pytest.raises(DataFileError, match=r"manifest\.json' is \[\] \(list\), not a JSON object"):
        load_dataset(ds)


def test_manifest_shards_that_is_a_string_is_refused(ds: Path) -> None:
    _edit_manifest(ds, lambda m: m.update(shards="x"))
    with pytest.raises(DataFileError, match=r"manifest\.json'.*'shards' is 'x' \(str\)"):
        load_dataset(ds)


def test_manifest_shard_count_of_wrong_type_is_refused(ds: Path) -> None:
    _edit_manifest(ds, lambda m: m["shards"][0].update(n_ok="2"))
    with pytest.raises(DataFileError, match=r"shards\[0\]\.n_ok is '2' \(str\)"):
        load_dataset(ds)


def test_manifest_shard_outside_the_folder_is_refused(ds: Path) -> None:
    _edit_manifest(ds, lambda m: m["shards"][0].update(file="../other/shard.npz"))
    with pytest.raises(DataFileError, match=r"shards\[0\]\.file is '\.\./other/shard\.npz'"):
        load_dataset(ds)


def test_manifest_whose_shards_do_not_cover_the_samples_is_refused(ds: Path) -> None:
    _edit_manifest(ds, lambda m: m["shards"].pop(1))
    with pytest.raises(DataFileError, match=r"cover samples \[\(0, 2\)\].*not 0\.\.3"):
        load_dataset(ds)


def test_manifest_robot_hash_that_differs_is_refused(ds: Path) -> None:
    _edit_manifest(ds, lambda m: m.update(robot_hash="0" * 16))
    with pytest.raises(DataFileError, match=r"'robot_hash' is '0000000000000000'"):
        load_dataset(ds)


def test_shard_with_another_marker_count_is_refused(ds: Path) -> None:
    def five(a: dict[str, np.ndarray]) -> None:
        for k in ("markers", "markers_clean", "s_markers"):
            a[k] = a[k][:, :5]

    path = _edit_shard(ds, five)
    with pytest.raises(
        DataFileError,
        match=rf"{path.name}.*s_markers has shape \(2, 5\), expected \(2, 12\).*K = 12 markers",
    ):
        load_dataset(ds)


def test_shard_q_rows_fewer_than_markers_is_refused(ds: Path) -> None:
    path = _edit_shard(ds, lambda a: a.update(q=a["q"][:1]))
    with pytest.raises(
        DataFileError, match=rf"{path.name}.*q has shape \(1, 4\), expected \(2, 4\)"
    ):
        load_dataset(ds)


def test_shard_q_of_another_width_is_refused(ds: Path) -> None:
    path = _edit_shard(ds, lambda a: a.update(q=a["q"][:, :3]))
    with pytest.raises(
        DataFileError, match=rf"{path.name}.*q has shape \(2, 3\), expected \(2, 4\)"
    ):
        load_dataset(ds)


def test_shard_with_nan_f_body_is_refused(ds: Path) -> None:
    def nan(a: dict[str, np.ndarray]) -> None:
        a["f_body"][1, 7, 0] = np.nan

    path = _edit_shard(ds, nan)
    with pytest.raises(DataFileError, match=rf"{path.name}.*f_body holds non-finite.*sample 3"):
        load_dataset(ds)


def test_shard_scaled_after_write_fails_its_hash(ds: Path) -> None:
    path = _edit_shard(ds, lambda a: a.update(f_body=1000.0 * a["f_body"]), reseal=False)
    with pytest.raises(DataFileError, match=rf"{path.name}.*sha256.*modified after it was written"):
        load_dataset(ds)


def test_shard_sample_numbers_out_of_its_range_are_refused(ds: Path) -> None:
    path = _edit_shard(ds, lambda a: a.update(index=a["index"] - 2))
    with pytest.raises(DataFileError, match=rf"{path.name}.*sample numbers.*not 2\.\.3"):
        load_dataset(ds)


def test_shard_with_missing_marker_rows_loads(ds: Path) -> None:
    def hide(a: dict[str, np.ndarray]) -> None:
        a["markers"][0, 4] = np.nan  # a dropout: the whole row

    _edit_shard(ds, hide)
    assert np.isnan(load_dataset(ds).markers[2, 4]).all()


def test_shard_with_partly_nan_marker_row_is_refused(ds: Path) -> None:
    def half(a: dict[str, np.ndarray]) -> None:
        a["markers"][0, 4, 1] = np.nan

    _edit_shard(ds, half)
    with pytest.raises(DataFileError, match=r"markers has marker rows with some but not all"):
        load_dataset(ds)


def test_dataset_without_hashes_loads_with_a_warning(
    ds: Path, dataset: Path, caplog: pytest.LogCaptureFixture
) -> None:
    _strip_hashes(ds)
    with caplog.at_level(logging.WARNING, logger="ctcr_est.dataset"):
        old = load_dataset(ds)
    assert "2 of 2 shard(s) have no recorded sha256" in caplog.text
    new = load_dataset(dataset)
    for name in FIELDS:
        np.testing.assert_array_equal(getattr(old, name), getattr(new, name))
    # old datasets get the same content checks
    _edit_shard(ds, lambda a: a["f_world"].__setitem__((0, 0, 0), np.inf), reseal=False)
    with pytest.raises(DataFileError, match="f_world holds non-finite"):
        load_dataset(ds)


def test_seal_dataset_records_the_hashes(
    ds: Path, dataset: Path, caplog: pytest.LogCaptureFixture
) -> None:
    _strip_hashes(ds)
    seal_dataset(ds)
    assert _manifest(ds) == _manifest(dataset)
    with caplog.at_level(logging.WARNING):
        load_dataset(ds)
    assert caplog.records == []


def test_rerun_recomputes_a_shard_that_fails_its_hash(ds: Path, dataset: Path) -> None:
    path = _edit_shard(ds, lambda a: a.update(f_body=1000.0 * a["f_body"]), reseal=False)
    first = (ds / "shards" / "shard-0000000-0000002.npz").stat().st_mtime_ns
    generate_dataset(
        "paper_2tube", "scenario1", n=4, shard_size=2, method="collocation",
        progress=False, out=ds,
    )  # fmt: skip
    assert (ds / "shards" / "shard-0000000-0000002.npz").stat().st_mtime_ns == first
    assert path.read_bytes() == (dataset / "shards" / path.name).read_bytes()
    a, b = load_dataset(ds), load_dataset(dataset)
    np.testing.assert_array_equal(a.f_body, b.f_body)
