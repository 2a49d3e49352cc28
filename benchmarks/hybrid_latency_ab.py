"""Paired hybrid latency: this checkout against a baseline checkout, sample by sample.

The machine's run-to-run spread (0.7-1.2x on the same code, docs/benchmarks.md) is larger than
most code changes, so two runs one after the other say little. Here two worker processes, one
per checkout, estimate the same samples in alternating order (the order flips every sample and
every repetition), so both see the same machine state. Printed per set: the medians of both,
the ratio of the medians and the median of the per-sample ratios, and every sample whose
estimate differs between the checkouts (sum |f_body| beyond 1e-6 relative).

The baseline is another commit checked out beside this one, e.g.::

    git worktree add /tmp/base HEAD~3
    python benchmarks/hybrid_latency_ab.py --baseline-tree /tmp/base --sets d1,offset,d1d2,workspace

Samples: the validation seeds (``--seed``, default 2801: modes.py's sets, N uses seed + N - 1;
the workspace set seed 3000 + N), not the held-out ones. Each worker uses its own checkout's
``benchmarks/modes.py`` and ``benchmarks/workspace.py`` for the data (the same seeds give the
same samples) and its own code for the estimates; both share the dataset folder.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

WORKER = r"""
import sys, time
from pathlib import Path
import numpy as np, torch
torch.set_num_threads(1)
sys.path.insert(0, "benchmarks")
import ctcr_est as ce
import modes
from solvers import compiled
n, seed, folder, mode = int(sys.argv[1]), int(sys.argv[2]), Path(sys.argv[3]), sys.argv[4]
compiled.configure(mode=mode)  # "wait": compiles during the warm-up, never while timed
est = ce.Estimator.pretrained("paper_2tube", mode="ddca")
cache = {}

def samples(name, N):
    if (name, N) not in cache:
        if name == "workspace":
            import workspace
            ds = workspace.dataset(N, n, 3000 + N, folder / "workspace", 1)
            y = np.array(ds.markers, dtype=float)
        else:
            ds = modes.dataset(name, N, n, seed + N - 1, folder / "modes", 1)
            y = modes.measured_markers(name, ds, N)
        opt = ce.EstimatorOptions(marker_offset="auto", marker_gate=0.01, n_loads=N)
        h = ce.Estimator(est.robot, "hybrid", model=est.model, options=opt)
        h.estimate(y[0], ce.Configuration.from_vector(ds.q[0]), ds.s_markers[0])  # builds
        cache[(name, N)] = (ds, y, h)
    return cache[(name, N)]

print("ready", flush=True)
for line in sys.stdin:
    name, N, i = line.split()
    ds, y, h = samples(name, int(N))
    i = int(i)
    q = ce.Configuration.from_vector(ds.q[i])
    t0 = time.perf_counter()
    r = h.estimate(y[i], q, ds.s_markers[i])
    t = time.perf_counter() - t0
    print(f"{t!r} {float(np.abs(r.f_body).sum())!r}", flush=True)
