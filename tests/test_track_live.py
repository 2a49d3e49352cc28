"""`ctcr-est track --natnet`: a live stream from a local fake NatNet server replaying a
simulated recording, tracked until --frames, saved, latency reported (issue #14)."""

from __future__ import annotations

import queue
import socket
import struct
import threading

import numpy as np
from test_mocap_natnet import frame_packet, server_info_packet

import ctcr_est as ce
from ctcr_est.cli import main
from ctcr_est.mocap.simulate import simulate_recording

ROBOT = ce.load_robot("paper_2tube")
Q = ce.Configuration((0.3, 0.9), (-0.01, 0.0))


def free_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def replay_server(sock: socket.socket, positions: np.ndarray, data_port: int, rate: float,
                  stop: threading.Event, done: queue.Queue) -> None:  # fmt: skip
    """Answer NAT_CONNECT, then send every frame as a 'Robot' marker set (NaN -> 0 = untracked)."""
    sock.settimeout(5.0)
    try:
        data, addr = sock.recvfrom(4096)
    except TimeoutError:
        return
    if struct.unpack_from("<H", data)[0] != 0:
        return
    sock.sendto(server_info_packet((4, 1, 0, 0)), addr)
    for i, frame in enumerate(positions):
        if stop.is_set():
            break
        pts = [tuple(p) for p in np.nan_to_num(frame, nan=0.0)]
        sock.sendto(frame_packet(i, i / rate, {"Robot": pts}, []), ("127.0.0.1", data_port))
        stop.wait(0.002)
    done.put(len(positions))


def test_live_natnet_stream_is_tracked_saved_and_timed(tmp_path, capsys):
    traj, _ = simulate_recording(ROBOT, Q, 1.0, 60.0, solve_every=0.25, seed=2)
    server = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    server.bind(("127.0.0.1", 0))
    data_port = free_port()
    stop, done = threading.Event(), queue.Queue()
    thread = threading.Thread(
        target=replay_server, args=(server, traj.positions, data_port, 60.0, stop, done),
        daemon=True,
    )  # fmt: skip
    thread.start()
    out = tmp_path / "live.npz"
    try:
        code = main([
            "--quiet", "track", "--natnet", f"127.0.0.1:{server.getsockname()[1]}",
            "--multicast", "none", "--data-port", str(data_port), "--frames", "40",
            "--alpha", "0.3,0.9", "--beta", "-0.01,0", "--out", str(out),
        ])  # fmt: skip
    finally:
        stop.set()
        thread.join(timeout=10.0)
        server.close()
    text = capsys.readouterr().out
    assert code == 0, text
    assert "40 frames, stopped: 40 frames" in text and "packet received -> tracked" in text
    tracked = ce.TrackedProfile.load(out)
    assert len(tracked) == 40 and not tracked.missing.all()
    # the same frames tracked offline give the same profile (the frames received: UDP may
    # drop one on a busy machine; the server's timestamps say which were sent)
    idx = np.rint(tracked.times * 60.0).astype(int)
    offline = ce.ForceTracker.from_estimator(ce.Estimator.pretrained("paper_2tube")).run(
        ce.MarkerTrajectory(tracked.times, traj.positions[idx], traj.labels), Q
    )
    np.testing.assert_allclose(tracked.mean, offline.mean, atol=1e-4)


def test_live_natnet_without_a_server_fails_in_one_line(tmp_path, capsys):
    code = main(["--quiet", "track", "--natnet", f"127.0.0.1:{free_port()}", "--multicast",
                 "none", "--data-port", str(free_port()), "--stream-timeout", "0.5",
                 "--alpha", "0.3,0.9", "--out", str(tmp_path / "x.npz")])  # fmt: skip
    err = capsys.readouterr().err
    assert code == 1 and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "x.npz").exists()


def test_recording_and_natnet_are_exclusive(tmp_path, capsys):
    assert main(["track", "--alpha", "0.3,0.9"]) == 2
    assert "recording file or --natnet" in capsys.readouterr().err


def test_ctrl_c_saves_what_was_tracked(tmp_path, capsys, monkeypatch):
    traj, _ = simulate_recording(ROBOT, Q, 0.5, 30.0, solve_every=0.25, seed=5)

    class Interrupted:
        """A stream that delivers 7 frames, then the user presses Ctrl-C."""

        def __init__(self, *args, **kwargs):
            pass

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            return False

        def __iter__(self):
            for i in range(7):
                yield ce.mocap.MarkerFrame(float(traj.times[i]), traj.positions[i], traj.labels)
            raise KeyboardInterrupt

    monkeypatch.setattr(ce.mocap, "NatNetSource", Interrupted)
    out = tmp_path / "live.npz"
    code = main(["--quiet", "track", "--natnet", "127.0.0.1", "--alpha", "0.3,0.9",
                 "--beta", "-0.01,0", "--out", str(out)])  # fmt: skip
    text = capsys.readouterr().out
    assert code == 0 and "stopped: Ctrl-C" in text
    assert len(ce.TrackedProfile.load(out)) == 7
