"""Estimator modes side by side: DDCA, hybrid (DDCA -> Ipopt), Ipopt and the least-squares baseline.

Held-out data sets (``--sets``, default all three), each with N = 1, 2, 3 Gaussian loads and
0.1 mm marker noise, ``--n`` samples per N (default 70):

* ``d1``: seed scenario 2 (beta = 0, 0 <= alpha_i < pi/2, loads along d1), seeds ``--seed + N -
  1`` (default 2601..2603);
* ``d1d2``: the same with loads in any body direction (``directions = "d1d2"``), seeds
  2611..2613;
* ``offset``: the ``d1`` samples with every marker shifted by 0.5 mm in one random direction
  per sample (a registration error the model cannot represent);
* ``ghost``: the ``d1`` samples with one seen marker per sample replaced by a ghost 5-20 cm
  from it in a random direction (an optical tracker's ghost, as ``ctcr_est.mocap.simulate``
  makes them); not in the default ``--sets``. ``--marker-gate`` (mm or ``off``) is
  ``EstimatorOptions.marker_gate`` of every estimator (default 10 mm: the ghost is dropped).

The model is ``Estimator.pretrained("paper_2tube")`` (trained on the workspace scenario, seeds
12/13; calibrated on 1012). Hybrid and ipopt are given the true N; the ``(N chosen)`` rows are
not (hybrid: N from the DDCA profile's BIC; ipopt: BIC over 1..3). The baseline
(``solvers.baseline.estimate_baseline``, the seed paper's reference [6]) runs on the first
``--baseline-n`` samples per N of the ``d1`` set because it is slow.

Per mode and N: profile error (the paper's "RMSE", mean over samples of |f - f_true|, world
frame, N/m; mean and p95 over samples; also the body-frame mean), resultant-force error
|F - F_true| (N), centroid error (mm), RMS marker residual (mm), median and p95 latency (ms) and
the fraction with converged = False (for hybrid: the fallback rate to the DDCA estimate). The
DDCA accuracy figures use ``EstimatorOptions(ddca_frames="fit")`` (world frames from a forward
solve of the fitted mixture); its latency is timed on the default ``ddca_frames="unloaded"``
path, at a configuration seen before (the frames are cached per q) and, separately, at a new
one. Hybrid and ipopt are timed after one untimed warm-up solve per N (which builds and caches
the NLP). The "truth" row's residual is that of the true shape: the noise level.

Also per mode: the efficiency (median over samples of the resultant error divided by the markers'
Cramer-Rao RMS bound at the truth, ``solvers.inverse.marker_information``), the Laplace band's
coverage (profile points whose truth is inside +-1 / +-2 sigma) and the resultant covariance's
(resultants inside its 68.3 / 95.4 % ellipsoid), and for the hybrid how it used the prior.

Figures, never pass/fail: the goals of issues #6 (d1 set) and #13 are printed beside them.

Run: ``python benchmarks/modes.py [--sets d1,d1d2,offset] [--n 70] [--baseline-n 10]
[--out modes.md]``; the sets can run in separate processes (``--data`` shares the samples).
One BLAS thread.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # one BLAS thread, before numpy is imported

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import math  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from collections import Counter  # noqa: E402
from collections.abc import Callable  # noqa: E402
from dataclasses import dataclass, field  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402

import ctcr_est as ce  # noqa: E402
from ctcr_est.cli_common import add_band_width, add_marker_gate, add_marker_offset  # noqa: E402
from ctcr_est.cli_common import add_compile as cli_add_compile  # noqa: E402
from ctcr_est.metrics import force_centroid, profile_error, resultant_force  # noqa: E402

NOISE = 1e-4  # m
OFFSET = 5e-4  # m: the calibration-offset set's shift of every marker
GHOST = (0.05, 0.2)  # m: how far the ghost set's ghost lies from its marker (uniform)
CHI2_3 = (3.527, 8.025)  # chi^2 with 3 degrees of freedom: 68.27 % and 95.45 % points
SETS = {
    "d1": "scenario 2, loads along d1 (the seed paper's)",
    "d1d2": "scenario 2 with directions = 'd1d2' (loads in any body direction)",
    "offset": f"the d1 samples with every marker shifted by {OFFSET * 1e3:g} mm (one random "
    "direction per sample): a registration error",
    "ghost": f"the d1 samples with one marker per sample moved {GHOST[0] * 1e2:g}-"
    f"{GHOST[1] * 1e2:g} cm in a random direction (a tracker's ghost)",
}
SEED_STEP = {"d1": 0, "d1d2": 10, "offset": 0, "ghost": 0}  # offset, ghost reuse the d1 samples


@dataclass
class Record:
    """Per-sample figures of one mode on one N (lists of floats)."""

    prof: list[float] = field(default_factory=list)
    prof_body: list[float] = field(default_factory=list)
    res: list[float] = field(default_factory=list)
    cen: list[float] = field(default_factory=list)
    resid: list[float] = field(default_factory=list)
    lat: list[float] = field(default_factory=list)
    failed: list[bool] = field(default_factory=list)
    rows: list[int] = field(default_factory=list)
    statuses: list[str] = field(default_factory=list)
    cover1: list[float] = field(default_factory=list)  # profile points inside +-1 sigma
    cover2: list[float] = field(default_factory=list)
    rcover1: list[bool] = field(default_factory=list)  # resultant inside its 68.3 % ellipsoid
    rcover2: list[bool] = field(default_factory=list)
    chosen: list[int] = field(default_factory=list)  # the N an estimator chose
    paths: list[str] = field(default_factory=list)  # the hybrid's prior path

    def add(self, r: ce.ForceEstimate, truth: dict[str, np.ndarray], row: int) -> None:
        if r.f_body_std is not None and r.converged:
            z = np.abs(r.f_body - truth["f_body"]) / np.maximum(r.f_body_std, 1e-15)
            self.cover1.append(float(np.mean(z <= 1.0)))
            self.cover2.append(float(np.mean(z <= 2.0)))
        if r.resultant_cov is not None and r.converged:
            e = r.resultant - truth["F"]
            d2 = float(e @ np.linalg.pinv(r.resultant_cov) @ e)
            self.rcover1.append(d2 <= CHI2_3[0])
            self.rcover2.append(d2 <= CHI2_3[1])
        if r.loads is not None:
            self.chosen.append(r.loads.n)
        if r.prior:
            self.paths.append(r.prior)
        self.prof.append(float(profile_error(r.f_world, truth["f_world"])))
        self.prof_body.append(float(profile_error(r.f_body, truth["f_body"])))
        self.res.append(float(np.linalg.norm(r.resultant - truth["F"])))
        self.cen.append(abs(r.centroid - float(truth["centroid"])))
        self.resid.append(float(r.residual))
        self.failed.append(not r.converged)
        self.rows.append(row)
        if not r.converged:
            self.statuses.append(r.status)


COMPILE = {"mode": "wait"}
"""``--compile`` of this run (set by ``main``)."""


def add_compile(parser: argparse.ArgumentParser) -> None:
    """``--compile`` (``ctcr_est.cli_common.add_compile``) with the benchmarks' default."""
    cli_add_compile(
        parser, default="wait",
        help_text="the NLPs' derivatives compiled to C (solvers.compiled): wait (default: the "
        "warm-ups wait for their NLPs' libraries, NLPs first met later compile in the "
        "background, as for a user), background (the warm-ups do not wait either), off "
        "(CasADi's virtual machine only)",
    )  # fmt: skip


