"""Test errors: the paper's metric of a learned model on a test split (:func:`test_error`), on
named datasets (:func:`evaluate_model`) and of the hybrid estimator warm-started by it
(:func:`hybrid_test_error`)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from ..metrics import profile_error

__all__ = [
    "HYBRID_PRIOR_SCALE",
    "test_error",
    "evaluate_model",
    "hybrid_test_error",
]


def test_error(model: Any, ds: Any) -> tuple[float, float, np.ndarray]:
    """The paper's error of ``model`` on ``ds``, per sample and averaged.

    Parameters
    ----------
    model : learn.ForceModel
    ds : Dataset or TrainingData
        ``markers (n, K, 3)`` m, ``q (n, 2m)``, ``f_body (n, 50, 2)`` N/m.

    Returns
    -------
    mean, sem : float
        Mean of the per-sample errors (N/m) and its standard error.
    per_sample : ndarray, shape (n,)
        :func:`ctcr_est.metrics.profile_error` of every sample (last cascade), N/m.
    """
    pred = model.predict_all(np.asarray(ds.markers), np.asarray(ds.q))[-1]
    per = np.asarray(profile_error(pred, np.asarray(ds.f_body)))
    n = per.shape[0]
    sem = float(per.std(ddof=1) / math.sqrt(n)) if n > 1 else float("nan")
    return float(per.mean()), sem, per


def evaluate_model(model: Any, datasets: Sequence[tuple[str, Any]]) -> list[dict[str, Any]]:
    """Test accuracy of ``model`` on named datasets.

    Parameters
    ----------
    model : learn.ForceModel
    datasets : sequence of (str, Dataset)

    Returns
    -------
    list of dict
        ``name``, ``n``, ``error`` and ``sem`` (last cascade, N/m), ``std`` (per-sample
        standard deviation, N/m) and ``error_per_cascade`` (list, N/m).
    """
    out = []
    for name, ds in datasets:
        err, sem, per = test_error(model, ds)
        allp = model.predict_all(np.asarray(ds.markers), np.asarray(ds.q))
        per_c = [float(np.mean(profile_error(p, np.asarray(ds.f_body)))) for p in allp]
        out.append(
            {
                "name": name,
                "n": int(per.shape[0]),
                "error": err,
                "sem": sem,
                "std": float(per.std(ddof=1)),
                "error_per_cascade": per_c,
            }
        )
    return out


HYBRID_PRIOR_SCALE: dict[str, float | tuple[float, ...]] = {
    "clean": 1e6,
    "noisy": (1e4, 16.0, 16.0),
}
"""The hybrid row's prior covariance factor (``EstimatorOptions.prior_scale``, per N for noisy
markers) for noise-free and 0.1 mm-noise markers, chosen on validation seeds for the Table III
model rather than the estimator's default (which suits the raw shipped model): on clean markers
1e6 leaves Ipopt a warm start instead of pinning it to the Gaussian-mixture fit of the learned
profile. How it was chosen: docs/results.md, "Design notes: experiments and datasets"."""


def hybrid_test_error(
    model: Any,
    ds: Any,
    n_loads: int,
    noise: float,
    prior_scale: float | tuple[float, ...] | None = None,
) -> tuple[float, float, np.ndarray, dict[str, Any]]:
    """The hybrid estimator (``model`` as warm start and prior, then Ipopt) on a test split.

    Parameters
    ----------
    model : learn.ForceModel
    ds : TrainingData or Dataset
        ``markers (n, K, 3)`` m, ``q (n, 2m)``, ``f_body (n, 50, 2)`` N/m.
    n_loads : int
        Gaussians of the refinement (the test split's peak count).
    noise : float
        The markers' noise (m); 0 weights the misfit at the model-error level, 1 um.
    prior_scale : float, optional
        The hybrid prior's covariance factor; default :data:`HYBRID_PRIOR_SCALE` for the noise.

    Returns
    -------
    mean, sem : float
        Mean profile error (N/m) and its standard error.
    per_sample : ndarray, shape (n,)
    info : dict
        ``fallbacks`` (estimates that kept the DDCA profile), ``median_ms``.
    """
    from ..estimator import Estimator, EstimatorOptions

    directions = "d1" if not np.any(np.asarray(ds.f_body)[..., 1]) else "d1d2"
    sigma = noise if noise > 0 else 1e-6
    scale = prior_scale
    if scale is None:
        scale = HYBRID_PRIOR_SCALE["noisy" if noise > 0 else "clean"]
    from solvers.inverse import InverseOptions

    est = Estimator(
        model.robot, "hybrid", model=model,
        options=EstimatorOptions(
            n_loads=n_loads, marker_noise=sigma, max_loads=max(3, n_loads), prior_scale=scale
        ),
        # the seed paper's optimisation: markers as given (no marker offset estimated)
        inverse_options=InverseOptions(marker_noise=sigma, directions=directions, ipopt_tol=1e-6,
                                       max_iter=50, marker_offset="none"),
    )  # fmt: skip
    per, times, fallbacks = [], [], 0
    for i in range(len(ds.q)):
        r = est.estimate(np.asarray(ds.markers[i]), np.asarray(ds.q[i]))
        per.append(float(profile_error(r.f_body, np.asarray(ds.f_body[i]))))
        times.append(r.elapsed_s)
        fallbacks += int(not r.converged)
    arr = np.asarray(per)
    sem = float(arr.std(ddof=1) / math.sqrt(len(arr))) if len(arr) > 1 else float("nan")
    info = {
        "fallbacks": fallbacks,
        "median_ms": 1e3 * float(np.median(times)),
        "n_loads": n_loads,
        "prior_scale": scale,
    }
    return float(arr.mean()), sem, arr, info
