"""Figures of the evaluation (matplotlib, the ``plot`` extra: ``pip install ctcr-est[plot]``).

Each function draws one figure on a fresh :class:`matplotlib.figure.Figure` with the Agg canvas
(no pyplot, no global state, no window), writes it to ``path`` (PNG, or any format matplotlib
infers from the suffix: ``.pdf``, ``.svg``) and returns the path written. Units on the axes:
arc length in mm, force density and profile errors in N/m, time in s.

The seed paper's numbers for the "paper beside ours" comparisons, :data:`PAPER_TABLE_II`
(profile error against the number of markers) and :data:`PAPER_TABLE_III` (profile error per
scenario, number of force peaks and learner), are defined in :mod:`ctcr_est.experiments.paper`
and importable from here. The paper prints them in "N"; they are profile errors of force
densities, N/m (see DESIGN.md).
"""

from __future__ import annotations

import logging
import math
import os
from collections.abc import Hashable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .errors import ConfigurationError, LoadError
from .experiments.paper import PAPER_TABLE_II, PAPER_TABLE_III
from .metrics import profile_error

__all__ = [
    "PAPER_TABLE_II",
    "PAPER_TABLE_III",
    "plot_error_vs_markers",
    "plot_profile_comparison",
    "plot_scenario_bars",
    "plot_tracking",
]

logger = logging.getLogger(__name__)

_COLOURS = (
    "#1f77b4",
    "#ff7f0e",
    "#2ca02c",
    "#d62728",
    "#9467bd",
    "#8c564b",
    "#e377c2",
    "#17becf",
    "#bcbd22",
    "#7f7f7f",
)
_DPI = 150


# ---------------------------------------------------------------------------- helpers
def _figure(nrows: int = 1, ncols: int = 1, **kwargs: Any) -> tuple[Any, Any]:
    """A fresh Figure on the Agg canvas and its axes (never pyplot)."""
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError as err:  # pragma: no cover - depends on the environment
        raise ImportError("ctcr_est.figures needs matplotlib: pip install ctcr-est[plot]") from err
    share = {k: kwargs.pop(k) for k in ("sharex", "sharey") if k in kwargs}
    fig = Figure(**kwargs)
    FigureCanvasAgg(fig)
    axes = fig.subplots(nrows, ncols, squeeze=False, **share)
    return fig, axes


def _target(path: Any) -> Path:
    if path is None or isinstance(path, bool):
        raise ConfigurationError(f"path must name the figure file to write, got {path!r}")
    target = Path(os.fspath(path))
    if not target.suffix:
        raise ConfigurationError(
            f"path must have a file suffix (.png, .pdf, .svg), got {str(path)!r}"
        )
    return target


def _save(fig: Any, target: Path) -> Path:
    target.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(target, dpi=_DPI)
    logger.info("wrote %s", target)
    return target


def _profile(name: str, value: Any, n: int | None = None) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as err:
        raise LoadError(f"{name} must be an array of shape (n, 2) in N/m") from err
    if arr.ndim != 2 or arr.shape[1] != 2 or (n is not None and arr.shape[0] != n):
        want = f"({n}, 2)" if n is not None else "(n, 2)"
        raise LoadError(f"{name} must have shape {want} (f_x, f_y in N/m), got {arr.shape}")
    if not np.isfinite(arr).all():
        k = int(np.flatnonzero(~np.isfinite(arr).all(axis=1))[0])
        raise LoadError(f"{name}[{k}] must be finite, got {arr[k].tolist()}")
    return arr


def _series(name: str, value: Any, n: int) -> np.ndarray:
    """(n,) values, NaN allowed (a gap), infinities not."""
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as err:
        raise ConfigurationError(
            f"{name} must be a sequence of {n} numbers, got {value!r}"
        ) from err
    if arr.shape != (n,):
        raise ConfigurationError(f"{name} must have {n} entries, got shape {arr.shape}")
    if np.isinf(arr).any():
        raise ConfigurationError(f"{name} must hold finite numbers or NaN, got {arr.tolist()}")
    return arr


