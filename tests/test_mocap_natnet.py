"""The NatNet client against hand-built packets and a fake Motive server on loopback UDP."""

from __future__ import annotations

import queue
import socket
import struct
import threading

import numpy as np
import pytest

import ctcr_est.mocap as mc
from ctcr_est.errors import DataFileError
from ctcr_est.mocap.natnet import parse_frame_packet


def cstr(s: str) -> bytes:
    return s.encode() + b"\0"


def frame_packet(
    frame: int,
    timestamp: float,
    sets: dict[str, list[tuple[float, float, float]]],
    labeled: list[tuple[int, tuple[float, float, float], int]],
    version: tuple[int, int] = (4, 1),
) -> bytes:
    """A NAT_FRAMEOFDATA datagram laid out byte by byte as Motive sends it."""
    sized = version >= (4, 1)

    def sec(n: int, body: bytes) -> bytes:
        return struct.pack("<i", n) + (struct.pack("<i", len(body)) if sized else b"") + body

    body = struct.pack("<i", frame)
    ms = b"".join(
        cstr(name) + struct.pack("<i", len(pts)) + b"".join(struct.pack("<fff", *p) for p in pts)
        for name, pts in sets.items()
    )
    body += sec(len(sets), ms)
    body += sec(1, struct.pack("<fff", 9.0, 9.0, 9.0))  # one legacy "other" marker
    rb = struct.pack("<i", 1) + struct.pack("<fff", 1, 2, 3) + struct.pack("<ffff", 0, 0, 0, 1)
    rb += struct.pack("<f", 0.001) + struct.pack("<h", 1)
    body += sec(1, rb)  # a rigid body
    body += sec(0, b"")  # skeletons
    if sized:
        asset = struct.pack("<iii", 5, 0, 0)
        body += sec(1, asset)  # an (empty) asset
    lm = b"".join(
        struct.pack("<i", mid) + struct.pack("<fff", *p) + struct.pack("<fhf", 0.014, param, 0.0)
        for mid, p, param in labeled
    )
    body += sec(len(labeled), lm)
    fp = struct.pack("<ii", 3, 1) + struct.pack("<i", 2) + struct.pack("<ff", 0.5, 0.6)
    body += sec(1, fp)  # a force plate with one channel of two samples
    body += sec(0, b"")  # devices
    body += struct.pack("<II", 0, 0) + struct.pack("<d", timestamp)
    body += struct.pack("<QQQ", 1, 2, 3)
    if sized:
        body += struct.pack("<II", 0, 0)
    body += struct.pack("<h", 0) + struct.pack("<i", 0)
    return struct.pack("<HH", 7, len(body)) + body


def server_info_packet(version: tuple[int, int, int, int]) -> bytes:
    body = b"Motive".ljust(256, b"\0") + bytes([3, 1, 0, 0]) + bytes(version)
    body += struct.pack("<Q", 10_000_000) + struct.pack("<H", 1511) + b"\0" + bytes(4)
    return struct.pack("<HH", 1, len(body)) + body


ROBOT = [(0.01, 0.0, 0.05), (0.0, 0.0, 0.0), (0.02, 0.001, 0.1)]
LABELED = [((1 << 16) | 1, (0.01, 0.0, 0.05), 0), (1000, (0.3, 0.2, 0.1), 0x10)]


@pytest.mark.parametrize("version", [(3, 0), (4, 0), (4, 1)])
def test_parse_hand_built_frame(version: tuple[int, int]) -> None:
    pkt = frame_packet(42, 12.5, {"Robot": ROBOT, "all": ROBOT}, LABELED, version)
    f = parse_frame_packet(pkt, version)
    assert f.frame_number == 42 and f.timestamp == 12.5
    assert list(f.marker_sets) == ["Robot", "all"]
    np.testing.assert_allclose(f.marker_sets["Robot"], ROBOT, rtol=1e-6)
    np.testing.assert_allclose(f.other_markers, [[9.0, 9.0, 9.0]])
    np.testing.assert_array_equal(f.labeled_ids, [(1 << 16) | 1, 1000])
    np.testing.assert_allclose(f.labeled_positions[1], [0.3, 0.2, 0.1], rtol=1e-6)
    with pytest.raises(DataFileError, match="truncated"):
        parse_frame_packet(pkt[: len(pkt) - 20], version)


