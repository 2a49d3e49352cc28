"""Memory and time of reading a Motive CSV export: the streaming reader against an older one.

Writes a generated take of about ``--mb`` MB (Motive 1.24, millimetres, 12 labeled backbone
markers, 2 mostly empty unlabeled columns, a rigid body's rotation, position and marker error;
5 % dropouts), then reads it with :func:`ctcr_est.mocap.read_motive_csv` and with the reader of
git revision ``--baseline`` (the one that held every row as lists of strings), in the same
process. Prints the file size, the peak traced memory (``tracemalloc``: Python objects and
numpy buffers) and its ratio to the file size, and the read time (best of ``--repeats``, traced
separately so tracing does not slow it). Run: ``python benchmarks/motive_memory.py [--mb 50]``
(about 4 minutes at 50 MB on a 2-core machine, most of it tracing the old reader's strings).
"""

from __future__ import annotations

import argparse
import importlib.util
import platform
import subprocess
import sys
import tempfile
import time
import tracemalloc
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from ctcr_est.mocap import read_motive_csv

#: The last revision with the reader that read every row into lists of strings.
BASELINE = "03d4522f48a25ba89c01301705db0e3e5edd3686"


def write_take(path: Path, megabytes: float, seed: int = 0) -> int:
    """A Motive 1.24 export of about ``megabytes`` MB; returns the number of frames."""
    rng = np.random.default_rng(seed)
    groups = [("Rigid Body", "RB", "1", "Rotation", "XYZW"), ("Rigid Body", "RB", "1", "Position", "XYZ"),
              ("Rigid Body", "RB", "1", "Mean Marker Error", " ")]  # fmt: skip
    groups += [
        ("Marker", f"Robot:M{k + 1:02d}", f"1:{k + 1}", "Position", "XYZ") for k in range(12)
    ]
    groups += [
        ("Marker", f"Unlabeled {1000 + k}", str(1000 + k), "Position", "XYZ") for k in range(2)
    ]
    head = [[], [], [], [], []]
    for typ, name, mid, kind, axes in groups:
        for ax in axes:
            for row, cell in zip(head, (typ, name, mid, kind, ax.strip())):
                row.append(cell)
    T = int(megabytes * 1e6 / 455)  # about 455 bytes a frame
    rate = 120.0
    lines = [
        f"Format Version,1.24,Take Name,bench,Take Notes,,Capture Frame Rate,{rate:.6f},Export "
        f"Frame Rate,{rate:.6f},Capture Start Time,2026-12-15 10.00.00.000 AM,Capture Start "
        f"Frame,0,Total Frames in Take,{T},Total Exported Frames,{T},Rotation Type,Quaternion,"
        "Length Units,Millimeters,Coordinate Space,Global",
        "",
        ",".join(["", "Type", *head[0]]),
        ",".join(["", "Name", *head[1]]),
        ",".join(["", "ID", *head[2]]),
        ",".join(["", "", *head[3]]),
        ",".join(["Frame", "Time (Seconds)", *head[4]]),
    ]
    row_format = ",".join(["%d"] + ["%.6f"] * (1 + 8 + 14 * 3))
    with open(path, "w", encoding="utf-8", newline="\r\n") as fh:  # Motive writes CRLF
        fh.write("\n".join(lines) + "\n")
        chunk = 5000
        for a in range(0, T, chunk):
            n = min(a + chunk, T) - a
            markers = rng.normal(scale=100.0, size=(n, 12, 3)) + 200.0
            markers[rng.random((n, 12)) < 0.05] = np.nan  # dropouts
            unl = np.full((n, 2, 3), np.nan)
            seen = rng.random((n, 2)) < 0.1
            unl[seen] = rng.normal(scale=100.0, size=(int(seen.sum()), 3))
            frame = np.arange(a, a + n)
            table = np.column_stack([frame, frame / rate, rng.normal(size=(n, 4)),
                                     rng.normal(scale=50.0, size=(n, 3)), rng.random(n),
                                     markers.reshape(n, -1), unl.reshape(n, -1)])  # fmt: skip
            text = "\n".join(row_format % tuple(r) for r in table.tolist())
            fh.write(text.replace("nan", "") + "\n")  # a missing marker is an empty cell
    return T


def baseline_reader(rev: str) -> Callable[..., Any] | None:
    """``read_motive_csv`` of git revision ``rev``, or None when git cannot show it."""
    root = Path(__file__).resolve().parents[1]
    try:
        text = subprocess.run(
            ["git", "show", f"{rev}:ctcr_est/mocap/motive.py"],
            cwd=root, capture_output=True, text=True, check=True,
        ).stdout  # fmt: skip
    except (OSError, subprocess.CalledProcessError) as err:
        print(f"# no baseline: git show {rev[:10]} failed ({err})", file=sys.stderr)
        return None
    path = Path(tempfile.mkdtemp()) / "motive_baseline.py"
    path.write_text(text)
    spec = importlib.util.spec_from_file_location("ctcr_est.mocap._motive_baseline", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.read_motive_csv


def measure(read: Callable[..., Any], path: Path, repeats: int) -> tuple[float, float, Any]:
    """(peak traced bytes, best wall seconds, the trajectory read)."""
    tracemalloc.start()
    traj = read(path)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    del traj
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        traj = read(path)
        best = min(best, time.perf_counter() - t0)
    return peak, best, traj


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--mb", type=float, default=50.0, help="size of the generated take (MB)")
    parser.add_argument("--repeats", type=int, default=3, help="timed reads per reader")
    parser.add_argument("--baseline", default=BASELINE, help="git revision of the old reader")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "take.csv"
        T = write_take(path, args.mb)
        size = path.stat().st_size
        print(f"# Motive CSV memory: {size / 1e6:.1f} MB, {T} frames, 14 markers + a rigid body")
        print(f"# machine: {platform.processor() or platform.machine()}, "
              f"python {platform.python_version()}, numpy {np.__version__}")  # fmt: skip
        print("| reader | peak (MB) | peak / file | read (s) | MB/s |")
        print("|---|---:|---:|---:|---:|")
        readers: list[tuple[str, Callable[..., Any]]] = [("streaming (this tree)", read_motive_csv)]
        old = baseline_reader(args.baseline)
        if old is not None:
            readers.append((f"lists of rows ({args.baseline[:7]})", old))
        results = []
        for name, read in readers:
            peak, wall, traj = measure(read, path, args.repeats)
            results.append(traj)
            print(f"| {name} | {peak / 1e6:.1f} | {peak / size:.2f} | {wall:.2f} | "
                  f"{size / 1e6 / wall:.1f} |")  # fmt: skip
        if len(results) == 2:
            same = np.array_equal(results[0].positions, results[1].positions, equal_nan=True)
            print(f"# both readers give the same positions: {same}")


if __name__ == "__main__":
    main()
