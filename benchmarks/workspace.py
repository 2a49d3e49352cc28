"""The shipped model on held-out data of the robot's whole workspace (issue #12).

Held-out data: ``configs/scenarios/workspace.toml`` (any rotation, tubes retracted up to half,
loads in any body-frame direction, c log-uniform in 500-3000 1/m^2, 0.1 mm marker noise, 0-3 of
12 markers missing) with exactly N = 1, 2, 3 Gaussians, ``--n`` samples per N (default 300),
seeds ``--seed + N`` (default 2001..2003: the training TOML's test seeds; the model was trained
on seed 12 and calibrated on seed 1012).

Rows per N:

* ``ddca``: ``Estimator.pretrained("paper_2tube")`` (or ``--checkpoint``) in real-time mode,
  default marker layout (the kinematics table serves the unloaded markers), q changing every
  frame (every sample has its own q); latency of that call ("new q") and of a second call at the
  same q ("same q"). Its marker residual comes from a forward solve of the mixture fitted to
  its profile (``ddca_frames="fit"``, untimed).
* ``hybrid``: DDCA -> Ipopt with the true N (``Estimator(mode="hybrid", n_loads=N)``).
* ``ipopt``: Ipopt cold (linear-response start) with the true N and c fixed at 1000.
* ``old (scenario 2)``: the previously shipped model (raw encoding, scenario 2 only), given with
  ``--old``; frames with more missing markers than it tolerates raise and are counted.
* ``zero``: the zero profile.

Columns: profile error (mean over the profile of |f - f_true|, world frame, N/m; mean and p95
over samples), resultant-force error |F - F_true| (mN), centroid error (mm, arc length), RMS
marker residual (mm), latency median / p95 (ms), failures. Then: the profile error binned by the
largest marker deflection of the sample (|p_clean - p0|, mm), the uncertainty head's coverage
(fraction of profile points whose truth lies within +-1 and +-2 sigma, body components), and the
missing-marker check (the same samples with all 12 markers and with 3 random ones removed).

Run: ``python benchmarks/workspace.py [--n 300] [--peaks 1,2,3] [--old OLD.safetensors]
[--json part.json]``; to use both cores run two processes on disjoint ``--peaks`` with
``--json`` and join them with ``--merge a.json b.json --out workspace.md``. One BLAS thread.
Figures, never pass/fail: the issue's goals are printed beside them.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # one BLAS thread, before numpy is imported

import argparse  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from collections import Counter  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402

# the estimator-modes benchmark's summary helpers (this script's folder is on sys.path)
from modes import (  # noqa: E402
    COMPILE,
    add_compile,
    compile_for_warmup,
    compiled_after_warmup,
    fmt,
    mean,
    pct,
)

import ctcr_est as ce  # noqa: E402
from ctcr_est.cli_common import add_band_width, add_marker_offset  # noqa: E402
from ctcr_est.metrics import force_centroid, profile_error, resultant_force  # noqa: E402

NOISE = 1e-4  # m
BINS = (0.0, 0.5, 1.0, 3.0, math.inf)  # largest marker deflection (mm)
METHODS = ("ddca", "hybrid", "ipopt", "old (scenario 2)", "zero")


def new_record() -> dict[str, list[Any]]:
    keys = (
        "row",
        "prof",
        "prof_body",
        "res",
        "cen",
        "resid",
        "lat",
        "lat_same",
        "failed",
        "status",
        "cover1",
        "cover2",
        "prior",
    )
    return {k: [] for k in keys}


def add(rec: dict[str, list[Any]], row: int, f_world: np.ndarray, f_body: np.ndarray,
        s: np.ndarray, truth: dict[str, Any], resid: float, lat: float,
        failed: bool = False, status: str = "") -> None:  # fmt: skip
    rec["row"].append(row)
    rec["prof"].append(float(profile_error(f_world, truth["f_world"])))
    rec["prof_body"].append(float(profile_error(f_body, truth["f_body"])))
    rec["res"].append(float(np.linalg.norm(resultant_force(s, f_world) - truth["F"])))
    c = float(force_centroid(s, f_world))
    rec["cen"].append(abs(c - truth["centroid"]) if math.isfinite(c) else math.nan)
    rec["resid"].append(float(resid))
    rec["lat"].append(float(lat))
    rec["failed"].append(bool(failed))
    rec["status"].append(status)


def dataset(N: int, n: int, seed: int, folder: Path | None, workers: int) -> ce.Dataset:
    from ctcr_est.experiments import DatasetSpec, dataset_for

    spec = DatasetSpec("workspace", N, n, NOISE, seed)
    return dataset_for(spec, "paper_2tube", folder, workers)


def run_n(N: int, ds: ce.Dataset, est: ce.Estimator, old: ce.Estimator | None,
          methods: tuple[str, ...], log: Any, marker_offset: str = "auto",
          band_width_std: float = 0.0) -> dict[str, Any]:  # fmt: skip
    """Every method on every sample of ``ds`` (``marker_offset``, ``band_width_std``:
    ``EstimatorOptions`` fields of hybrid and ipopt)."""
    from ctcr_est.kinematics import UnloadedKinematics

    robot = est.robot
    recs = {m: new_record() for m in methods}
    ddca_fit = ce.Estimator(robot, "ddca", model=est.model,
                            options=ce.EstimatorOptions(ddca_frames="fit", n_loads=N))  # fmt: skip
    opt = ce.EstimatorOptions(n_loads=N, marker_offset=marker_offset,
                              band_width_std=band_width_std)  # fmt: skip
    hybrid = ce.Estimator(robot, "hybrid", model=est.model, options=opt)
    ipopt = ce.Estimator(robot, "ipopt", options=opt)
    kin = UnloadedKinematics(robot, cache_size=4)
    per_sample: dict[str, list[Any]] = {"max_deflection_mm": [], "n_missing": [],
                                        "cover1": [], "cover2": [], "sigma": [],
                                        "full": [], "drop3": []}  # fmt: skip
    rng = np.random.default_rng(1000 + N)
    y0, q0 = ds.markers[0], ds.q[0]
    compile_for_warmup()
    for name, e in (("hybrid", hybrid), ("ipopt", ipopt)):  # warm-up: builds the NLP for N
        if name in recs:
            try:
                e.estimate(y0, q0)
            except ce.CtcrError as err:
                log(f"  warm-up of {name} raised {err}")
    compiled_after_warmup(log)
    t_start = time.perf_counter()
    for i in range(len(ds)):
        y, q = ds.markers[i], ce.Configuration.from_vector(ds.q[i])
        s = ds.s_grid[i]
        truth = {"f_world": ds.f_world[i], "f_body": ds.f_body[i],
                 "F": resultant_force(s, ds.f_world[i])}  # fmt: skip
        truth["centroid"] = float(force_centroid(s, ds.f_world[i]))
        p0 = kin.shape(q).position(ds.s_markers[i])
        per_sample["max_deflection_mm"].append(
            float(1e3 * np.linalg.norm(ds.markers_clean[i] - p0, axis=1).max())
        )
        per_sample["n_missing"].append(int(np.isnan(y[:, 0]).sum()))
        if "ddca" in recs:
            t0 = time.perf_counter()
            r = est.estimate(y, q)
            t_new = time.perf_counter() - t0
            t0 = time.perf_counter()
            est.estimate(y, q)
            t_same = time.perf_counter() - t0
            fit = ddca_fit.estimate(y, q)
            add(recs["ddca"], i, r.f_world, r.f_body, s, truth, fit.residual, t_new)
            recs["ddca"]["lat_same"].append(t_same)
            if r.f_body_std is not None:
                err = np.abs(r.f_body - ds.f_body[i])
                per_sample["cover1"].append(float(np.mean(err <= r.f_body_std)))
                per_sample["cover2"].append(float(np.mean(err <= 2 * r.f_body_std)))
                per_sample["sigma"].append(float(r.f_body_std.mean()))
            # missing markers: all 12 (fresh noise) against 3 random ones removed
            full = ds.markers_clean[i] + rng.normal(0.0, NOISE, size=y.shape)
            drop = full.copy()
            drop[rng.choice(len(full), size=3, replace=False)] = np.nan
            per_sample["full"].append(float(profile_error(est.estimate(full, q).f_body,
                                                          ds.f_body[i])))  # fmt: skip
            per_sample["drop3"].append(float(profile_error(est.estimate(drop, q).f_body,
                                                           ds.f_body[i])))  # fmt: skip
        for name, e in (("hybrid", hybrid), ("ipopt", ipopt)):
            if name not in recs:
                continue
            t0 = time.perf_counter()
            try:
                r = e.estimate(y, q)
            except ce.CtcrError as err:
                recs[name]["failed"].append(True)
                recs[name]["status"].append(f"raised {type(err).__name__}")
                continue
            add(recs[name], i, r.f_world, r.f_body, s, truth, r.residual,
                time.perf_counter() - t0, not r.converged, r.status)  # fmt: skip
            if r.prior:
                recs[name]["prior"].append(r.prior)
            if r.f_body_std is not None:  # the Laplace band (issue #13 checks its coverage)
                err = np.abs(r.f_body - ds.f_body[i])
                recs[name]["cover1"].append(float(np.mean(err <= r.f_body_std)))
                recs[name]["cover2"].append(float(np.mean(err <= 2 * r.f_body_std)))
        if "old (scenario 2)" in recs and old is not None:
            t0 = time.perf_counter()
            try:
                r = old.estimate(y, q)
            except ce.CtcrError as err:
                recs["old (scenario 2)"]["failed"].append(True)
                recs["old (scenario 2)"]["status"].append(f"raised {type(err).__name__}")
            else:
                add(recs["old (scenario 2)"], i, r.f_world, r.f_body, s, truth, math.nan,
                    time.perf_counter() - t0)  # fmt: skip
        if "zero" in recs:
            z = np.zeros_like(ds.f_world[i])
            add(recs["zero"], i, z, np.zeros_like(ds.f_body[i]), s, truth, math.nan, 0.0)
        if (i + 1) % 25 == 0 or i + 1 == len(ds):
            log(f"  N = {N}: {i + 1}/{len(ds)} samples ({time.perf_counter() - t_start:.0f} s)")
    return {"records": recs, "samples": per_sample, "n": len(ds)}


def main_table(res: dict[str, Any]) -> list[list[str]]:
    rows = []
    for name, r in res["records"].items():
        n_fail = int(np.sum(r["failed"]))
        n_all = len(r["failed"])
        lat = fmt(1e3 * pct(r["lat"], 50), 3)
        if r["lat_same"]:
            lat += f" (same q {fmt(1e3 * pct(r['lat_same'], 50), 3)})"
        rows.append([
            name, str(n_all), fmt(mean(r["prof"])), fmt(pct(r["prof"], 95)),
            fmt(1e3 * mean(r["res"]), 3), fmt(1e3 * mean(r["cen"]), 3),
            fmt(1e3 * mean(r["resid"]), 3), lat, fmt(1e3 * pct(r["lat"], 95), 3),
            f"{n_fail}" + (f" ({100 * n_fail / n_all:.0f} %)" if n_all else ""),
        ])  # fmt: skip
    return rows


MAIN_COLUMNS = ("method", "n", "profile err mean (N/m)", "p95", "resultant err (mN)",
                "centroid err (mm)", "residual (mm)", "latency median (ms)", "p95 (ms)",
                "failed / not converged")  # fmt: skip


def binned(res: dict[str, Any]) -> tuple[list[str], list[list[str]]]:
    d = np.asarray(res["samples"]["max_deflection_mm"])
    labels = [f"{lo:g}-{hi:g} mm" if math.isfinite(hi) else f">= {lo:g} mm"
              for lo, hi in zip(BINS[:-1], BINS[1:])]  # fmt: skip
    counts = [int(((d >= lo) & (d < hi)).sum()) for lo, hi in zip(BINS[:-1], BINS[1:])]
    cols = ["method"] + [f"{lab} (n={c})" for lab, c in zip(labels, counts)]
    rows = []
    for name, r in res["records"].items():
        rowi = np.asarray(r["row"], dtype=int)
        prof = np.asarray(r["prof"], dtype=float)
        cells = [name]
        for lo, hi in zip(BINS[:-1], BINS[1:]):
            sel = (d[rowi] >= lo) & (d[rowi] < hi) if rowi.size else np.zeros(0, bool)
            cells.append(fmt(float(prof[sel].mean())) if sel.any() else "-")
        rows.append(cells)
    return cols, rows


def render(cols: Any, rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def goals(all_res: dict[int, dict[str, Any]]) -> list[list[str]]:
    out: list[list[str]] = []

    def row(goal: str, measured: str, ok: bool | None) -> None:
        out.append([goal, measured, "-" if ok is None else ("met" if ok else "NOT met")])

    for N, res in sorted(all_res.items()):
        rec = res["records"]
        if "ddca" not in rec:
            continue
        d = mean(rec["ddca"]["prof"])
        if "zero" in rec:
            z = mean(rec["zero"]["prof"])
            row(f"N={N}: DDCA profile err <= 0.6 x zero", f"{d:.4f} / {z:.4f} = {d / z:.2f} x",
                d <= 0.6 * z)  # fmt: skip
        if "ipopt" in rec and rec["ipopt"]["prof"]:
            rows_i = np.asarray(rec["ipopt"]["row"])
            dd = np.asarray(rec["ddca"]["prof"])[np.isin(rec["ddca"]["row"], rows_i)]
            ip = mean(rec["ipopt"]["prof"])
            row(f"N={N}: DDCA profile err <= 0.8 x Ipopt (cold)",
                f"{dd.mean():.4f} / {ip:.4f} = {dd.mean() / ip:.2f} x", dd.mean() <= 0.8 * ip)  # fmt: skip
        if "hybrid" in rec and rec["hybrid"]["res"]:
            rows_h = np.asarray(rec["hybrid"]["row"])
            dr = np.asarray(rec["ddca"]["res"])[np.isin(rec["ddca"]["row"], rows_h)].mean()
            hr = mean(rec["hybrid"]["res"])
            row(f"N={N}: DDCA resultant err <= 1.25 x hybrid",
                f"{1e3 * dr:.2f} / {1e3 * hr:.2f} mN = {dr / hr:.2f} x", dr <= 1.25 * hr)  # fmt: skip
        smp = res["samples"]
        if smp["cover1"]:
            c1, c2 = float(np.mean(smp["cover1"])), float(np.mean(smp["cover2"]))
            row(f"N={N}: +-1 sigma coverage in 60-76 %", f"{100 * c1:.1f} %", 0.60 <= c1 <= 0.76)
            row(f"N={N}: +-2 sigma coverage in 90-98 %", f"{100 * c2:.1f} %", 0.90 <= c2 <= 0.98)
        if smp["full"]:
            f, m3 = float(np.mean(smp["full"])), float(np.mean(smp["drop3"]))
            row(f"N={N}: 3 of 12 missing <= 1.2 x all 12 (body err)",
                f"{m3:.4f} / {f:.4f} = {m3 / f:.2f} x", m3 <= 1.2 * f)  # fmt: skip
        if N == 1:
            dmax = np.asarray(smp["max_deflection_mm"])
            rows_d = np.asarray(rec["ddca"]["row"])
            sel = dmax[rows_d] >= 3.0
            if sel.any():
                v = float(np.asarray(rec["ddca"]["prof"])[sel].mean())
                row("N=1, largest deflection >= 3 mm: DDCA profile err <= 0.08 N/m",
                    f"{v:.4f} (n={int(sel.sum())})", v <= 0.08)  # fmt: skip
        lat = rec["ddca"]
        row(
            f"N={N}: DDCA median latency, same q <= 0.1 ms",
            f"{1e3 * pct(lat['lat_same'], 50):.3f} ms",
            pct(lat["lat_same"], 50) <= 1e-4,
        )
        row(
            f"N={N}: DDCA median latency, new q every frame <= 1.5 ms",
            f"{1e3 * pct(lat['lat'], 50):.3f} ms",
            pct(lat["lat"], 50) <= 1.5e-3,
        )
    return out


def report(all_res: dict[int, dict[str, Any]], header: list[str]) -> str:
    md = ["\n".join(h + "  " for h in header)]
    for N, res in sorted(all_res.items()):
        md.append(f"### N = {N}\n\n" + render(MAIN_COLUMNS, main_table(res)))
        cols, rows = binned(res)
        md.append(f"Profile error (N/m) by the sample's largest marker deflection, N = {N}:\n\n"
                  + render(cols, rows))  # fmt: skip
        for name, r in res["records"].items():
            if r.get("cover1"):
                md.append(
                    f"{name} band (N = {N}): +-1 sigma holds {100 * np.mean(r['cover1']):.1f} % "
                    f"of the profile points, +-2 sigma {100 * np.mean(r['cover2']):.1f} % "
                    f"({len(r['cover1'])} samples with a band)."
                )
            if r.get("prior"):
                counts = Counter(r["prior"])
                md.append(f"{name} prior (N = {N}): "
                          + ", ".join(f"{k} {v}" for k, v in sorted(counts.items())) + ".")  # fmt: skip
        smp = res["samples"]
        if smp["cover1"]:
            md.append(
                f"Uncertainty (N = {N}): +-1 sigma holds {100 * np.mean(smp['cover1']):.1f} % of "
                f"the profile points, +-2 sigma {100 * np.mean(smp['cover2']):.1f} %; mean sigma "
                f"{np.mean(smp['sigma']):.3f} N/m. Missing markers (body-frame profile error): all "
                f"12 {np.mean(smp['full']):.4f}, 3 random ones removed {np.mean(smp['drop3']):.4f} "
                "N/m."
            )
    g = goals(all_res)
    md.append("### Goals (issue #12)\n\n" + render(("goal", "measured", ""), g))
    return "\n\n".join(md) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--checkpoint", default=None, help="model (default: the shipped one)")
    parser.add_argument("--old", default=None, help="the previous scenario-2 model, to compare")
    parser.add_argument("--n", type=int, default=300, help="samples per peak count")
    parser.add_argument("--peaks", default="1,2,3")
    parser.add_argument("--seed", type=int, default=2000, help="N uses seed + N")
    parser.add_argument("--methods", default=",".join(METHODS))
    parser.add_argument("--data", default="data/paper_2tube_default", help="dataset cache")
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--json", default=None, help="write the raw per-sample figures here")
    parser.add_argument("--merge", nargs="+", default=None, help="join --json files, report")
    parser.add_argument("--out", default=None, help="write the markdown report")
    add_marker_offset(parser)  # EstimatorOptions.marker_offset of hybrid and ipopt
    add_band_width(parser)
    add_compile(parser)
    args = parser.parse_args(argv)
    COMPILE["mode"] = args.compile

    def log(msg: str) -> None:
        print(msg, file=sys.stderr, flush=True)

    import torch

    torch.set_num_threads(1)
    header = [
        f"Workspace benchmark ({time.strftime('%Y-%m-%d')}): held-out workspace data, exactly N "
        f"Gaussians, 0.1 mm marker noise, 0-3 markers missing; seeds {args.seed}+N",
        f"machine: {platform.machine()}, {os.cpu_count()} cores, python "
        f"{platform.python_version()}, numpy {np.__version__}, torch {torch.__version__}, one "
        "BLAS/torch thread",
        "profile err: mean over the profile of |f - f_true| (world frame, N/m); resultant and "
        "centroid errors of the world-frame profile; hybrid and ipopt given the true N; "
        f"marker_offset={args.marker_offset!r}; NLP derivatives compiled: {args.compile!r}; "
        f"band_width_std={args.band_width_std:g}",
    ]
    all_res: dict[int, dict[str, Any]] = {}
    if args.merge:
        for path in args.merge:
            part = json.loads(Path(path).read_text())
            header = part.get("header", header)
            for k, v in part["results"].items():
                # parts may hold different methods on the same samples: join the records
                cur = all_res.setdefault(int(k), {"records": {}, "samples": v["samples"],
                                                  "n": v["n"]})  # fmt: skip
                cur["records"].update(v["records"])
                for name, vals in v["samples"].items():
                    if vals and not cur["samples"].get(name):
                        cur["samples"][name] = vals
    else:
        methods = tuple(m.strip() for m in args.methods.split(",") if m.strip())
        est = (ce.Estimator.load(args.checkpoint, mode="ddca") if args.checkpoint
               else ce.Estimator.pretrained("paper_2tube", mode="ddca"))  # fmt: skip
        old = ce.Estimator.load(args.old, mode="ddca") if args.old else None
        if old is None:
            methods = tuple(m for m in methods if m != "old (scenario 2)")
        header.append(f"model: {args.checkpoint or 'Estimator.pretrained(paper_2tube)'}"
                      + (f"; old model: {args.old}" if args.old else ""))  # fmt: skip
        for N in (int(v) for v in args.peaks.split(",")):
            t0 = time.perf_counter()
            ds = dataset(N, args.n, args.seed + N, Path(args.data) if args.data else None,
                         args.workers)  # fmt: skip
            log(f"N = {N}: {len(ds)} samples ready in {time.perf_counter() - t0:.1f} s")
            all_res[N] = run_n(N, ds, est, old, methods, log, args.marker_offset,
                               args.band_width_std)  # fmt: skip
        if args.json:
            Path(args.json).write_text(json.dumps({"header": header, "results": all_res}))
    text = report(all_res, header)
    print(text)
    if args.out:
        Path(args.out).write_text(text)
        log(f"markdown written to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