def fake_server(
    sock: socket.socket, n_frames: int, ports: queue.Queue, stop: threading.Event
) -> None:
    """Answer NAT_CONNECT with server info, then send frames to the client's data port."""
    sock.settimeout(2.0)
    try:
        data, addr = sock.recvfrom(4096)
    except TimeoutError:
        return
    if struct.unpack_from("<H", data)[0] != 0:  # not NAT_CONNECT: the test fails on timeout
        return
    sock.sendto(server_info_packet((4, 1, 0, 0)), addr)
    try:
        data_port = ports.get(timeout=2.0)  # the test hands over the client's data port
    except queue.Empty:
        return
    for i in range(n_frames):
        if stop.is_set():
            return
        pts = [(x + 0.001 * i, y, z) for x, y, z in ROBOT]
        sock.sendto(frame_packet(100 + i, 1.0 + i / 120, {"Robot": pts, "all": pts}, LABELED),
                    ("127.0.0.1", data_port))  # fmt: skip


def test_live_stream_from_fake_server() -> None:
    server = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    server.bind(("127.0.0.1", 0))
    stop = threading.Event()
    ports: queue.Queue = queue.Queue()
    thread = threading.Thread(target=fake_server, args=(server, 3, ports, stop), daemon=True)
    thread.start()
    try:
        src = mc.NatNetSource(
            "127.0.0.1", "127.0.0.1", multicast_address=None,
            command_port=server.getsockname()[1], data_port=0, unlabeled=True,
            marker_names={"Robot": ["Tip1", "Tip2"]}, timeout_s=2.0,
        )  # fmt: skip
        with src:
            assert src.version == (4, 1)
            assert src.server_info is not None and src.server_info["application"] == "Motive"
            ports.put(src.data_address[1])
            frames = [f for _, f in zip(range(3), src)]
        assert isinstance(src, mc.MarkerSource)
    finally:
        stop.set()
        thread.join(timeout=5.0)
        server.close()
    assert not thread.is_alive()
    assert [round(f.time_s * 120) for f in frames] == [120, 121, 122]
    assert frames[0].labels == ("Robot:Tip1", "Robot:Tip2", "Robot:3", "Unlabeled 1000")
    np.testing.assert_allclose(frames[2].positions[0], [0.012, 0.0, 0.05], rtol=1e-6)
    assert np.isnan(frames[0].positions[1]).all()  # (0, 0, 0) = not tracked
    np.testing.assert_allclose(frames[1].positions[1], [0.001, 0.0, 0.0], rtol=1e-6)
    np.testing.assert_allclose(frames[1].positions[3], [0.3, 0.2, 0.1], rtol=1e-6)


def test_no_server_times_out() -> None:
    silent = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    silent.bind(("127.0.0.1", 0))
    try:
        with pytest.raises(mc.StreamTimeoutError, match="server info"):
            mc.NatNetSource(
                "127.0.0.1", "127.0.0.1", multicast_address=None,
                command_port=silent.getsockname()[1], data_port=0, timeout_s=0.3,
            )  # fmt: skip
        src = mc.NatNetSource(
            "127.0.0.1", "127.0.0.1", multicast_address=None,
            command_port=silent.getsockname()[1], data_port=0, natnet_version="4.1",
            timeout_s=0.3,
        )  # fmt: skip
        with src, pytest.raises(mc.StreamTimeoutError, match="no NatNet frame"):
            next(iter(src))
    finally:
        silent.close()