def _name_map(name: str, value: Any) -> dict[str, Any]:
    if not isinstance(value, Mapping):
        raise ConfigurationError(
            f"{name} must be a dict of name -> values, got {type(value).__name__}"
        )
    return {str(k): v for k, v in value.items()}


# ---------------------------------------------------------------------------- profiles
def plot_profile_comparison(
    s: Any,
    truth: Any,
    estimates: Mapping[str, Any],
    bands: Mapping[str, Any] | None = None,
    *,
    path: str | os.PathLike[str],
    title: str | None = None,
) -> Path:
    """Force profile estimates against the truth: ``f_x`` and ``f_y`` over the arc length.

    Like the seed paper's Fig. 4/5: two stacked panels (body components ``f_x`` and ``f_y``), the
    truth in black, one line per estimate, optionally a +-1 sigma band. With a truth, each
    estimate's legend entry carries its profile error (the paper's "RMSE", N/m).

    Parameters
    ----------
    s : array_like, shape (n,)
        Arc lengths of the samples (m), plotted in mm.
    truth : array_like, shape (n, 2), or None
        True profile (N/m); None for real data without a ground truth.
    estimates : dict of str -> array_like, shape (n, 2)
        Estimated profiles (N/m) by mode name (e.g. ``"ddca"``, ``"hybrid"``).
    bands : dict of str -> array_like, shape (n, 2), optional
        One-sigma half widths (N/m) for some of the estimates (e.g. ``ForceEstimate.f_body_std``).
    path : str or path-like
        File to write (keyword only).
    title : str, optional
        Figure title; default "Force profile: estimate vs truth".

    Returns
    -------
    pathlib.Path
        The file written.
    """
    target = _target(path)
    s_arr = np.asarray(s, dtype=float)
    if s_arr.ndim != 1 or s_arr.size < 2 or not np.isfinite(s_arr).all():
        raise ConfigurationError(
            f"s must be a finite 1-D array of arc lengths (m), got shape {s_arr.shape}"
        )
    n = s_arr.size
    true = None if truth is None else _profile("truth", truth, n)
    est = {
        k: _profile(f"estimates[{k!r}]", v, n) for k, v in _name_map("estimates", estimates).items()
    }
    if not est and true is None:
        raise ConfigurationError("estimates is empty and truth is None: nothing to plot")
    band = {} if bands is None else _name_map("bands", bands)
    for key in band:
        if key not in est:
            raise ConfigurationError(
                f"bands[{key!r}] has no matching estimate; estimates: {sorted(est)}"
            )
        band[key] = _profile(f"bands[{key!r}]", band[key], n)
        if (band[key] < 0).any():
            raise ConfigurationError(f"bands[{key!r}] must be >= 0 (a one-sigma half width)")

    fig, axes = _figure(2, 1, figsize=(7.0, 5.5), sharex=True, layout="constrained")
    s_mm = 1000.0 * s_arr
    for j, comp in enumerate(("f_x", "f_y")):
        ax = axes[j, 0]
        if true is not None:
            ax.plot(s_mm, true[:, j], color="black", lw=2.0, label="truth")
        for k, (name, prof) in enumerate(est.items()):
            colour = _COLOURS[k % len(_COLOURS)]
            label = name
            if true is not None:
                label = f"{name} (error {float(profile_error(prof, true)):.3f} N/m)"
            ax.plot(s_mm, prof[:, j], color=colour, lw=1.5, label=label)
            if name in band:
                ax.fill_between(
                    s_mm,
                    prof[:, j] - band[name][:, j],
                    prof[:, j] + band[name][:, j],
                    color=colour,
                    alpha=0.2,
                    lw=0,
                    label=f"{name} ±1σ",
                )
        ax.axhline(0.0, color="0.6", lw=0.6)
        ax.set_ylabel(f"${comp[0]}_{comp[2]}$ (N/m)")
        ax.grid(True, alpha=0.3)
    axes[0, 0].legend(loc="best", fontsize="small")
    axes[1, 0].set_xlabel("arc length s (mm)")
    fig.suptitle(title or "Force profile: estimate vs truth")
    return _save(fig, target)


