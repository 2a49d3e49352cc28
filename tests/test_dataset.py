"""Dataset generation: determinism, atomic shards and resume, failures recorded, loading."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

import ctcr_est as ce
from ctcr_est.dataset import FIELDS, generate_dataset, load_dataset
from ctcr_est.errors import ConfigurationError, DataFileError, SolverError
from ctcr_est.scenario import MarkerLayout, Scenario, load_scenario

METHOD = "collocation"


def _same(a: ce.Dataset, b: ce.Dataset) -> None:
    for name in FIELDS:
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)


def test_shipped_scenarios_match_the_seed_paper():
    robot = ce.load_robot("paper_2tube")
    s1, s2, s3 = (load_scenario(f"scenario{i}") for i in (1, 2, 3))
    for i in range(20):
        q1, _, _ = s1.sample(robot, i)
        assert q1.alpha == (0.0, 0.0) and q1.beta == (0.0, 0.0)
        q2, l2, _ = s2.sample(robot, i)
        assert q2.beta == (0.0, 0.0)
        assert all(0.0 <= a < np.pi / 2 for a in q2.alpha)
        assert all(abs(a) <= 1.0 for a in l2.ax) and l2.ay == (0.0,)
        q3, l3, _ = s3.sample(robot, i)
        robot.check_configuration(q3)  # nested
        assert all(-0.5 * L <= b <= 0 for L, b in zip(robot.lengths, q3.beta, strict=True))
        S = robot.length(q3)
        assert all(0.1 * S <= m <= 0.9 * S for m in l3.mu)


def test_scenario_rejects_unknown_keys(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text('robot = "paper_2tube"\nn_peak = 2\n')
    with pytest.raises(ConfigurationError, match="n_peak"):
        load_scenario(path)
    with pytest.raises(ConfigurationError, match="n_peaks"):
        Scenario(n_peaks=9)


def test_same_data_whatever_workers_and_shards(tmp_path):
    common = dict(n=6, n_peaks=2, marker_noise=1e-4, method=METHOD, progress=False)
    a = generate_dataset("paper_2tube", "scenario3", shard_size=6, workers=1, **common)
    b = generate_dataset(
        "paper_2tube", "scenario3", shard_size=4, workers=2, out=tmp_path / "b", **common
    )
    _same(a, b)
    _same(b, load_dataset(tmp_path / "b"))
    assert a.markers.shape == (6, 12, 3) and a.f_body.shape == (6, 50, 2)
    assert a.f_world.shape == (6, 50, 3) and a.loads.shape == (6, 2, 4)
    assert np.isfinite(a.markers).all()
    # noise is what the scenario says, and the profile is the loads' profile
    assert 0 < np.std(a.markers - a.markers_clean) < 3e-4
    loads0 = ce.GaussianLoads(*(tuple(a.loads[0, :, k]) for k in range(4)))
    np.testing.assert_allclose(a.f_body[0], loads0.profile(a.s_grid[0]))
    # the world-frame profile has the body-frame magnitude
    np.testing.assert_allclose(
        np.linalg.norm(a.f_world, axis=2), np.linalg.norm(a.f_body, axis=2), atol=1e-12
    )


def test_markers_are_the_forward_model_positions():
    ds = generate_dataset("paper_2tube", "scenario2", n=2, method=METHOD, progress=False)
    robot = ce.load_robot("paper_2tube")
    q = ce.Configuration.from_vector(ds.q[1])
    loads = ce.GaussianLoads(*(tuple(ds.loads[1, :, k]) for k in range(4)))
    shape = ce.solve_shape(robot, q, loads, method="shooting")
    np.testing.assert_allclose(ds.markers_clean[1], shape.position(ds.s_markers[1]), atol=1e-7)
    np.testing.assert_allclose(ds.s_markers[1], robot.length(q) * np.arange(1, 13) / 12)


def test_resume_reuses_finished_shards(tmp_path):
    out = tmp_path / "ds"
    args = dict(n=6, shard_size=2, method=METHOD, progress=False, out=out)
    first = generate_dataset("paper_2tube", "scenario2", **args)
    shards = sorted((out / "shards").glob("*.npz"))
    assert len(shards) == 3
    # a killed run: one shard missing, manifest incomplete
    stamps = {p.name: p.stat().st_mtime_ns for p in shards}
    shards[1].unlink()
    manifest = json.loads((out / "manifest.json").read_text())
    manifest["status"] = "incomplete"
    (out / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(DataFileError, match="incomplete"):
        load_dataset(out)
    second = generate_dataset("paper_2tube", "scenario2", **args)
    _same(first, second)
    for p in sorted((out / "shards").glob("*.npz")):
        if p.name != shards[1].name:
            assert p.stat().st_mtime_ns == stamps[p.name], "finished shard was recomputed"
    # another dataset in the same folder is refused
    with pytest.raises(DataFileError, match="another dataset"):
        generate_dataset("paper_2tube", "scenario1", **args)


def test_failed_samples_are_recorded_not_dropped_silently(tmp_path, monkeypatch):
    import ctcr_est.forward as forward

    real = forward.solve_shape

    def flaky(robot, q, loads, **kw):
        if abs(loads.mu[0] - bad_mu) < 1e-15:
            raise SolverError("synthetic failure", status="test")
        return real(robot, q, loads, **kw)

    robot = ce.load_robot("paper_2tube")
    sc = load_scenario("scenario2")
    bad_mu = sc.sample(robot, 1)[1].mu[0]
    monkeypatch.setattr(forward, "solve_shape", flaky)
    ds = generate_dataset(robot, sc, n=3, method=METHOD, progress=False, out=tmp_path / "f")
    assert list(ds.index) == [0, 2]
    assert len(ds.failures) == 1 and ds.failures[0]["index"] == 1
    assert "synthetic failure" in ds.failures[0]["reason"]
    meta = load_dataset(tmp_path / "f").meta
    assert meta["n_failed"] == 1 and meta["failures"][0]["q"] == list(ds.failures[0]["q"])


def test_truncated_shard_is_reported(tmp_path):
    out = tmp_path / "t"
    generate_dataset("paper_2tube", "scenario1", n=2, method=METHOD, progress=False, out=out)
    shard = next((out / "shards").glob("*.npz"))
    shard.write_bytes(shard.read_bytes()[:100])
    with pytest.raises(DataFileError, match="truncated or corrupt"):
        load_dataset(out)


def test_material_marker_layout_moves_with_translation():
    robot = ce.load_robot("paper_2tube")
    layout = MarkerLayout(kind="material", points=((1, 0.18), (2, 0.1), (2, 0.02)))
    q = ce.Configuration(alpha=(0, 0), beta=(-0.03, -0.03))
    s = layout.arc_lengths(robot, q)
    np.testing.assert_allclose(s[:2], [0.15, 0.07])
    assert np.isnan(s[2])  # 0.02 m into tube 2 sits behind the base plate


def test_bad_arguments():
    with pytest.raises(ConfigurationError, match="workers"):
        generate_dataset("paper_2tube", "scenario1", n=1, workers=0, progress=False)
    with pytest.raises(DataFileError, match="no_such"):
        generate_dataset("paper_2tube", "no_such", n=1, progress=False)
    with pytest.raises(DataFileError, match="manifest"):
        load_dataset("/nonexistent/folder")


def test_dask_local_cluster_gives_identical_data():
    pytest.importorskip("dask.distributed")
    common = dict(n=4, shard_size=2, method=METHOD, progress=False)
    a = generate_dataset("paper_2tube", "scenario2", **common)
    b = generate_dataset("paper_2tube", "scenario2", workers=2, scheduler="local", **common)
    _same(a, b)


def test_a_dask_worker_sets_up_again_for_another_robot(monkeypatch):
    """A worker that served another job (a long-lived cluster's, or one forked from a process
    that ran one) must not reuse that job's robot for a job with the same method."""
    from ctcr_est.dataset import generation

    monkeypatch.setattr(generation, "_WORKER", {})
    monkeypatch.setattr(generation, "_solve_shard", lambda a, b: generation._WORKER["robot"])
    sc = ce.load_scenario("scenario2").to_dict()
    first = ce.load_robot("paper_2tube")
    second = dataclasses.replace(first, name="other")
    assert generation._dask_shard((first.to_dict(), sc, METHOD), 0, 1).name == first.name
    assert generation._dask_shard((second.to_dict(), sc, METHOD), 0, 1).name == "other"
