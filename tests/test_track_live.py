"""`ctcr-est track --natnet`: a live stream from a local fake NatNet server replaying a
simulated recording, tracked until --frames, saved, latency reported (issue #14)."""

from __future__ import annotations

import itertools
import queue
import socket
import struct
import threading

import numpy as np
import pytest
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

    class Interrupted(FakeStream):
        """A stream that delivers 7 frames, then the user presses Ctrl-C."""

        def __iter__(self):
            yield from itertools.islice(super().__iter__(), 7)
            raise KeyboardInterrupt

    Interrupted.traj = traj

    monkeypatch.setattr(ce.mocap, "NatNetSource", Interrupted)
    out = tmp_path / "live.npz"
    code = main(["--quiet", "track", "--natnet", "127.0.0.1", "--alpha", "0.3,0.9",
                 "--beta", "-0.01,0", "--out", str(out)])  # fmt: skip
    text = capsys.readouterr().out
    assert code == 0 and "stopped: Ctrl-C" in text
    assert len(ce.TrackedProfile.load(out)) == 7


class FakeStream:
    """A NatNetSource stand-in delivering the frames of a trajectory (then the end)."""

    traj: ce.MarkerTrajectory

    def __init__(self, *args, **kwargs):
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False

    def __iter__(self):
        for i in range(len(self.traj)):
            yield ce.mocap.MarkerFrame(
                float(self.traj.times[i]), self.traj.positions[i], self.traj.labels
            )


def stream_of(monkeypatch, traj):
    stream = type("Stream", (FakeStream,), {"traj": traj})
    monkeypatch.setattr(ce.mocap, "NatNetSource", stream)


def unloaded_then_loaded(rate=30.0):
    """1 s unloaded (the registration's frames), then 0.5 s of a sliding contact."""
    from ctcr_est.mocap.simulate import SlidingContact

    still, _ = simulate_recording(ROBOT, Q, 1.0, rate, contact=SlidingContact(amplitude=(0, 0)),
                                  solve_every=0.5, seed=7, ghost_rate=0.0)  # fmt: skip
    moving, _ = simulate_recording(ROBOT, Q, 0.5, rate, solve_every=0.1, seed=8, ghost_rate=0.0)
    return ce.MarkerTrajectory(
        np.concatenate([still.times, moving.times + 1.0]),
        np.concatenate([still.positions, moving.positions]),
        still.labels,
    )


def test_live_register_model_buffers_then_matches_registered_markers(tmp_path, capsys,
                                                                     monkeypatch):  # fmt: skip
    traj = unloaded_then_loaded()
    angle = np.radians(20.0)
    R = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0],
                  [0, 0, 1.0]])  # fmt: skip
    moved = ce.MarkerTrajectory(traj.times, traj.positions @ R.T + [0.3, -0.1, 0.2], traj.labels)
    args = ["--quiet", "track", "--natnet", "127.0.0.1", "--alpha", "0.3,0.9", "--beta",
            "-0.01,0"]  # fmt: skip
    stream_of(monkeypatch, moved)
    assert main([*args, "--register", "model", "--out", str(tmp_path / "reg.npz")]) == 0
    text = capsys.readouterr().out
    assert "registration" in text and "30 frames buffered" in text and "RMS" in text
    assert "(adapted online)" in text  # the live default --process-noise auto
    stream_of(monkeypatch, traj)
    assert main([*args, "--out", str(tmp_path / "base.npz")]) == 0
    assert "(adapted online)" in capsys.readouterr().out
    stream_of(monkeypatch, traj)
    assert main([*args, "--process-noise", "0.02", "--out", str(tmp_path / "fixed.npz")]) == 0
    text = capsys.readouterr().out
    assert "0.02 (N/m)^2/s" in text and "adapted" not in text
    registered = ce.TrackedProfile.load(tmp_path / "reg.npz")
    base = ce.TrackedProfile.load(tmp_path / "base.npz")
    assert len(registered) == len(base) == len(traj)  # the buffered frames are tracked too
    loaded = registered.times >= 1.2
    assert np.abs(base.mean[loaded]).max() > 0.2  # a real load to compare
    np.testing.assert_allclose(registered.mean, base.mean, atol=0.02)


def test_live_q_log_is_followed_per_frame(tmp_path, capsys, monkeypatch):
    from ctcr_est.mocap.simulate import RotationSweep

    traj, truth = simulate_recording(ROBOT, Q, 1.0, 30.0, solve_every=0.1, seed=4, ghost_rate=0.0,
                                     rotation_sweep=RotationSweep(amplitude=0.3, tubes=(2,)))  # fmt: skip
    log = tmp_path / "q.csv"
    t = np.arange(0.0, 0.4, 0.01)  # the log ends 0.6 s before the stream does
    rows = np.column_stack([t] + [np.interp(t, traj.times, truth.q[:, j]) for j in range(4)])
    np.savetxt(log, rows, delimiter=",", header="time,alpha_1,alpha_2,beta_1,beta_2",
               comments="")  # fmt: skip
    stream_of(monkeypatch, traj)
    out = tmp_path / "live.npz"
    assert main(["--quiet", "track", "--natnet", "127.0.0.1", "--q-log", str(log),
                 "--out", str(out)]) == 0  # fmt: skip
    text = capsys.readouterr().out
    tracked = ce.TrackedProfile.load(out)
    # frames up to 0.5 s past the log's end hold its last row; the last ones have no q
    covered = traj.times <= t[-1] + 0.5 + 1e-9
    assert len(tracked) == int(covered.sum()) < len(traj)
    assert f"{len(traj) - len(tracked)} frames without one" in text
    q_rows = ce.mocap.read_q_log(log, 2).at(np.minimum(traj.times[covered], t[-1]))
    np.testing.assert_allclose(tracked.q, q_rows, atol=1e-12)
    sub = ce.MarkerTrajectory(traj.times[covered], traj.positions[covered], traj.labels)
    offline = ce.ForceTracker.from_estimator(ce.Estimator.pretrained("paper_2tube")).run(
        sub, q_rows
    )
    np.testing.assert_allclose(tracked.mean, offline.mean, atol=1e-4)