# ---------------------------------------------------------------------------- markers
def plot_error_vs_markers(
    counts: Sequence[int],
    errors: Mapping[str, Sequence[float]],
    paper: Sequence[float] | Mapping[str, Sequence[float]] | None = None,
    *,
    path: str | os.PathLike[str],
    errors_std: Mapping[str, Sequence[float]] | None = None,
    paper_counts: Sequence[int] | None = None,
    title: str | None = None,
) -> Path:
    """Profile error against the number of markers, ours beside the paper's (seed Table II).

    Parameters
    ----------
    counts : sequence of int, length C
        Numbers of markers ``l`` (e.g. ``PAPER_TABLE_II["counts"]`` = 185, 37, 18, 12, 9).
    errors : dict of str -> sequence of float, length C
        Our profile errors (N/m) per method; NaN marks a count not evaluated.
    paper : sequence of float or dict of str -> sequence of float, optional
        The paper's errors (N/m) at ``paper_counts`` (default ``counts``), drawn dashed with
        hollow markers; a bare sequence is labelled "paper (DDCA)". For Table II pass
        ``PAPER_TABLE_II["error"]``.
    path : str or path-like
        File to write (keyword only).
    errors_std : dict of str -> sequence of float, optional
        One-sigma spread (N/m) of our errors, drawn as error bars.
    paper_counts : sequence of int, optional
        Marker counts of the paper's values, when they differ from ``counts``.
    title : str, optional
        Figure title.

    Returns
    -------
    pathlib.Path
        The file written.
    """
    target = _target(path)
    cnt = _counts("counts", counts)
    ours = {
        k: _series(f"errors[{k!r}]", v, cnt.size) for k, v in _name_map("errors", errors).items()
    }
    spread = {}
    for k, v in ({} if errors_std is None else _name_map("errors_std", errors_std)).items():
        if k not in ours:
            raise ConfigurationError(f"errors_std[{k!r}] has no matching errors entry")
        spread[k] = _series(f"errors_std[{k!r}]", v, cnt.size)
    pcnt = cnt if paper_counts is None else _counts("paper_counts", paper_counts)
    if paper is None:
        theirs: dict[str, np.ndarray] = {}
    elif isinstance(paper, Mapping):
        theirs = {
            f"paper: {k}": _series(f"paper[{k!r}]", v, pcnt.size)
            for k, v in _name_map("paper", paper).items()
        }
    else:
        theirs = {"paper (DDCA)": _series("paper", paper, pcnt.size)}
    if not ours and not theirs:
        raise ConfigurationError("errors is empty and paper is None: nothing to plot")

    fig, axes = _figure(1, 1, figsize=(6.5, 4.2), layout="constrained")
    ax = axes[0, 0]
    for idx, (name, err) in enumerate(ours.items()):
        order = np.argsort(cnt)
        ax.errorbar(
            cnt[order],
            err[order],
            yerr=None if name not in spread else spread[name][order],
            color=_COLOURS[idx % len(_COLOURS)],
            marker="o",
            lw=1.8,
            capsize=3,
            label=name,
        )
    for idx, (name, err) in enumerate(theirs.items()):
        order = np.argsort(pcnt)
        ax.plot(
            pcnt[order],
            err[order],
            color="black" if len(theirs) == 1 else _COLOURS[-(idx + 1) % len(_COLOURS)],
            ls="--",
            marker="s",
            mfc="none",
            lw=1.2,
            label=name,
        )
    ticks = sorted({int(c) for c in cnt} | {int(c) for c in pcnt})
    ax.set_xscale("log")
    ax.set_xticks(ticks)
    ax.set_xticklabels([str(t) for t in ticks])
    ax.minorticks_off()
    ax.set_ylim(bottom=0.0)
    ax.set_xlabel("number of markers l")
    ax.set_ylabel("profile error (N/m)")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize="small")
    ax.set_title(title or "Profile error vs number of markers")
    return _save(fig, target)