def compile_for_warmup() -> None:
    """Before a warm-up: the compile mode of ``--compile`` (``wait`` compiles its NLPs)."""
    from solvers import compiled

    compiled.configure(mode=COMPILE["mode"])


def compiled_after_warmup(log: Any) -> None:
    """After a warm-up: log how many NLPs run compiled (and how long their compiles took);
    NLPs met later compile in the background (unless ``--compile off``)."""
    from solvers import compiled
    from solvers.inverse.nlp import PROBLEM_CACHE

    probs = PROBLEM_CACHE.values()
    stats = compiled.stats()
    log(f"  compiled NLP derivatives ({compiled.compile_mode()}): "
        f"{sum(p.compiled for p in probs)} of {len(probs)} NLPs; this process so far: "
        f"{stats['compiled']} compiled ({stats['compile_s']:.0f} s), {stats['loaded']} from "
        "the cache")  # fmt: skip
    if COMPILE["mode"] == "wait":
        compiled.configure(mode="background")


def pct(values: list[float], q: float) -> float:
    a = np.asarray(values, dtype=float)
    a = a[np.isfinite(a)]
    return float(np.percentile(a, q)) if a.size else math.nan


def mean(values: list[float]) -> float:
    a = np.asarray(values, dtype=float)
    a = a[np.isfinite(a)]
    return float(a.mean()) if a.size else math.nan