"""


class Worker:
    """One checkout's worker process (requests and answers one line each)."""

    def __init__(self, tree: Path, script: Path, n: int, seed: int, folder: Path,
                 compile_mode: str) -> None:  # fmt: skip
        env = dict(os.environ, PYTHONPATH=str(tree), OMP_NUM_THREADS="1",
                   OPENBLAS_NUM_THREADS="1")  # fmt: skip
        self.proc = subprocess.Popen(
            [sys.executable, str(script), str(n), str(seed), str(folder), compile_mode],
            cwd=tree, env=env, text=True,
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
        )  # fmt: skip
        if self._line() != "ready":
            raise SystemExit(f"the worker of {tree} did not start (run it by hand to see why)")

    def _line(self) -> str:
        assert self.proc.stdout is not None
        line = self.proc.stdout.readline()
        if not line:
            raise SystemExit("a worker stopped (run its estimate by hand to see why)")
        return line.strip()

    def ask(self, name: str, N: int, i: int) -> tuple[float, float]:
        """``(latency s, sum |f_body|)`` of sample ``i`` of set ``name`` with ``N`` loads."""
        assert self.proc.stdin is not None
        self.proc.stdin.write(f"{name} {N} {i}\n")
        self.proc.stdin.flush()
        t, chk = self._line().split()
        return float(t), float(chk)

    def close(self) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.close()
        self.proc.wait()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--baseline-tree", required=True, help="the baseline checkout")
    parser.add_argument("--sets", default="d1,offset,d1d2",
                        help="of d1, offset, d1d2 (modes.py) and workspace")  # fmt: skip
    parser.add_argument("--peaks", default="1,2,3")
    parser.add_argument("--n", type=int, default=30, help="samples per set and N")
    parser.add_argument("--seed", type=int, default=2801, help="modes.py's seed of N = 1")
    parser.add_argument("--reps", type=int, default=2, help="passes over the samples")
    parser.add_argument("--data", default=None, help="dataset folder to keep/reuse")
    parser.add_argument("--compile", default="wait", choices=("wait", "off"),
                        help="NLP derivatives compiled to C before timing (wait) or not (off)")  # fmt: skip
    args = parser.parse_args(argv)
    base = Path(args.baseline_tree).resolve()
    here = Path(__file__).resolve().parents[1]
    if not (base / "ctcr_est").is_dir():
        parser.error(f"--baseline-tree {base} is not a checkout of this project")
    sets = [s for s in args.sets.split(",") if s]
    unknown = [s for s in sets if s not in ("d1", "offset", "d1d2", "workspace")]
    if unknown:
        parser.error(f"unknown set(s) {unknown}")
    try:
        peaks = [int(v) for v in args.peaks.split(",")]
    except ValueError:
        parser.error(f"--peaks must be comma-separated integers, got {args.peaks!r}")
    if not all(1 <= N <= 3 for N in peaks):
        parser.error(f"--peaks must be in 1..3, got {args.peaks!r}")
    if args.n < 1 or args.reps < 1:
        parser.error(f"--n and --reps must be >= 1, got {args.n} and {args.reps}")
    with tempfile.TemporaryDirectory(prefix="ctcr-ab-") as tmp:
        folder = Path(args.data).resolve() if args.data else Path(tmp)
        script = Path(tmp) / "worker.py"
        script.write_text(WORKER)
        print(f"# hybrid latency, paired: this checkout ({here}) against {base}; "
              f"{args.n} samples per set and N, {args.reps} passes, validation seeds", flush=True)  # fmt: skip
        workers = {
            tag: Worker(tree, script, args.n, args.seed, folder, args.compile)
            for tag, tree in (("baseline", base), ("this", here))
        }
        print("| set | baseline median (ms) | this (ms) | ratio of medians | median paired "
              "ratio | samples differing |\n|---|---:|---:|---:|---:|---:|", flush=True)  # fmt: skip
        try:
            for name in sets:
                lat: dict[str, list[float]] = {"baseline": [], "this": []}
                differ = []
                for N in peaks:
                    for w in workers.values():
                        w.ask(name, N, 0)  # the data and the NLPs, before any timing
                    for rep in range(args.reps):
                        for i in range(args.n):
                            order = ("baseline", "this") if (i + rep) % 2 == 0 else (
                                "this", "baseline")  # fmt: skip
                            chk = {}
                            for tag in order:
                                t, chk[tag] = workers[tag].ask(name, N, i)
                                lat[tag].append(t)
                            a, b = chk["baseline"], chk["this"]
                            if rep == 0 and abs(a - b) > 1e-6 * max(1.0, abs(a)):
                                differ.append(f"N={N} #{i}: {a:.6g} vs {b:.6g}")
                mb, mt = np.median(lat["baseline"]), np.median(lat["this"])
                paired = np.median(np.asarray(lat["this"]) / np.asarray(lat["baseline"]))
                print(f"| {name} | {1e3 * mb:.2f} | {1e3 * mt:.2f} | {mt / mb:.3f} | "
                      f"{paired:.3f} | {len(differ)} |", flush=True)  # fmt: skip
                for d in differ:
                    print(f"  {name} {d} (sum |f_body|, N/m)", flush=True)
        finally:
            for w in workers.values():
                w.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