def test_followed_q_log_reads_appended_rows(tmp_path):
    path = tmp_path / "q.csv"
    path.write_text(
        "time,alpha_1,alpha_2,beta_1,beta_2\n0.0,0.1,0.2,-0.01,0\n0.1,0.2,0.2,-0.01,0\n"
    )
    log = ce.mocap.FollowedQLog(path, 2)
    assert log.configuration(0.05).alpha[0] == pytest.approx(0.15)
    assert log.configuration(0.7) is None  # 0.6 s past the last row: the log is behind
    with path.open("a") as fh:
        fh.write("0.5,0.6,0.2,-0.01,0\n0.6,0.7")  # a partial last line waits
    assert log.configuration(0.55).alpha[0] == pytest.approx(0.6)  # held: 0.05 s past 0.5
    assert log.rows == 3
    with path.open("a") as fh:
        fh.write(",0.2,-0.01,0\n0.55,0,0,0,0\n")
    with pytest.raises(ce.DataFileError, match="line 6: times must be strictly increasing"):
        log.configuration(2.0)
    with pytest.raises(ce.DataFileError, match="2 tube"):
        ce.mocap.FollowedQLog(path, 3)


def test_a_q_log_that_turns_unreadable_stops_the_stream_and_keeps_what_was_tracked(
    tmp_path, capsys, monkeypatch
):
    traj, _ = simulate_recording(ROBOT, Q, 1.0, 30.0, solve_every=0.25, seed=6, ghost_rate=0.0)
    log = tmp_path / "q.csv"
    log.write_text("time,alpha_1,alpha_2,beta_1,beta_2\n0,0.3,0.9,-0.01,0\n0.1,0.3,0.9,-0.01,0\n")

    class Appending(FakeStream):
        """After 20 frames the controller appends a broken row."""

        def __iter__(self):
            for i, frame in enumerate(FakeStream.__iter__(self)):
                if i == 20:
                    with log.open("a") as fh:
                        fh.write("0.7,0.3,oops,-0.01,0\n")
                yield frame

    monkeypatch.setattr(ce.mocap, "NatNetSource", type("S", (Appending,), {"traj": traj}))
    out = tmp_path / "live.npz"
    assert main(["--quiet", "track", "--natnet", "127.0.0.1", "--q-log", str(log),
                 "--out", str(out)]) == 0  # fmt: skip
    text = capsys.readouterr().out
    assert "q log unreadable" in text and "line 4: not a number" in text
    assert 10 <= len(ce.TrackedProfile.load(out)) <= 20


def test_a_live_stream_in_millimetres_stops_with_the_reason_not_zeros(tmp_path, capsys,
                                                                      monkeypatch):  # fmt: skip
    traj, _ = simulate_recording(ROBOT, Q, 2.0, 30.0, solve_every=0.5, seed=6, ghost_rate=0.0)
    mm = ce.MarkerTrajectory(traj.times, traj.positions * 1e3, traj.labels)
    stream_of(monkeypatch, mm)
    out = tmp_path / "live.npz"
    code = main(["track", "--natnet", "127.0.0.1", "--alpha", "0.3,0.9", "--beta", "-0.01,0",
                 "--out", str(out)])  # fmt: skip
    err = capsys.readouterr().err.strip()
    assert code == 1 and len(err.splitlines()) == 1
    assert "none of the first 30 frames" in err and "millimetres" in err
    assert not out.exists()


def test_a_live_stream_mostly_without_estimates_fails_at_its_end(tmp_path, capsys, monkeypatch):
    traj, _ = simulate_recording(ROBOT, Q, 2.0, 30.0, solve_every=0.5, seed=6, ghost_rate=0.0)
    pos = traj.positions.copy()
    pos[20:] *= 1e3  # usable at first, then millimetres for the rest: 40 of 60 unusable
    stream_of(monkeypatch, ce.MarkerTrajectory(traj.times, pos, traj.labels))
    code = main(["track", "--natnet", "127.0.0.1", "--alpha", "0.3,0.9", "--beta", "-0.01,0",
                 "--out", str(tmp_path / "live.npz")])  # fmt: skip
    err = capsys.readouterr().err
    assert code == 1 and "40 of 60 frames gave no estimate" in err and "millimetres" in err


def test_live_register_model_refuses_another_marker_layout_and_absurd_values(
    tmp_path, capsys, monkeypatch
):
    traj = unloaded_then_loaded()
    args = ["track", "--natnet", "127.0.0.1", "--alpha", "0.3,0.9", "--beta", "-0.01,0",
            "--register", "model", "--out", str(tmp_path / "x.npz")]  # fmt: skip
    stream_of(monkeypatch, ce.MarkerTrajectory(traj.times, traj.positions[:, :5], traj.labels[:5]))
    assert main(args) == 2
    assert "5 backbone columns, not the model's 12" in capsys.readouterr().err
    stream_of(monkeypatch, ce.MarkerTrajectory(traj.times, traj.positions * 1e300, traj.labels))
    assert main(args) == 1
    assert "no finite residual" in capsys.readouterr().err