def _counts(name: str, value: Any) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.ndim != 1 or arr.size < 1 or not np.isfinite(arr).all() or (arr < 1).any():
        raise ConfigurationError(
            f"{name} must be a 1-D sequence of marker counts >= 1, got {value!r}"
        )
    if np.unique(arr).size != arr.size:
        raise ConfigurationError(f"{name} must not repeat a count, got {value!r}")
    return arr


# ---------------------------------------------------------------------------- scenarios
def plot_scenario_bars(
    table: Mapping[str, Mapping[Any, Mapping[str, float]]],
    paper: Mapping[str, Mapping[Any, Mapping[str, float]]] | None = None,
    *,
    path: str | os.PathLike[str],
    title: str | None = None,
) -> Path:
    """The scenario table (seed Table III) as grouped bars: one panel per scenario.

    Within a panel, one group per number of force peaks, one solid bar per method of ours and
    one hatched, hollow bar per method of the paper (same colour when the method names agree,
    ignoring case).

    Parameters
    ----------
    table : dict scenario -> peaks -> method -> error
        Our profile errors (N/m); NaN or a missing entry draws no bar.
    paper : same structure, optional
        The paper's values, e.g. :data:`PAPER_TABLE_III`; scenarios ours lacks are ignored.
    path : str or path-like
        File to write (keyword only).
    title : str, optional
        Figure title.

    Returns
    -------
    pathlib.Path
        The file written.
    """
    target = _target(path)
    ours = _check_table("table", table)
    theirs = {} if paper is None else _check_table("paper", paper)
    if not ours:
        raise ConfigurationError("table is empty: nothing to plot")
    scenarios = list(ours)
    our_methods = _methods(ours, scenarios)
    paper_methods = _methods(theirs, [sc for sc in scenarios if sc in theirs])
    colour_of: dict[str, str] = {}
    for name in our_methods + paper_methods:
        colour_of.setdefault(name.lower(), _COLOURS[len(colour_of) % len(_COLOURS)])
    bars = [(m, False) for m in our_methods] + [(m, True) for m in paper_methods]
    width = 0.8 / max(len(bars), 1)

    fig, axes = _figure(
        1,
        len(scenarios),
        figsize=(max(4.0, 3.6 * len(scenarios)), 4.4),
        sharey=True,
        layout="constrained",
    )
    handles: dict[str, Any] = {}
    for col, sc in enumerate(scenarios):
        ax = axes[0, col]
        peaks = list(ours[sc])
        for extra in theirs.get(sc, {}):
            if extra not in peaks:
                peaks.append(extra)
        x = np.arange(len(peaks))
        for b, (method, is_paper) in enumerate(bars):
            source = theirs.get(sc, {}) if is_paper else ours[sc]
            values = np.array([source.get(p, {}).get(method, math.nan) for p in peaks], dtype=float)
            colour = colour_of[method.lower()]
            offset = (b - (len(bars) - 1) / 2.0) * width
            style: dict[str, Any] = (
                {"facecolor": "white", "edgecolor": colour, "hatch": "///", "lw": 1.0}
                if is_paper
                else {"color": colour}
            )
            label = f"paper: {method}" if is_paper else method
            ok = ~np.isnan(values)
            if ok.any():
                h = ax.bar(x[ok] + offset, values[ok], width, label=label, **style)
                handles.setdefault(label, h)
        ax.set_xticks(x)
        ax.set_xticklabels([str(p) for p in peaks])
        ax.set_xlabel("number of force peaks")
        ax.set_title(str(sc))
        ax.grid(True, axis="y", alpha=0.3)
    axes[0, 0].set_ylabel("profile error (N/m)")
    fig.legend(
        list(handles.values()),
        list(handles),
        loc="outside lower center",
        ncols=min(len(handles), 4),
        fontsize="small",
    )
    fig.suptitle(title or "Profile error per scenario")
    return _save(fig, target)


