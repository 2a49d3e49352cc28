"""The training domain of a learned model, recorded in its checkpoint and checked at inference.

A learned estimate is only as good as the data it was trained on: outside the configurations,
loads, marker layout and deflections it has seen, it extrapolates without saying so. The
domain, a plain JSON dict in the checkpoint header (``"domain"``), records:

* ``alpha_range`` (rad), ``retraction_max`` (fraction of each tube's length), ``directions``,
  ``n_peaks`` (``[lo, hi]`` Gaussians per sample), ``c_range`` (1/m^2), ``amplitude_max``
  (N/m), ``mu_range`` (fractions of S), ``marker_noise`` (m), ``markers`` (the layout),
  ``max_missing`` (most missing markers in a training sample), from the training scenarios;
* ``deflection_mm``: per marker, the 99.9th percentile and the maximum of the marker's
  deflection from the unloaded shape ``|R0^T (p - p0)|`` (mm) over the training samples.

:func:`domain_messages` says why an input lies outside it: a configuration out of range, more
missing markers than trained, or a deflection far beyond the training distribution (markers in
mm, a registration error, another robot).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

__all__ = [
    "DEFLECTION_FACTOR",
    "deflection_allowance",
    "deflection_norms",
    "domain_messages",
    "q_messages",
    "training_domain",
]

DEFLECTION_FACTOR = 1.5
"""A marker is "far outside" the training deflections when its deflection exceeds this factor
times the training maximum at that marker plus the marker noise (3 sigma)."""

TWO_PI = 2.0 * math.pi


def deflection_norms(markers: np.ndarray, p0: np.ndarray) -> np.ndarray:
    """Per-marker deflection ``|p - p0|`` in mm (the norm of the ``"deflection"`` features,
    which a rotation by the frames does not change), shape (..., K); NaN for missing markers.

    Parameters
    ----------
    markers, p0 : np.ndarray, shape (..., K, 3)
        Measured and unloaded marker positions (m).
    """
    return 1e3 * np.linalg.norm(np.asarray(markers) - np.asarray(p0), axis=-1)


def _union(values: Sequence[Sequence[float] | None]) -> list[float] | None:
    vals = [v for v in values if v is not None]
    if not vals:
        return None
    return [float(min(v[0] for v in vals)), float(max(v[1] for v in vals))]


def training_domain(
    scenarios: Sequence[Mapping[str, Any]],
    markers: np.ndarray,
    p0: np.ndarray | None = None,
) -> dict[str, Any]:
    """The domain of a model trained on samples of ``scenarios``.

    Parameters
    ----------
    scenarios : sequence of dict
        The training datasets' scenarios (``Scenario.to_dict()``, as in a dataset manifest).
    markers : np.ndarray, shape (n, K, 3)
        The training markers (m), NaN rows missing.
    p0 : np.ndarray, shape (n, K, 3), optional
        Their unloaded markers (m); without them the deflections are not recorded.

    Returns
    -------
    dict
        JSON-serialisable; see the module docstring.
    """
    sc = [dict(s) for s in scenarios if s]
    dom: dict[str, Any] = {"scenarios": sorted({str(s.get("name", "")) for s in sc})}
    if sc:
        dom["alpha_range"] = _union([s.get("alpha_range") for s in sc])
        dom["retraction_max"] = float(max(float(s.get("retraction_max", 0.0)) for s in sc))
        dirs = {s.get("directions", "d1") for s in sc}
        dom["directions"] = "d1d2" if "d1d2" in dirs else "d1"
        lo = min(int(s.get("n_peaks_min") or s.get("n_peaks", 1)) for s in sc)
        hi = max(int(s.get("n_peaks", 1)) for s in sc)
        dom["n_peaks"] = [lo, hi]
        dom["c_range"] = _union(
            [s.get("c_range") or [s.get("c", 1000.0), s.get("c", 1000.0)] for s in sc]
        )
        dom["amplitude_max"] = float(max(float(s.get("amplitude_max", 1.0)) for s in sc))
        dom["mu_range"] = _union([s.get("mu_range") for s in sc])
        noise = [float(s.get("marker_noise", 0.0)) for s in sc]
        dom["marker_noise"] = [min(noise), max(noise)]
        dom["markers"] = sc[0].get("markers")
    missing = np.isnan(np.asarray(markers)[..., 0])
    dom["max_missing"] = int(missing.sum(axis=1).max()) if missing.size else 0
    if p0 is None:
        return dom
    norms = deflection_norms(markers, p0)  # (n, K)
    with np.errstate(all="ignore"):
        p999 = np.nanquantile(norms, 0.999, axis=0)
        top = np.nanmax(norms, axis=0)
    dom["deflection_mm"] = {
        "per_marker_p999": [round(float(v), 4) for v in p999],
        "per_marker_max": [round(float(v), 4) for v in top],
        "rule": (
            f"outside when a marker's deflection exceeds {DEFLECTION_FACTOR} x its training "
            "maximum + 3 x the largest training marker noise"
        ),
    }
    return dom


def q_messages(domain: Mapping[str, Any], alpha: Sequence[float], beta: Sequence[float],
               lengths: Sequence[float]) -> list[str]:  # fmt: skip
    """Why a configuration lies outside the domain's ``alpha_range`` / ``retraction_max``."""
    msgs: list[str] = []
    a_range = domain.get("alpha_range")
    if a_range is not None:
        lo, hi = float(a_range[0]), float(a_range[1])
        if hi - lo < TWO_PI - 1e-6:  # a full turn: every rotation is inside
            for i, a in enumerate(alpha):
                if not lo - 1e-9 <= a <= hi + 1e-9:
                    msgs.append(
                        f"q.alpha[{i}] = {a:.4g} outside the trained range [{lo:.4g}, {hi:.4g}]"
                    )
    r_max = domain.get("retraction_max")
    if r_max is not None:
        for i, (b, length) in enumerate(zip(beta, lengths, strict=True)):
            if -b > float(r_max) * length + 1e-9:
                msgs.append(f"q.beta[{i}] = {b:.4g} m retracts more than the trained {r_max} L")
    return msgs