def timed(
    fn: Callable[..., ce.ForceEstimate], *args: Any, **kw: Any
) -> tuple[ce.ForceEstimate, float]:
    t0 = time.perf_counter()
    r = fn(*args, **kw)
    return r, time.perf_counter() - t0


def dataset(name: str, n_peaks: int, n: int, seed: int, folder: Path, workers: int) -> ce.Dataset:
    """The held-out samples of set ``name`` (see ``SETS``) with ``n_peaks`` Gaussians."""
    sc = ce.load_scenario("scenario2")
    directions = "d1d2" if name == "d1d2" else "d1"
    seed += SEED_STEP[name]
    tag = "" if directions == "d1" else "_d1d2"
    return ce.generate_dataset(
        "paper_2tube",
        sc.replace(directions=directions),
        n=n,
        seed=seed,
        out=folder / f"s2{tag}_N{n_peaks}_n{n}_seed{seed}",
        workers=workers,
        n_peaks=n_peaks,
        marker_noise=NOISE,
        progress=False,
    )


def measured_markers(name: str, ds: ce.Dataset, n_peaks: int) -> np.ndarray:
    """The markers the estimators see: the data's, shifted for the offset set, one of them a
    ghost for the ghost set."""
    y = np.array(ds.markers, dtype=float)
    if name == "offset":
        d = np.random.default_rng(7000 + n_peaks).normal(size=(len(y), 1, 3))
        y = y + OFFSET * d / np.linalg.norm(d, axis=2, keepdims=True)
    if name == "ghost":
        rng = np.random.default_rng(7100 + n_peaks)
        for i in range(len(y)):
            k = int(rng.choice(np.flatnonzero(~np.isnan(y[i, :, 0]))))
            d = rng.normal(size=3)
            y[i, k] += rng.uniform(*GHOST) * d / np.linalg.norm(d)
    return y


def truth_of(ds: ce.Dataset, i: int) -> dict[str, np.ndarray]:
    s = ds.s_grid[i]
    fw = ds.f_world[i]
    return {
        "f_world": fw,
        "f_body": ds.f_body[i],
        "F": resultant_force(s, fw),
        "centroid": force_centroid(s, fw),
    }


def resultant_crb(robot: ce.Robot, q: ce.Configuration, loads: ce.GaussianLoads,
                  s_markers: np.ndarray, s_grid: np.ndarray) -> float:  # fmt: skip
    """Cramer-Rao bound on the RMS resultant-force error (N) from the markers alone.

    ``sqrt(trace(G I^-1 G^T))`` with ``I`` the markers' Fisher information on the load
    parameters (``solvers.inverse.marker_information``, noise ``NOISE``, N, c and the
    registration known) and ``G``
    the Jacobian of the world-frame resultant at the true shape's frames: the smallest RMS error
    any unbiased estimate from these markers can have.
    """
    from solvers.inverse import InverseOptions, marker_information

    # the bound with the registration known (no marker offset estimated): the tighter one
    info = marker_information(robot, q, loads, s_markers,
                              InverseOptions(marker_noise=NOISE, marker_offset="none"))  # fmt: skip
    R = ce.solve_shape(robot, q, loads).frames(s_grid)[:, :, :2]  # (n, 3, 2)
    dF = np.einsum("nid,ndp->nip", R, loads.profile_jacobian(s_grid))  # world profile / theta
    J_F = resultant_force(s_grid, np.moveaxis(dF, 2, 0)).T  # (3, 3N)
    cov = np.linalg.pinv(info)
    return float(np.sqrt(np.trace(J_F @ cov @ J_F.T)))


def rms(values: list[float]) -> float:
    a = np.asarray(values, dtype=float)
    a = a[np.isfinite(a)]
    return float(np.sqrt(np.mean(a**2))) if a.size else math.nan


