"""DDCA inference latency: single-sample median/p95 and batched throughput, one CPU thread.

A 3-cascade DDCA (480 hidden units per cascade, K = 12 markers, the paper_2tube robot, raw
encoding; weights from a 2-epoch fit to synthetic data -- latency does not depend on the values)
is timed

* batch 1, input validation included (shape and finiteness of markers (K, 3) and q (2m,)):
  ``ForceModel.predict`` (torch eager, ``inference_mode``) and ``Predictor.__call__`` (the frozen
  weights as numpy matrix products); also the invariant encoding through the numpy path;
* batched throughput (samples/s) of ``ForceModel.predict_all`` at batch 256 and 4096;
* end to end, ``Estimator.estimate`` in ddca mode at a constant q (every check, the unloaded
  reference from the per-q cache, world-frame profile, the result object) for the raw model and
  for ``"deflection"`` and ``"response"`` models with a linear first cascade and three ReLU
  cascades; the same at a q not seen before (the unloaded solve and, for ``"response"``, the
  linear-response operator included); and
  ``Estimator.estimate_batch`` (vectorised) against a loop of ``estimate`` on 4096 frames.

Prints figures, never pass/fail. Run: ``python benchmarks/ddca_latency.py [--repeats 3000]``.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # one BLAS thread for numpy, before numpy is imported

import argparse  # noqa: E402
import platform  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

import ctcr_est as ce  # noqa: E402
from learn import ForceModel, NetworkOptions, TrainingData, TrainingOptions, train_ddca  # noqa: E402

K = 12


def synthetic(n: int, seed: int) -> TrainingData:
    rng = np.random.default_rng(seed)
    q = np.concatenate([rng.uniform(0, 1.5, (n, 2)), np.zeros((n, 2))], 1)
    t = np.linspace(0, 0.18, K + 1)[1:]
    bend = rng.normal(size=(n, 2, 1))  # a curved, slightly non-planar backbone (1/m)
    markers = np.stack(
        [0.5 * bend[:, 0] * t**2, 0.5 * bend[:, 1] * t**3, np.broadcast_to(t, (n, K))], -1
    )
    f = rng.normal(size=(n, 50, 2)) * 0.1
    return TrainingData(markers, q, f)


def build(encoding: str) -> ForceModel:
    robot = ce.load_robot("paper_2tube")
    sets = [synthetic(64, k) for k in range(3)]
    return train_ddca(
        sets,
        robot=robot,
        mode="transfer",
        network=NetworkOptions(hidden=480, encoding=encoding),
        training=TrainingOptions(max_epochs=2, progress=False, num_threads=1),
    )


def timed(fn: Callable[[], object], repeats: int) -> np.ndarray:
    for _ in range(min(200, repeats)):
        fn()
    out = np.empty(repeats)
    clock = time.perf_counter_ns
    for i in range(repeats):
        t0 = clock()
        fn()
        out[i] = clock() - t0
    return out * 1e-3  # microseconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--repeats", type=int, default=3000)
    parser.add_argument(
        "--checkpoint",
        action="append",
        default=[],
        help="also time this trained checkpoint end to end (repeatable)",
    )
    args = parser.parse_args()
    torch.set_num_threads(1)
    print(f"# DDCA latency, 3 cascades x 480 units, K = {K}, m = 2, one thread")
    print(
        f"# machine: {platform.processor() or platform.machine()}, python "
        f"{platform.python_version()}, torch {torch.__version__}, numpy {np.__version__}"
    )
    model = build("raw")
    inv = build("invariant")
    data = synthetic(4096, 99)
    mk, q = data.markers[0], data.q[0]
    fast, fast_inv = model.predictor(), inv.predictor()
    np.testing.assert_allclose(fast(mk, q), model.predict(mk, q), atol=1e-4)

    rows = [
        ("torch eager, ForceModel.predict", timed(lambda: model.predict(mk, q), args.repeats)),
        ("numpy, Predictor (raw)", timed(lambda: fast(mk, q), args.repeats)),
        ("numpy, Predictor (invariant)", timed(lambda: fast_inv(mk, q), args.repeats)),
    ]
    base = float(np.median(rows[0][1]))
    print("\n| batch 1, checks included | median (ms) | p95 (ms) | speed-up vs torch |")
    print("|---|---:|---:|---:|")
    for name, us in rows:
        med, p95 = np.median(us), np.percentile(us, 95)
        print(f"| {name} | {med / 1e3:.4f} | {p95 / 1e3:.4f} | {base / med:.1f}x |")

    print("\n| batched, torch eager | batch | samples/s |")
    print("|---|---:|---:|")
    for batch in (256, 4096):
        x_mk, x_q = data.markers[:batch], data.q[:batch]
        reps = max(5, 20000 // batch)
        us = timed(lambda m=x_mk, c=x_q, b=batch: model.predict_all(m, c, batch_size=b), reps)
        print(f"| predict_all (all cascades) | {batch} | {batch / (np.median(us) * 1e-6):,.0f} |")
    end_to_end(model, args.repeats, args.checkpoint)


def build_deflection(encoding: str) -> ForceModel:
    """Linear cascade + 3 ReLU cascades on markers near the unloaded robot at random q."""
    from learn import unloaded_reference

    robot = ce.load_robot("paper_2tube")
    sets = []
    for k in range(3):
        rng = np.random.default_rng(k)
        q = np.concatenate([rng.uniform(0, 1.5, (32, 2)), np.zeros((32, 2))], 1)
        ref = unloaded_reference(robot, q, K, response=encoding == "response")
        mk = ref.p0 + rng.normal(0.0, 5e-4, ref.p0.shape)
        sets.append(TrainingData(mk, q, rng.normal(size=(32, 50, 2)) * 0.1, unloaded=ref))
    return train_ddca(
        sets,
        robot=robot,
        mode="transfer",
        network=NetworkOptions(hidden=480, encoding=encoding, linear_cascade=True),
        training=TrainingOptions(max_epochs=2, progress=False, num_threads=1),
    )


def end_to_end(raw: ForceModel, repeats: int, checkpoints: list[str]) -> None:
    robot = ce.load_robot("paper_2tube")
    q = ce.Configuration(alpha=(0.3, 0.9), beta=(0.0, 0.0))
    loads = ce.GaussianLoads(ax=[0.5], ay=[0.0], mu=[0.12], c=[1000.0])
    mk = ce.solve_shape(robot, q, loads).position(robot.length(q) * np.arange(1, K + 1) / K)
    models = {
        "raw, 3 ReLU cascades": raw,
        "deflection, linear + 3 ReLU": build_deflection("deflection"),
        "response, linear + 3 ReLU": build_deflection("response"),
    }
    from learn import load_checkpoint

    for path in checkpoints:
        ckpt = load_checkpoint(path, robot=robot)
        models[f"{os.path.basename(path)} ({ckpt.network.encoding})"] = ckpt
    print(
        "\n| Estimator.estimate, mode ddca, constant q, K = 12 | cascades | median (ms) | p95 (ms) |"
    )
    print("|---|---:|---:|---:|")
    ests = {}
    for name, model in models.items():
        est = ce.Estimator(robot, "ddca", model=model)
        ests[name] = est
        us = timed(lambda e=est: e.estimate(mk, q), repeats)
        print(f"| {name} | {model.n_cascades} | {np.median(us) / 1e3:.4f} | "
              f"{np.percentile(us, 95) / 1e3:.4f} |")  # fmt: skip
    rng = np.random.default_rng(1)
    fresh = [ce.Configuration(alpha=tuple(rng.uniform(0, 1.5, 2)), beta=(0.0, 0.0))
             for _ in range(60)]  # fmt: skip
    print(
        "\n| Estimator.estimate at a q not seen before (unloaded solve + features) | median (ms) |"
    )
    print("|---|---:|")
    for name, est in ests.items():
        it = iter(fresh)
        us = timed(lambda e=est, i=it: e.estimate(mk, next(i)), 30)[-30:]
        print(f"| {name} | {np.median(us) / 1e3:.3f} |")
        fresh = [ce.Configuration(alpha=tuple(rng.uniform(0, 1.5, 2)), beta=(0.0, 0.0))
                 for _ in range(60)]  # fmt: skip
    batch = np.repeat(mk[None], 4096, 0) + np.random.default_rng(0).normal(0, 1e-4, (4096, K, 3))
    print("\n| 4096 frames, constant q | s | samples/s | ratio to the loop |")
    print("|---|---:|---:|---:|")
    for name in [
        n for n in ests if n != "raw, 3 ReLU cascades" and n != "deflection, linear + 3 ReLU"
    ]:
        est = ests[name]
        loop = timed(lambda e=est: [e.estimate(b, q) for b in batch], 3)
        vec = timed(lambda e=est: e.estimate_batch(batch, q), 5)
        for how, us in (("loop of estimate", loop), ("estimate_batch", vec)):
            sec = float(np.median(us)) * 1e-6
            print(f"| {name}: {how} | {sec:.3f} | {4096 / sec:,.0f} | "
                  f"{np.median(loop) / np.median(us):.1f}x |")  # fmt: skip


if __name__ == "__main__":
    main()
