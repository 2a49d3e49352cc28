"""The shipped default model ctcr_est/data/paper_2tube_ddca.safetensors."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

import ctcr_est as ce
import learn
from ctcr_est import experiments as ex

SHIPPED = Path(ce.__file__).resolve().parent / "data" / "paper_2tube_ddca.safetensors"
CONFIG = (
    Path(__file__).resolve().parent.parent / "configs" / "training" / "paper_2tube_default.toml"
)


def test_shipped_checkpoint_loads_for_the_paper_robot() -> None:
    robot = ce.load_robot("paper_2tube")
    model = learn.load_checkpoint(SHIPPED, robot=robot, marker_layout=12)
    assert model.kind == "ddca" and model.network.encoding == "masked"
    assert model.robot.hash == robot.hash
    assert SHIPPED.stat().st_size < 20e6
    meta = learn.read_checkpoint_metadata(SHIPPED)
    assert meta["robot"]["hash"] == robot.hash
    cfg = ex.load_train_config(CONFIG)
    # the config that reproduces it: datasets and options as stored
    trained_on = [(d["scenario"], d["n"], d["seed"]) for d in model.scenario["datasets"]]
    assert [(sc, seed) for sc, _, seed in trained_on] == [
        (Path(s.scenario).stem, s.seed) for s in cfg.datasets
    ]
    assert sum(n for _, n, _ in trained_on) >= 0.999 * sum(s.n for s in cfg.datasets)
    # the training domain, the uncertainty head and the kinematics table travel with it
    dom = meta["domain"]
    assert dom["alpha_range"] == [0.0, pytest.approx(2 * math.pi)]
    assert dom["retraction_max"] == 0.5 and dom["directions"] == "d1d2"
    assert dom["n_peaks"] == [1, 3] and dom["max_missing"] == 3
    assert model.uncertainty is not None and model.kinematics_table is not None
    # options added since the checkpoint was written take their (compatible) defaults
    assert learn.NetworkOptions.from_dict(meta["network"]) == cfg.network
    assert [t["n"] for t in meta["training"]["test"]] == [s.n for s in cfg.tests]


def test_shipped_checkpoint_accuracy_on_fresh_held_out_data(tmp_path) -> None:
    """Re-evaluate on 100 new samples per peak count (seeds in no stored dataset).

    Tolerance: the recorded mean (over n_rec test samples) and the new mean (over 100) are
    independent estimates of the same expected error; their difference has standard deviation
    ``std * sqrt(1/100 + 1/n_rec)`` with ``std`` the recorded per-sample spread. We allow 4 of
    them (a two-sided 4-sigma band: a false alarm about once in 16,000 runs per peak count).
    """
    model = learn.load_checkpoint(SHIPPED, robot=ce.load_robot("paper_2tube"))
    recorded = learn.read_checkpoint_metadata(SHIPPED)["training"]["test"]
    cfg = ex.load_train_config(CONFIG)
    used = {s.seed for s in (*cfg.datasets, *cfg.tests)}
    for spec, rec in zip(cfg.tests, recorded):
        seed = spec.seed + 100
        assert seed not in used
        fresh = ex.DatasetSpec(spec.scenario, spec.n_peaks, 100, spec.marker_noise, seed)
        ds = ex.dataset_for(fresh, "paper_2tube")
        err, _, per = ex.test_error(model, ds)
        tol = 4.0 * rec["std"] * math.sqrt(1.0 / per.shape[0] + 1.0 / rec["n"])
        assert abs(err - rec["error"]) <= tol, (spec.n_peaks, err, rec["error"], tol)