def run_n(
    set_name: str,
    n_peaks: int,
    ds: ce.Dataset,
    est: ce.Estimator,
    baseline_n: int,
    log: Callable[[str], None],
    marker_offset: str = "auto",
    marker_gate: float | None = 0.01,
    band_width_std: float = 0.0,
) -> dict[str, Record]:
    """Every mode on every sample of ``ds``; returns one :class:`Record` per row of the table
    (``marker_offset``, ``band_width_std``: ``EstimatorOptions`` fields of the optimisations;
    ``marker_gate``: ``EstimatorOptions.marker_gate`` of every estimator)."""
    ddca_fast = ce.Estimator(est.robot, "ddca", model=est.model,
                             options=ce.EstimatorOptions(marker_gate=marker_gate))  # fmt: skip
    ddca_fit = ce.Estimator(
        est.robot,
        "ddca",
        model=est.model,
        options=ce.EstimatorOptions(ddca_frames="fit", n_loads=n_peaks, marker_gate=marker_gate),
    )
    opt = ce.EstimatorOptions(marker_offset=marker_offset, marker_gate=marker_gate,
                              band_width_std=band_width_std)  # fmt: skip
    opt_n = dataclasses.replace(opt, n_loads=n_peaks)
    hybrid = ce.Estimator(est.robot, "hybrid", model=est.model, options=opt_n)
    ipopt = ce.Estimator(est.robot, "ipopt", options=opt_n)
    hybrid_free = ce.Estimator(est.robot, "hybrid", model=est.model, options=opt)  # N from DDCA
    ipopt_free = ce.Estimator(est.robot, "ipopt", options=opt)  # N by BIC over 1..3
    names = ("truth", "ddca", "ddca new q", "hybrid", "ipopt", "hybrid (N chosen)",
             "ipopt (N chosen)", "baseline", "markers CRB")  # fmt: skip
    recs = {k: Record() for k in names}
    from solvers.baseline import estimate_baseline

    markers = measured_markers(set_name, ds, n_peaks)
    # the warm-up builds the NLPs: the data's own markers (a ghost may be refused)
    y0, q0, s0 = ds.markers[0], ce.Configuration.from_vector(ds.q[0]), ds.s_markers[0]
    compile_for_warmup()
    for e in (hybrid, ipopt, ddca_fit, hybrid_free):  # warm-up: builds the NLPs for this N
        e.estimate(y0, q0, s0)
    compiled_after_warmup(log)
    q_other = ce.Configuration(alpha=tuple(a + 1e-3 for a in q0.alpha), beta=q0.beta)
    ddca_fast.estimate(y0, q_other, s0)  # warm-up at a q not in the data (keeps "new q" new)
    t_start = time.perf_counter()
    for i in range(len(ds)):
        y, s = markers[i], ds.s_markers[i]
        q = ce.Configuration.from_vector(ds.q[i])
        truth = truth_of(ds, i)
        seen = ~np.isnan(y).any(axis=1)
        recs["truth"].resid.append(
            float(np.sqrt(np.mean(np.sum((y[seen] - ds.markers_clean[i][seen]) ** 2, axis=1))))
        )
        loads = ce.GaussianLoads(*(tuple(v) for v in np.asarray(ds.loads[i]).T))
        recs["markers CRB"].res.append(resultant_crb(est.robot, q, loads, s, ds.s_grid[i]))
        try:  # a ghost with the gate off may be refused (the reach check)
            _, t_new = timed(ddca_fast.estimate, y, q, s)
            _, t_seen = timed(ddca_fast.estimate, y, q, s)
            r = ddca_fit.estimate(y, q, s)
        except ce.CtcrError as err:
            log(f"  ddca raised on sample {i}: {err}")
            recs["ddca"].failed.append(True)
            recs["ddca"].statuses.append(f"raised {type(err).__name__}")
        else:
            recs["ddca new q"].lat.append(t_new)
            recs["ddca"].add(r, truth, i)
            recs["ddca"].lat.append(t_seen)
        for name, e in (("hybrid", hybrid), ("ipopt", ipopt), ("hybrid (N chosen)", hybrid_free),
                        ("ipopt (N chosen)", ipopt_free)):  # fmt: skip
            try:
                r, t = timed(e.estimate, y, q, s)
            except ce.CtcrError as err:
                log(f"  {name} raised on sample {i}: {err}")
                recs[name].failed.append(True)
                recs[name].statuses.append(f"raised {type(err).__name__}")
                continue
            recs[name].add(r, truth, i)
            recs[name].lat.append(t)
        if i < baseline_n:
            try:
                r, t = timed(estimate_baseline, est.robot, q, y, n_peaks, s_markers=s)
            except ce.CtcrError as err:
                log(f"  baseline failed on sample {i}: {err}")
                recs["baseline"].failed.append(True)
            else:
                recs["baseline"].add(r, truth, i)
                recs["baseline"].lat.append(t)
        if (i + 1) % 10 == 0 or i + 1 == len(ds):
            log(
                f"  {set_name} N = {n_peaks}: {i + 1}/{len(ds)} samples "
                f"({time.perf_counter() - t_start:.0f} s)"
            )
    return recs