def _check_table(name: str, table: Any) -> dict[str, dict[Hashable, dict[str, float]]]:
    out: dict[str, dict[Hashable, dict[str, float]]] = {}
    for sc, by_peaks in _name_map(name, table).items():
        if not isinstance(by_peaks, Mapping):
            raise ConfigurationError(f"{name}[{sc!r}] must be a dict peaks -> method -> error")
        out[sc] = {}
        for peaks, by_method in by_peaks.items():
            if not isinstance(by_method, Mapping):
                raise ConfigurationError(
                    f"{name}[{sc!r}][{peaks!r}] must be a dict method -> error"
                )
            row: dict[str, float] = {}
            for method, value in by_method.items():
                try:
                    v = float(value)
                except (TypeError, ValueError) as err:
                    raise ConfigurationError(
                        f"{name}[{sc!r}][{peaks!r}][{method!r}] must be a number, got {value!r}"
                    ) from err
                if math.isinf(v) or v < 0:
                    raise ConfigurationError(
                        f"{name}[{sc!r}][{peaks!r}][{method!r}] must be a finite error >= 0 or "
                        f"NaN, got {value!r}"
                    )
                row[str(method)] = v
            out[sc][peaks] = row
    return out


def _methods(
    table: Mapping[str, Mapping[Hashable, Mapping[str, float]]], scenarios: list[str]
) -> list[str]:
    seen: list[str] = []
    for sc in scenarios:
        for row in table[sc].values():
            for method in row:
                if method not in seen:
                    seen.append(method)
    return seen


# ---------------------------------------------------------------------------- tracking
def plot_tracking(
    times: Any,
    raw: Any,
    tracked: Any,
    smoothed: Any,
    truth: Any,
    *,
    path: str | os.PathLike[str],
    std: Any = None,
    ylabels: str | Sequence[str] | None = None,
    title: str | None = None,
) -> Path:
    """Quantities over time: per-frame estimates, the Kalman-tracked and smoothed ones, truth.

    Typical use: the resultant magnitude (N) and the centroid (mm) of each frame's profile, or the
    profile error (N/m) over time. Each series is (T,) for one panel or (T, P) for P stacked
    panels; any of them may be None, and NaN entries (e.g. frames without an estimate) are gaps.

    Parameters
    ----------
    times : array_like, shape (T,)
        Frame times (s).
    raw, tracked, smoothed, truth : array_like, shape (T,) or (T, P), or None
        Per-frame (unfiltered) estimates, the filter's output, the smoother's output and the
        ground truth, in the units of ``ylabels``.
    path : str or path-like
        File to write (keyword only).
    std : array_like, shape (T,) or (T, P), optional
        One-sigma band around ``tracked``.
    ylabels : str or sequence of str, length P, optional
        Axis label (with unit) per panel; default "resultant |F| (N)" and "force centroid (mm)"
        for two panels, "value" otherwise.
    title : str, optional
        Figure title.

    Returns
    -------
    pathlib.Path
        The file written.
    """
    target = _target(path)
    t = np.asarray(times, dtype=float)
    if t.ndim != 1 or t.size < 1 or not np.isfinite(t).all():
        raise ConfigurationError(f"times must be a finite 1-D array (s), got shape {t.shape}")
    T = t.size
    given = {
        name: _panel_series(name, value, T)
        for name, value in (
            ("raw", raw),
            ("tracked", tracked),
            ("smoothed", smoothed),
            ("truth", truth),
        )
        if value is not None
    }
    if not given:
        raise ConfigurationError("raw, tracked, smoothed and truth are all None: nothing to plot")
    widths = {v.shape[1] for v in given.values()}
    if len(widths) != 1:
        raise ConfigurationError(
            f"raw, tracked, smoothed, truth must have the same number of columns P, got "
            f"{ {k: v.shape for k, v in given.items()} }"
        )
    P = widths.pop()
    band = None
    if std is not None:
        if "tracked" not in given:
            raise ConfigurationError("std is a band around tracked, but tracked is None")
        band = _panel_series("std", std, T)
        if band.shape[1] != P:
            raise ConfigurationError(f"std must have shape ({T}, {P}), got {band.shape}")
    if ylabels is None:
        labels = ["resultant |F| (N)", "force centroid (mm)"] if P == 2 else ["value"] * P
    elif isinstance(ylabels, str):
        labels = [ylabels] * P
    else:
        labels = [str(x) for x in ylabels]
        if len(labels) != P:
            raise ConfigurationError(
                f"ylabels needs {P} entries (one per panel), got {len(labels)}"
            )

    fig, axes = _figure(P, 1, figsize=(7.5, 1.2 + 2.3 * P), sharex=True, layout="constrained")
    style = {
        "raw": {
            "color": "0.55",
            "marker": ".",
            "ls": "none",
            "ms": 4,
            "label": "per-frame estimate",
        },
        "tracked": {"color": "#1f77b4", "lw": 1.6, "label": "tracked (Kalman)"},
        "smoothed": {"color": "#9467bd", "lw": 1.6, "label": "smoothed (RTS)"},
        "truth": {"color": "black", "lw": 1.4, "ls": "--", "label": "truth"},
    }
    for j in range(P):
        ax = axes[j, 0]
        for name, values in given.items():
            ax.plot(t, values[:, j], **style[name])
            if name == "tracked" and band is not None:
                ax.fill_between(
                    t,
                    values[:, j] - band[:, j],
                    values[:, j] + band[:, j],
                    color=style["tracked"]["color"],
                    alpha=0.2,
                    lw=0,
                    label="tracked ±1σ",
                )
        _robust_limits(ax, given, j)
        ax.set_ylabel(labels[j])
        ax.grid(True, alpha=0.3)
    axes[0, 0].legend(loc="best", fontsize="small")
    axes[-1, 0].set_xlabel("time (s)")
    fig.suptitle(title or "Force tracking over time")
    return _save(fig, target)


