"""Live NatNet tracking on loopback: frames/s, latency and dropped frames (issue #14).

A local fake NatNet 4.1 server (a thread) answers ``NAT_CONNECT`` and sends a simulated
recording of the paper robot (12 markers, 0.1 mm noise, 5 % dropouts) as a ``Robot`` marker
set at ``--rate`` Hz to the client's unicast data port; ``ctcr-est track --natnet`` (the CLI, in
this process) tracks it with the shipped DDCA and the Kalman filter until the stream stops.
Printed: frames sent, tracked, dropped (sent but never tracked), the client's median / p95
latency from packet received to tracked estimate, and the sustained rate. Figures, never
pass/fail; the goal (>= 240 frames/s, median <= 5 ms, none dropped) is printed beside them.

Run: ``python benchmarks/live_natnet.py [--rate 300] [--seconds 5]``.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # one BLAS thread, before numpy is imported

import argparse  # noqa: E402
import contextlib  # noqa: E402
import io  # noqa: E402
import multiprocessing  # noqa: E402
import platform  # noqa: E402
import socket  # noqa: E402
import struct  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402

import ctcr_est as ce  # noqa: E402
from ctcr_est.cli import main as cli_main  # noqa: E402
from ctcr_est.mocap.simulate import simulate_recording  # noqa: E402


def _sec(n: int, body: bytes) -> bytes:
    return struct.pack("<i", n) + struct.pack("<i", len(body)) + body


def frame_packet(frame: int, timestamp: float, pts: np.ndarray) -> bytes:
    """A NatNet 4.1 NAT_FRAMEOFDATA with one marker set "Robot" (NaN sent as 0 = untracked)."""
    body = struct.pack("<i", frame)
    p = np.nan_to_num(np.asarray(pts, dtype=np.float32), nan=0.0)
    body += _sec(1, b"Robot\0" + struct.pack("<i", len(p)) + p.tobytes())
    for _ in range(3):  # other markers, rigid bodies, skeletons
        body += _sec(0, b"")
    body += _sec(0, b"")  # assets
    for _ in range(3):  # labeled markers, force plates, devices
        body += _sec(0, b"")
    body += struct.pack("<II", 0, 0) + struct.pack("<d", timestamp)
    body += struct.pack("<QQQ", 1, 2, 3) + struct.pack("<II", 0, 0)
    body += struct.pack("<h", 0) + struct.pack("<i", 0)
    return struct.pack("<HH", 7, len(body)) + body


def server_info_packet() -> bytes:
    body = b"Motive".ljust(256, b"\0") + bytes([3, 1, 0, 0]) + bytes((4, 1, 0, 0))
    body += struct.pack("<Q", 10_000_000) + struct.pack("<H", 1511) + b"\0" + bytes(4)
    return struct.pack("<HH", 1, len(body)) + body


def serve(port: int, positions: np.ndarray, data_port: int, rate: float, sent: Any) -> None:
    """The fake Motive (a separate process): answer NAT_CONNECT, then send every frame."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", port))
    sock.settimeout(20.0)
    data, addr = sock.recvfrom(4096)
    if struct.unpack_from("<H", data)[0] != 0:
        return
    sock.sendto(server_info_packet(), addr)
    time.sleep(0.2)  # the client is listening once it has the server info
    t0 = time.perf_counter()
    for i, frame in enumerate(positions):
        wait = t0 + i / rate - time.perf_counter()
        if wait > 0:
            time.sleep(wait)
        sock.sendto(frame_packet(i, i / rate, frame), ("127.0.0.1", data_port))
        sent.value += 1
    sock.close()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--rate", type=float, default=300.0, help="frames sent per second")
    parser.add_argument("--seconds", type=float, default=5.0, help="stream length (s)")
    args = parser.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    robot = ce.load_robot("paper_2tube")
    q = ce.Configuration((0.3, 0.9), (-0.01, 0.0))
    traj, _ = simulate_recording(robot, q, args.seconds, args.rate, solve_every=0.25, seed=1,
                                 ghost_rate=0.0)  # fmt: skip
    print(f"# live NatNet on loopback: {len(traj)} frames at {args.rate:g} Hz; machine "
          f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, one BLAS "
          "thread; the server is a second process)")  # fmt: skip
    ports = []
    for _ in range(2):
        probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        probe.bind(("127.0.0.1", 0))
        ports.append(probe.getsockname()[1])
        probe.close()
    server_port, data_port = ports
    sent = multiprocessing.Value("i", 0)
    proc = multiprocessing.Process(
        target=serve, args=(server_port, traj.positions, data_port, args.rate, sent), daemon=True
    )
    proc.start()
    time.sleep(0.3)
    buf = io.StringIO()
    with tempfile.TemporaryDirectory(prefix="ctcr-live-") as tmp:
        out = Path(tmp) / "live.npz"
        with contextlib.redirect_stdout(buf):
            code = cli_main(["--quiet", "track", "--natnet", f"127.0.0.1:{server_port}",
                             "--multicast", "none", "--data-port", str(data_port),
                             "--stream-timeout", "1.0", "--alpha", "0.3,0.9", "--beta",
                             "-0.01,0", "--out", str(out)])  # fmt: skip
        tracked = ce.TrackedProfile.load(out) if code == 0 else None
    proc.join(timeout=10.0)
    print(buf.getvalue().rstrip())
    if tracked is None:
        print(f"ctcr-est track failed with exit code {code}")
        return 1
    n = len(tracked)
    rows = {k.strip(): v.strip() for k, v in (ln.split("  ", 1) for ln in buf.getvalue()
                                              .splitlines() if "  " in ln)}  # fmt: skip
    print(f"sent {sent.value}, tracked {n}, dropped {sent.value - n}; latency "
          f"{rows.get('latency (ms)')}; {rows.get('frames/s')}")  # fmt: skip
    print("goal: >= 240 frames/s sustained, median latency <= 5 ms, no frame dropped")
    return 0


if __name__ == "__main__":
    sys.exit(main())