COLUMNS = (
    "mode",
    "n",
    "profile err mean",
    "p95",
    "body mean",
    "resultant err (N)",
    "RMS (N)",
    "efficiency",
    "centroid err (mm)",
    "residual (mm)",
    "latency median (ms)",
    "p95 (ms)",
    "+-1 sigma",
    "+-2 sigma",
    "F in 68/95 %",
    "not converged",
)


def fmt(v: float, digits: int = 4) -> str:
    return "-" if not math.isfinite(v) else f"{v:.{digits}g}"


def efficiency(r: Record, crb: list[float]) -> float:
    """Median over samples of |F - F_true| / (the markers' Cramer-Rao RMS bound)."""
    if not r.res or not crb:
        return math.nan
    ratios = [e / crb[j] for e, j in zip(r.res, r.rows) if crb[j] > 0]
    return float(np.median(ratios)) if ratios else math.nan


def share(values: list[Any]) -> str:
    return "-" if not values else f"{100 * float(np.mean(values)):.1f} %"


def table_rows(recs: dict[str, Record]) -> list[list[str]]:
    rows = []
    crb = recs["markers CRB"].res
    for name, r in recs.items():
        n = len(r.prof) if r.prof else len(r.resid) or len(r.res) or len(r.lat)
        if n == 0 and not r.failed:
            continue
        fallback = "-"
        if name.startswith(("hybrid", "ipopt", "baseline")) and r.failed:
            fallback = f"{100 * np.mean(r.failed):.1f} %"
        rcov = "-"
        if r.rcover1:
            rcov = f"{100 * np.mean(r.rcover1):.0f}/{100 * np.mean(r.rcover2):.0f}"
        rows.append(
            [
                name + {"ddca": " (fit frames)", "markers CRB": " (bound)"}.get(name, ""),
                str(max(n, len(r.failed))),
                fmt(mean(r.prof)),
                fmt(pct(r.prof, 95)),
                fmt(mean(r.prof_body)),
                fmt(mean(r.res)),
                fmt(rms(r.res)),
                "-" if name == "markers CRB" else fmt(efficiency(r, crb), 3),
                fmt(1e3 * mean(r.cen), 3),
                fmt(1e3 * mean(r.resid), 3),
                fmt(1e3 * pct(r.lat, 50), 3),
                fmt(1e3 * pct(r.lat, 95), 3),
                share(r.cover1),
                share(r.cover2),
                rcov,
                fallback,
            ]
        )
    return rows


def selection_rows(recs: dict[str, Record], n_true: int) -> list[str]:
    """Model selection: how often the chosen N is the true one, and the price of choosing."""
    out = []
    for free, fixed in (("hybrid (N chosen)", "hybrid"), ("ipopt (N chosen)", "ipopt")):
        r = recs[free]
        if not r.chosen:
            continue
        counts = Counter(r.chosen)
        out.append(
            f"{free}: chosen N = {n_true} in {100 * counts[n_true] / len(r.chosen):.1f} % "
            f"({', '.join(f'N={k}: {v}' for k, v in sorted(counts.items()))}); profile error "
            f"{mean(r.prof):.4f} N/m with the chosen N vs {mean(recs[fixed].prof):.4f} with the "
            f"true N; resultant {mean(r.res):.4f} vs {mean(recs[fixed].res):.4f} N"
        )
    paths = Counter(recs["hybrid"].paths)
    if paths:
        out.append("hybrid prior: " + ", ".join(f"{k} {v}" for k, v in sorted(paths.items())))
    return out


def failure_summary(recs: dict[str, Record]) -> str:
    """One line per mode with non-converged samples: their statuses and counts."""
    lines = []
    for name, r in recs.items():
        if r.statuses:
            counts = Counter(s[:70] for s in r.statuses)
            lines.append(
                f"{name} not converged: " + "; ".join(f"{k} x{v}" for k, v in counts.items())
            )
    return "".join("\n" + ln for ln in lines)