def _robust_limits(ax: Any, given: dict[str, np.ndarray], j: int) -> None:
    """Y limits that one outlier frame cannot flatten: the filtered series (tracked, smoothed,
    truth), widened towards the per-frame estimates' 5-95 % range by at most half their span
    (or the per-frame 1-99 % range alone); per-frame points off scale are counted on the panel."""
    parts = [v[:, j][np.isfinite(v[:, j])] for k, v in given.items() if k != "raw"]
    parts = [p for p in parts if p.size]
    raw = given.get("raw")
    r = raw[:, j][np.isfinite(raw[:, j])] if raw is not None else np.zeros(0)
    if parts:
        values = np.concatenate(parts)
        lo, hi = float(values.min()), float(values.max())
        if r.size:
            span = max(hi - lo, 1e-12)
            r_lo, r_hi = np.percentile(r, [5.0, 95.0])
            lo, hi = max(min(lo, r_lo), lo - 0.5 * span), min(max(hi, r_hi), hi + 0.5 * span)
    elif r.size:
        lo, hi = (float(v) for v in np.percentile(r, [1.0, 99.0]))
    else:
        return
    pad = 0.08 * (hi - lo) if hi > lo else max(abs(hi), 1e-9) * 0.1
    lo, hi = lo - pad, hi + pad
    ax.set_ylim(lo, hi)
    off = int(np.sum((r < lo) | (r > hi)))
    if off:
        ax.text(0.99, 0.02, f"{off} per-frame point(s) off scale", transform=ax.transAxes,
                ha="right", va="bottom", fontsize="x-small", color="0.4")  # fmt: skip


def _panel_series(name: str, value: Any, T: int) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as err:
        raise ConfigurationError(f"{name} must be an array of shape (T,) or (T, P)") from err
    if arr.ndim == 1:
        arr = arr[:, None]
    if arr.ndim != 2 or arr.shape[0] != T or arr.shape[1] < 1:
        raise ConfigurationError(
            f"{name} must have shape ({T},) or ({T}, P), got {np.shape(value)}"
        )
    if np.isinf(arr).any():
        raise ConfigurationError(f"{name} must hold finite numbers or NaN (gaps), got infinities")
    return arr