def deflection_allowance(domain: Mapping[str, Any]) -> np.ndarray | None:
    """Per-marker deflection (mm) beyond which a marker is outside the domain, or None."""
    top = (domain.get("deflection_mm") or {}).get("per_marker_max")
    if top is None:
        return None
    noise = domain.get("marker_noise") or [0.0, 0.0]
    return DEFLECTION_FACTOR * np.asarray(top, float) + 3e3 * float(max(noise))


def domain_messages(domain: Mapping[str, Any], n_missing: int, norms_mm: np.ndarray) -> list[str]:
    """Why one frame of markers lies outside the domain (empty when inside).

    Parameters
    ----------
    domain : dict
        A checkpoint's ``"domain"``.
    n_missing : int
        Missing markers in the frame.
    norms_mm : np.ndarray, shape (K,)
        Per-marker deflections from the unloaded shape (mm), NaN for missing markers.
    """
    msgs: list[str] = []
    max_missing = domain.get("max_missing")
    if max_missing is not None and n_missing > int(max_missing):
        msgs.append(
            f"{n_missing} markers missing, the model was trained with at most {max_missing}"
        )
    top = (domain.get("deflection_mm") or {}).get("per_marker_max")
    allow = deflection_allowance(domain)
    if top is not None and allow is not None and len(top) == len(norms_mm):
        with np.errstate(invalid="ignore"):
            ratio = np.asarray(norms_mm, float) / allow
        if np.nanmax(ratio, initial=0.0) > 1.0:
            k = int(np.nanargmax(ratio))
            msgs.append(
                f"marker {k} is {norms_mm[k]:.3g} mm from the unloaded shape, beyond the "
                f"training deflections there (at most {top[k]:.3g} mm): check the units (m), "
                "the registration to the base frame and the robot"
            )
    return msgs