def render(rows: list[list[str]], markdown: bool) -> str:
    if markdown:
        lines = ["| " + " | ".join(COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
        lines += ["| " + " | ".join(r) + " |" for r in rows]
        return "\n".join(lines)
    widths = [max(len(c), *(len(r[j]) for r in rows)) for j, c in enumerate(COLUMNS)]
    out = [
        "  ".join(c.rjust(w) if j else c.ljust(w) for j, (c, w) in enumerate(zip(COLUMNS, widths)))
    ]
    for r in rows:
        out.append(
            "  ".join(v.rjust(w) if j else v.ljust(w) for j, (v, w) in enumerate(zip(r, widths)))
        )
    return "\n".join(out)


def goals(all_recs: dict[int, dict[str, Record]]) -> list[list[str]]:
    """(goal, measured, met) rows."""
    out = []

    def row(goal: str, measured: str, ok: bool | None) -> None:
        out.append([goal, measured, "-" if ok is None else ("met" if ok else "NOT met")])

    for N, recs in all_recs.items():
        d, h = mean(recs["ddca"].prof), mean(recs["hybrid"].prof)
        limit = 0.5 if N == 1 else 1.0
        row(
            f"N={N}: hybrid profile err <= {limit:g} x DDCA",
            f"{h:.4f} / {d:.4f} = {h / d:.2f} x",
            h <= limit * d,
        )
    for N, recs in all_recs.items():
        d, h = mean(recs["ddca"].res), mean(recs["hybrid"].res)
        row(
            f"N={N}: hybrid resultant err <= 0.5 x DDCA",
            f"{h:.5f} / {d:.5f} N = {h / d:.2f} x",
            h <= 0.5 * d,
        )
    for N, recs in all_recs.items():
        # what fusing the DDCA with the markers can reach at best (Gaussian approximation, van
        # Trees): a prior of the DDCA's RMS error a and the markers' per-sample Cramer-Rao bound
        # b_i combine to a b_i / sqrt(a^2 + b_i^2); halving a needs b_i <= a / sqrt(3)
        a = rms(recs["ddca"].res)
        b = np.asarray(recs["markers CRB"].res)
        fused = float(np.sqrt(np.mean(a**2 * b**2 / (a**2 + b**2))))
        h = rms(recs["hybrid"].res)
        row(
            f"N={N}:   bound on hybrid/DDCA resultant (RMS; DDCA prior + markers' CRB)",
            f">= {fused / a:.2f} x (hybrid {h / a:.2f} x); CRB median {np.median(b):.4f} N vs "
            f"DDCA RMS {a:.4f} N; halving possible in {int(np.sum(b <= a / math.sqrt(3)))}"
            f"/{b.size}",
            None,
        )
    for N, recs in all_recs.items():
        noise, h = mean(recs["truth"].resid), mean(recs["hybrid"].resid)
        row(
            f"N={N}: hybrid marker residual at the noise level (<= 1.1 x truth's)",
            f"{1e3 * h:.4f} / {1e3 * noise:.4f} mm = {h / noise:.2f} x",
            h <= 1.1 * noise,
        )
    failed = [f for recs in all_recs.values() for f in recs["hybrid"].failed]
    rate = float(np.mean(failed)) if failed else math.nan
    row(
        "hybrid fallback rate < 2 %",
        f"{100 * rate:.1f} % ({sum(failed)}/{len(failed)})",
        rate < 0.02,
    )
    lat_h = [t for recs in all_recs.values() for t in recs["hybrid"].lat]
    med_h = pct(lat_h, 50)
    row("hybrid median latency <= 20 ms", f"{1e3 * med_h:.1f} ms", med_h <= 0.020)
    lat_b = [t for recs in all_recs.values() for t in recs["baseline"].lat]
    if lat_b:
        # same samples as the baseline's for the ratio
        lat_hs = [
            recs["hybrid"].lat[j] for recs in all_recs.values() for j in recs["baseline"].rows
        ]
        ratio = pct(lat_b, 50) / pct(lat_hs, 50)
        row(
            "hybrid >= 100 x faster than the baseline (medians, same samples)",
            f"{1e3 * pct(lat_b, 50):.0f} ms / {1e3 * pct(lat_hs, 50):.1f} ms = {ratio:.0f} x",
            ratio >= 100,
        )
    else:
        row("hybrid >= 100 x faster than the baseline", "baseline not run", None)
    lat_d = [t for recs in all_recs.values() for t in recs["ddca"].lat]
    lat_dn = [t for recs in all_recs.values() for t in recs["ddca new q"].lat]
    row(
        "DDCA end-to-end median <= 0.5 ms (q seen before)",
        f"{1e3 * pct(lat_d, 50):.3f} ms",
        pct(lat_d, 50) <= 0.5e-3,
    )
    row(
        "  (for reference: DDCA at a new q, unloaded frames solved)",
        f"{1e3 * pct(lat_dn, 50):.2f} ms",
        None,
    )
    return out


def goals_13(all_recs: dict[tuple[str, int], dict[str, Record]]) -> list[list[str]]:
    """(goal, measured, met) rows of issue #13, per data set and N."""
    out = []

    def row(goal: str, measured: str, ok: bool | None) -> None:
        out.append([goal, measured, "-" if ok is None else ("met" if ok else "NOT met")])

    for (name, N), recs in all_recs.items():
        for key, label, unit in (("prof", "profile", "N/m"), ("res", "resultant", "N")):
            d, i, h = (mean(getattr(recs[m], key)) for m in ("ddca", "ipopt", "hybrid"))
            best = min(d, i)
            row(
                f"{name} N={N}: hybrid {label} err <= 1.05 x min(DDCA, Ipopt)",
                f"{h:.4g} / min({d:.4g}, {i:.4g}) {unit} = {h / best:.2f} x",
                h <= 1.05 * best,
            )
    lat = {name: [] for name, _ in all_recs}
    fail = {name: [] for name, _ in all_recs}
    for (name, _), recs in all_recs.items():
        lat[name] += recs["hybrid"].lat
        fail[name] += recs["hybrid"].failed
    for name in lat:
        med, p95 = pct(lat[name], 50), pct(lat[name], 95)
        row(f"{name}: hybrid latency median <= 20 ms, p95 <= 60 ms",
            f"{1e3 * med:.1f} / {1e3 * p95:.1f} ms", med <= 0.020 and p95 <= 0.060)  # fmt: skip
        rate = float(np.mean(fail[name])) if fail[name] else math.nan
        row(f"{name}: hybrid fallback < 2 %", f"{100 * rate:.1f} % ({sum(fail[name])}"
            f"/{len(fail[name])})", rate < 0.02)  # fmt: skip
    for (name, N), recs in all_recs.items():
        for m in ("ipopt", "hybrid"):
            c1, c2 = mean(recs[m].cover1), mean(recs[m].cover2)
            row(f"{name} N={N}: {m} band +-1 sigma in 60-76 %, +-2 sigma in 90-98 %",
                f"{100 * c1:.1f} % / {100 * c2:.1f} %",
                0.60 <= c1 <= 0.76 and 0.90 <= c2 <= 0.98)  # fmt: skip
    for (name, N), recs in all_recs.items():
        if N == 1:
            eff = efficiency(recs["ipopt"], recs["markers CRB"].res)
            row(f"{name} N=1: Ipopt median resultant error <= 1.5 x Cramer-Rao", f"{eff:.2f} x",
                eff <= 1.5)  # fmt: skip
    for (name, N), recs in all_recs.items():
        for m in ("ipopt (N chosen)", "hybrid (N chosen)"):
            ch = recs[m].chosen
            rate = float(np.mean(np.asarray(ch) == N)) if ch else math.nan
            row(f"{name} N={N}: {m}: chosen N correct" + (" >= 80 %" if N == 1 else ""),
                f"{100 * rate:.1f} %", rate >= 0.8 if N == 1 else None)  # fmt: skip
    return out


def print_goals(title: str, g: list[list[str]], md: list[str]) -> None:
    width = max(len(r[0]) for r in g)
    mwidth = max(len(r[1]) for r in g)
    print(f"\n## {title}")
    for goal, measured, ok in g:
        print(f"{goal.ljust(width)}  {measured.ljust(mwidth)}  {ok}")
    md.append(
        f"## {title}\n\n| goal | measured | |\n|---|---|---|\n"
        + "\n".join(f"| {a} | {b} | {c} |" for a, b, c in g)
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--n", type=int, default=70, help="samples per peak count (default 70)")
    parser.add_argument("--peaks", default="1,2,3", help="peak counts (default 1,2,3)")
    parser.add_argument("--sets", default="d1,d1d2,offset", help=f"data sets, of {list(SETS)}")
    parser.add_argument("--seed", type=int, default=2601, help="seed of N = 1 (N uses seed+N-1)")
    parser.add_argument("--baseline-n", type=int, default=10, help="baseline samples per N (d1)")
    parser.add_argument("--data", default=None, help="dataset folder to keep/reuse (default tmp)")
    parser.add_argument("--workers", type=int, default=1, help="dataset generation processes")
    parser.add_argument("--out", default=None, help="write the tables as markdown")
    add_marker_offset(parser)  # EstimatorOptions.marker_offset of hybrid and ipopt
    add_marker_gate(parser)  # EstimatorOptions.marker_gate of every estimator
    add_band_width(parser)
    add_compile(parser)
    args = parser.parse_args(argv)
    COMPILE["mode"] = args.compile
    peaks = [int(v) for v in args.peaks.split(",")]
    sets = args.sets.split(",")
    unknown = [s for s in sets if s not in SETS]
    if unknown:
        parser.error(f"unknown set(s) {unknown}; known: {list(SETS)}")

    def log(msg: str) -> None:
        print(msg, file=sys.stderr, flush=True)

    import torch

    torch.set_num_threads(1)
    header = [
        f"# Estimator modes on held-out scenario 2 data: sets {sets}, N = {args.peaks}, "
        f"{args.n} samples per N, marker noise {NOISE * 1e3:g} mm, seeds {args.seed}.."
        f"{args.seed + len(peaks) - 1} (d1d2: +10)",
        f"# machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores "
        f"(shared), python {platform.python_version()}, numpy {np.__version__}, one BLAS thread",
        "# model: Estimator.pretrained('paper_2tube'); hybrid/ipopt/baseline given the true N; "
        "'(N chosen)': N not given (hybrid: from the DDCA profile; ipopt: BIC over 1..3); "
        f"baseline on the first {args.baseline_n} samples per N of the d1 set; marker offset "
        f"marker_offset={args.marker_offset!r} (hybrid and ipopt); marker_gate="
        f"{args.marker_gate!r} m (every estimator); NLP derivatives compiled: "
        f"{args.compile!r}; band_width_std={args.band_width_std:g} (hybrid and ipopt)",
        "# DDCA accuracy with ddca_frames='fit' (world frames of the fitted mixture's forward "
        "solve); DDCA latency on the default ddca_frames='unloaded' path",
        "# profile err: mean over samples of |f - f_true| (world frame, N/m), mean and p95 over "
        "samples; body mean: the same in body components; efficiency: median over samples of "
        "the resultant error over the markers' Cramer-Rao RMS bound (the 'markers CRB' row); "
        "+-1/2 sigma: profile points whose truth lies inside the band; F in 68/95 %: resultants "
        "inside the 68.3 / 95.4 % ellipsoid of resultant_cov; residual: RMS marker residual; "
        "'truth' = residual of the true shape (the noise level); not converged: converged=False "
        "(hybrid: fell back to the DDCA estimate)",
    ]
    print("\n".join(header), flush=True)
    est = ce.Estimator.pretrained("paper_2tube", mode="ddca")
    all_recs: dict[tuple[str, int], dict[str, Record]] = {}
    md = ["\n".join(h.lstrip("# ") + "  " for h in header)]
    with tempfile.TemporaryDirectory(prefix="ctcr-modes-") as tmp:
        folder = Path(args.data) if args.data else Path(tmp)
        for name in sets:
            for N in peaks:
                t0 = time.perf_counter()
                ds = dataset(name, N, args.n, args.seed + N - 1, folder, args.workers)
                log(f"{name} N = {N}: {len(ds)} samples ready in {time.perf_counter() - t0:.1f} s")
                base_n = args.baseline_n if name == "d1" else 0
                recs = all_recs[(name, N)] = run_n(
                    name,
                    N,
                    ds,
                    est,
                    base_n,
                    log,
                    args.marker_offset,
                    args.marker_gate,
                    args.band_width_std,
                )
                rows = table_rows(recs)
                why = failure_summary(recs)
                sel = selection_rows(recs, N)
                title = f"{name} ({SETS[name]}), N = {N}"
                print(f"\n## {title}\n" + render(rows, markdown=False) + why, flush=True)
                print("\n".join(sel), flush=True)
                md.append(f"## {title}\n\n" + render(rows, markdown=True)
                          + why.replace("\n", "\n\n") + "\n\n" + "  \n".join(sel))  # fmt: skip
    d1 = {N: recs for (name, N), recs in all_recs.items() if name == "d1"}
    if d1:
        print_goals("Goals of issue #6 (d1 set)", goals(d1), md)
    print_goals("Goals of issue #13", goals_13(all_recs), md)
    if args.out:
        Path(args.out).write_text("\n\n".join(md) + "\n")
        print(f"\nmarkdown written to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
