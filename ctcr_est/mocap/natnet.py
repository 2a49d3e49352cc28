"""A minimal OptiTrack NatNet client: live labeled and unlabeled marker positions over UDP.

No dependency beyond the standard library. It speaks NatNet 3.x and 4.x (Motive 2.x and 3.x):
the client sends ``NAT_CONNECT`` (message 0) to the server's command port (1510) and reads
``NAT_SERVERINFO`` (message 1) for the stream version, then parses ``NAT_FRAMEOFDATA``
(message 7) packets arriving on the data port (1511, multicast group ``239.255.42.99`` by
default) or, in unicast, on either socket.

Layout of a frame packet (little-endian) as parsed here; from NatNet 4.1 every section's
count is followed by the section's size in bytes::

    uint16 message id (7), uint16 payload size
    int32 frame number
    marker sets:      int32 n, [int32 bytes], n x (name\\0, int32 k, k x float32[3])
    other markers:    int32 n, [int32 bytes], n x float32[3]          (legacy unlabeled)
    rigid bodies:     int32 n, [int32 bytes], n x (int32 id, float32[3], float32[4],
                                                   float32 error, int16 params)
    skeletons:        int32 n, [int32 bytes], n x (int32 id, int32 m, m x rigid body)
    assets (>= 4.1):  int32 n, int32 bytes, (skipped by size)
    labeled markers:  int32 n, [int32 bytes], n x (int32 id, float32[3], float32 size,
                                                   int16 params, float32 residual)
    force plates, devices: int32 n, [int32 bytes], n x (int32 id, int32 c, c x (int32 f,
                                                        f x float32))
    suffix: uint32 timecode, uint32 subframe, float64 timestamp (s), 3 x uint64 clock stamps,
            [uint32 precision s, uint32 fraction (>= 4.1)], int16 params

A labeled-marker id packs ``model_id << 16 | marker_id``; ``model_id == 0`` (or params bit
0x10) marks an unlabeled marker. Positions are streamed in metres and are passed on as they are.
Marker-set markers are labeled ``"SET:i"`` (1-based; marker names live in the model
descriptions, which this client does not request) unless ``marker_names`` gives them.
"""

from __future__ import annotations

import logging
import select
import socket
import struct
import time
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np

from .._checks import positive_float
from ..errors import ConfigurationError, DataFileError, MeasurementError
from .sources import ClosingSource, MarkerFrame

__all__ = [
    "NatNetSource",
    "NatNetFrame",
    "StreamTimeoutError",
    "parse_frame_packet",
    "parse_server_info",
    "NAT_CONNECT",
    "NAT_SERVERINFO",
    "NAT_FRAMEOFDATA",
    "NAT_KEEPALIVE",
]

log = logging.getLogger(__name__)

NAT_CONNECT = 0
NAT_SERVERINFO = 1
NAT_FRAMEOFDATA = 7
NAT_KEEPALIVE = 10
DEFAULT_MULTICAST = "239.255.42.99"

_I32 = struct.Struct("<i")
_U16x2 = struct.Struct("<HH")
_V3 = struct.Struct("<fff")
_RIGID_BODY_SIZE = 4 + 12 + 16 + 4 + 2
"""Bytes of one rigid body: id, position, quaternion, mean error, params."""
_LABELED_MARKER_SIZE = 4 + 12 + 4 + 2 + 4
"""Bytes of one labeled marker: id, position, size, params, residual."""


class StreamTimeoutError(MeasurementError, TimeoutError):
    """No NatNet reply or frame arrived within the timeout."""


@dataclass(frozen=True)
class NatNetFrame:
    """The marker content of one NatNet frame of data.

    Attributes
    ----------
    frame_number : int
        Motive's frame counter.
    timestamp : float
        Motive's software time stamp (s).
    marker_sets : dict of str to ndarray (k, 3)
        Positions (m) of each marker set's markers, in the set's order.
    other_markers : ndarray, shape (n, 3)
        The legacy unlabeled ("other") markers (m).
    labeled_ids : ndarray, shape (n,) int
        Labeled-marker ids (``model_id << 16 | marker_id``).
    labeled_positions : ndarray, shape (n, 3)
        Labeled-marker positions (m).
    labeled_params : ndarray, shape (n,) int
        Labeled-marker flags (0x01 occluded, 0x10 unlabeled...).
    """

    frame_number: int
    timestamp: float
    marker_sets: dict[str, np.ndarray] = field(default_factory=dict)
    other_markers: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    labeled_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    labeled_positions: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    labeled_params: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))


class _Reader:
    """Bounds-checked little-endian reads from a packet; errors name the byte offset."""

    def __init__(self, data: bytes, offset: int = 0) -> None:
        self.data = memoryview(data)
        self.pos = offset

    def need(self, n: int, what: str) -> None:
        if n < 0 or self.pos + n > len(self.data):
            raise DataFileError(
                f"NatNet packet truncated: {what} needs {n} bytes at byte {self.pos}, "
                f"packet has {len(self.data)}"
            )

    def unpack(self, fmt: struct.Struct, what: str) -> tuple:
        self.need(fmt.size, what)
        out = fmt.unpack_from(self.data, self.pos)
        self.pos += fmt.size
        return out

    def i32(self, what: str) -> int:
        return int(self.unpack(_I32, what)[0])

    def count(self, what: str, item_size: int) -> int:
        n = self.i32(what)
        if n < 0 or n * item_size > len(self.data) - self.pos:
            raise DataFileError(
                f"NatNet packet: {what} {n} does not fit in the {len(self.data) - self.pos} "
                f"bytes left at byte {self.pos}"
            )
        return n

    def section(self, what: str, item_size: int, sized: bool) -> int:
        """A section's item count, then (``sized``: NatNet >= 4.1) its size in bytes, skipped."""
        n = self.count(f"{what} count", item_size)
        if sized:
            self.i32(f"{what} size")
        return n

    def floats(self, n: int, what: str) -> np.ndarray:
        self.need(4 * n, what)
        out = np.frombuffer(self.data, dtype="<f4", count=n, offset=self.pos).astype(float)
        self.pos += 4 * n
        return out

    def cstring(self, what: str) -> str:
        end = bytes(self.data[self.pos :]).find(b"\0")
        if end < 0:
            raise DataFileError(f"NatNet packet: {what} at byte {self.pos} is not terminated")
        text = bytes(self.data[self.pos : self.pos + end]).decode("utf-8", errors="replace")
        self.pos += end + 1
        return text

    def skip(self, n: int, what: str) -> None:
        self.need(n, what)
        self.pos += n


def _version_tuple(version: Sequence[int] | str) -> tuple[int, int]:
    parts: list[Any] = version.split(".") if isinstance(version, str) else list(version)
    try:
        major, minor = int(parts[0]), int(parts[1]) if len(parts) > 1 else 0
    except (ValueError, IndexError, TypeError) as err:
        raise ConfigurationError(
            f"natnet_version must be like (4, 1) or '4.1', got {version!r}"
        ) from err
    if major < 3:
        raise ConfigurationError(
            f"natnet_version {major}.{minor} is not supported (NatNet 3.0 or newer, Motive >= 2.0)"
        )
    return major, minor


def parse_server_info(packet: bytes) -> dict[str, object]:
    """Parse a ``NAT_SERVERINFO`` packet (header included).

    Returns
    -------
    dict
        ``application`` (str), ``server_version`` and ``natnet_version`` (4-tuples of int).
    """
    r = _Reader(packet)
    msg, _size = r.unpack(_U16x2, "message header")
    if msg != NAT_SERVERINFO:
        raise DataFileError(f"expected NAT_SERVERINFO (1), got message id {msg}")
    r.need(256 + 8, "server info")
    name = bytes(r.data[4 : 4 + 256]).split(b"\0", 1)[0].decode("utf-8", errors="replace")
    server_version = tuple(r.data[260:264])
    natnet_version = tuple(r.data[264:268])
    return {"application": name, "server_version": server_version, "natnet_version": natnet_version}


def parse_frame_packet(packet: bytes, version: Sequence[int] | str) -> NatNetFrame:
    """Parse a ``NAT_FRAMEOFDATA`` packet (header included) of NatNet ``version`` (>= 3.0).

    Parameters
    ----------
    packet : bytes
        The UDP datagram.
    version : (major, minor) or str
        The NatNet stream version (from the server info).

    Returns
    -------
    NatNetFrame
        Marker sets, other markers, labeled markers (positions in m) and the time stamp (s).

    Raises
    ------
    DataFileError
        Not a frame packet, or truncated / inconsistent.
    """
    major, minor = _version_tuple(version)
    sized = (major, minor) >= (4, 1)
    r = _Reader(packet)
    msg, size = r.unpack(_U16x2, "message header")
    if msg != NAT_FRAMEOFDATA:
        raise DataFileError(f"expected NAT_FRAMEOFDATA (7), got message id {msg}")
    if size != len(packet) - 4:
        log.debug("NatNet frame: header size %d, datagram payload %d", size, len(packet) - 4)
    frame_number = r.i32("frame number")
    marker_sets = _marker_sets(r, sized)
    n_other = r.section("other marker", 12, sized)
    other = r.floats(3 * n_other, "other markers").reshape(n_other, 3)
    _skip_bodies_and_assets(r, sized)
    labeled = _labeled_markers(r, sized)
    _skip_analog(r, sized)
    timestamp = _frame_suffix(r, sized)
    return NatNetFrame(
        frame_number=frame_number,
        timestamp=timestamp,
        marker_sets=marker_sets,
        other_markers=other,
        labeled_ids=labeled.ids,
        labeled_positions=labeled.positions,
        labeled_params=labeled.params,
    )


def _marker_sets(r: _Reader, sized: bool) -> dict[str, np.ndarray]:
    """The marker-set section: each set's positions (k, 3) m, by name."""
    marker_sets: dict[str, np.ndarray] = {}
    for _ in range(r.section("marker set", 5, sized)):
        name = r.cstring("marker set name")
        k = r.count(f"marker count of set {name!r}", 12)
        marker_sets[name] = r.floats(3 * k, f"markers of set {name!r}").reshape(k, 3)
    return marker_sets


def _skip_bodies_and_assets(r: _Reader, sized: bool) -> None:
    """Skip the rigid bodies, the skeletons and (NatNet >= 4.1) the assets."""
    n_rb = r.section("rigid body", _RIGID_BODY_SIZE, sized)
    r.skip(n_rb * _RIGID_BODY_SIZE, "rigid bodies")
    for _ in range(r.section("skeleton", 8, sized)):
        r.i32("skeleton id")
        m = r.count("skeleton rigid body count", _RIGID_BODY_SIZE)
        r.skip(m * _RIGID_BODY_SIZE, "skeleton rigid bodies")
    if sized:
        r.count("asset count", 0)
        nbytes = r.i32("asset size")
        r.skip(nbytes, "assets")


class _LabeledMarkers(NamedTuple):
    """The labeled-marker section: ids (n,), positions (n, 3) m, params (n,)."""

    ids: np.ndarray
    positions: np.ndarray
    params: np.ndarray


def _labeled_markers(r: _Reader, sized: bool) -> _LabeledMarkers:
    """Read the labeled-marker section (sizes and residuals skipped)."""
    n_lm = r.section("labeled marker", _LABELED_MARKER_SIZE, sized)
    ids = np.zeros(n_lm, dtype=np.int64)
    lpos = np.zeros((n_lm, 3))
    params = np.zeros(n_lm, dtype=np.int64)
    for i in range(n_lm):
        ids[i] = r.i32("labeled marker id")
        lpos[i] = r.floats(3, "labeled marker position")
        r.skip(4, "labeled marker size")
        params[i] = r.unpack(struct.Struct("<h"), "labeled marker params")[0]
        r.skip(4, "labeled marker residual")
    return _LabeledMarkers(ids, lpos, params)


def _skip_analog(r: _Reader, sized: bool) -> None:
    """Skip the force plates and the devices (channels of analog frames)."""
    for what in ("force plate", "device"):
        for _ in range(r.section(what, 8, sized)):
            r.i32(f"{what} id")
            for _ in range(r.count(f"{what} channel count", 4)):
                f = r.count(f"{what} channel frame count", 4)
                r.skip(4 * f, f"{what} channel data")


def _frame_suffix(r: _Reader, sized: bool) -> float:
    """Read the frame's suffix; returns its software time stamp (s)."""
    r.skip(8, "timecode")
    (timestamp,) = r.unpack(struct.Struct("<d"), "timestamp")
    r.skip(24, "clock stamps")
    if sized:
        r.skip(8, "precision timestamp")
    r.skip(2, "frame params")
    return float(timestamp)


class NatNetSource(ClosingSource):
    """Live marker frames from Motive over NatNet (a :class:`~ctcr_est.mocap.MarkerSource`).

    Parameters
    ----------
    server_address : str
        The Motive host (IPv4).
    local_address : str
        This machine's interface address (IPv4) to bind and, for multicast, to join on.
    multicast_address : str or None
        The multicast group (Motive's default ``"239.255.42.99"``); ``None`` for unicast.
    command_port, data_port : int
        NatNet ports (1510 and 1511 by default; ``data_port=0`` picks a free port, unicast).
    natnet_version : (major, minor) or str, optional
        The stream version; when omitted it is asked from the server (``NAT_CONNECT``).
    marker_sets : sequence of str, optional
        Marker sets to emit (default: all but Motive's aggregate set ``"all"``).
    marker_names : mapping of str to sequence of str, optional
        Marker names per set; labels become ``"SET:NAME"`` instead of ``"SET:i"``.
    unlabeled : bool
        Also emit unlabeled markers from the labeled-marker list, labeled
        ``"Unlabeled <marker id>"`` (their number changes from frame to frame).
    other_markers : bool
        Also emit the legacy "other markers" list, labeled ``"Other i"``.
    zero_is_missing : bool
        A marker-set marker at exactly (0, 0, 0) (not tracked) becomes a NaN row (default).
    timeout_s : float
        Longest wait (s) for the server info or for the next frame before
        :class:`StreamTimeoutError`.

    Notes
    -----
    Iterating yields :class:`MarkerFrame` ``(timestamp s, positions (K, 3) m, labels)``. With
    ``unlabeled`` or ``other_markers`` K changes between frames; :func:`record` gathers such a
    stream into a fixed-width trajectory.
    """

    def __init__(
        self,
        server_address: str = "127.0.0.1",
        local_address: str = "127.0.0.1",
        *,
        multicast_address: str | None = DEFAULT_MULTICAST,
        command_port: int = 1510,
        data_port: int = 1511,
        natnet_version: Sequence[int] | str | None = None,
        marker_sets: Sequence[str] | None = None,
        marker_names: Mapping[str, Sequence[str]] | None = None,
        unlabeled: bool = False,
        other_markers: bool = False,
        zero_is_missing: bool = True,
        timeout_s: float = 2.0,
    ) -> None:
        for name, port in (("command_port", command_port), ("data_port", data_port)):
            if not isinstance(port, int) or not 0 <= port <= 65535:
                raise ConfigurationError(f"{name} must be an int in 0..65535, got {port!r}")
        self.server = (server_address, command_port)
        self.multicast_address = multicast_address
        self.timeout_s = positive_float("timeout_s", timeout_s)
        self.marker_sets = None if marker_sets is None else tuple(marker_sets)
        self.marker_names = {k: tuple(v) for k, v in (marker_names or {}).items()}
        self.unlabeled = bool(unlabeled)
        self.other_markers = bool(other_markers)
        self.zero_is_missing = bool(zero_is_missing)
        self.server_info: dict[str, object] | None = None
        self._closed = False
        self._last_keepalive = 0.0
        try:
            self._cmd = socket.socket(socket.AF_INET, socket.SOCK_DGRAM, socket.IPPROTO_UDP)
            self._cmd.bind((local_address, 0))
            self._data = socket.socket(socket.AF_INET, socket.SOCK_DGRAM, socket.IPPROTO_UDP)
            self._data.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            if multicast_address is not None:
                self._data.bind(("", data_port))
                mreq = socket.inet_aton(multicast_address) + socket.inet_aton(local_address)
                self._data.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, mreq)
            else:
                self._data.bind((local_address, data_port))
        except OSError as err:
            self._close_sockets()
            raise ConfigurationError(
                f"cannot open NatNet sockets on {local_address!r} (data port {data_port}, "
                f"multicast {multicast_address!r}): {err}"
            ) from err
        self._send(NAT_CONNECT, b"Ping\0")
        if natnet_version is None:
            self.version = self._handshake()
        else:
            self.version = _version_tuple(natnet_version)

    # ------------------------------------------------------------------ sockets
    @property
    def data_address(self) -> tuple[str, int]:
        """(host, port) the data socket is bound to."""
        host, port = self._data.getsockname()[:2]
        return str(host), int(port)

    @property
    def command_address(self) -> tuple[str, int]:
        """(host, port) the command socket is bound to (the server replies here)."""
        host, port = self._cmd.getsockname()[:2]
        return str(host), int(port)

    def _send(self, message: int, payload: bytes = b"") -> None:
        try:
            self._cmd.sendto(_U16x2.pack(message, len(payload)) + payload, self.server)
        except OSError as err:
            log.warning("NatNet: sending message %d to %s failed: %s", message, self.server, err)

    def _receive(self, deadline: float) -> bytes | None:
        socks = [s for s in (self._data, self._cmd) if s.fileno() >= 0]
        while not self._closed:
            now = time.monotonic()
            if now >= deadline:
                return None
            if self.multicast_address is None and now - self._last_keepalive > 1.0:
                self._send(NAT_KEEPALIVE)
                self._last_keepalive = now
            ready, _, _ = select.select(socks, [], [], min(deadline - now, 0.25))
            for s in ready:
                try:
                    data, _addr = s.recvfrom(65535)
                except OSError:
                    continue
                if len(data) >= 4:
                    return data
        return None

    def _handshake(self) -> tuple[int, int]:
        deadline = time.monotonic() + self.timeout_s
        while True:
            data = self._receive(deadline)
            if data is None:
                self.close()
                raise StreamTimeoutError(
                    f"no NatNet server info from {self.server[0]}:{self.server[1]} within "
                    f"{self.timeout_s} s; is Motive streaming (Edit > Settings > Streaming)? "
                    "Or pass natnet_version="
                )
            if _U16x2.unpack_from(data)[0] == NAT_SERVERINFO:
                self.server_info = parse_server_info(data)
                v = self.server_info["natnet_version"]
                log.info("NatNet server %s, stream %s", self.server_info["application"], v)
                return _version_tuple(v)  # type: ignore[arg-type]

    # ------------------------------------------------------------------ frames
    def to_marker_frame(self, frame: NatNetFrame) -> MarkerFrame:
        """Select and label the markers of a parsed frame."""
        labels: list[str] = []
        rows: list[np.ndarray] = []
        for name, pts in frame.marker_sets.items():
            if self.marker_sets is None:
                if name.lower() == "all":
                    continue
            elif name not in self.marker_sets:
                continue
            names = self.marker_names.get(name)
            for i, p in enumerate(pts):
                sub = names[i] if names is not None and i < len(names) else str(i + 1)
                labels.append(f"{name}:{sub}")
                rows.append(p)
        n_sets = len(rows)
        if self.unlabeled:
            model = frame.labeled_ids >> 16
            unl = (model == 0) | ((frame.labeled_params & 0x10) != 0)
            for i in np.flatnonzero(unl).tolist():
                labels.append(f"Unlabeled {int(frame.labeled_ids[i]) & 0xFFFF}")
                rows.append(frame.labeled_positions[i])
        if self.other_markers:
            for j, p in enumerate(frame.other_markers):
                labels.append(f"Other {j + 1}")
                rows.append(p)
        pos = np.array(rows, dtype=float).reshape(len(rows), 3)
        if self.zero_is_missing and n_sets:
            zero = np.all(pos[:n_sets] == 0.0, axis=1)
            pos[:n_sets][zero] = np.nan
        return MarkerFrame(frame.timestamp, pos, tuple(labels))

    def __iter__(self) -> Iterator[MarkerFrame]:
        while not self._closed:
            data = self._receive(time.monotonic() + self.timeout_s)
            if data is None:
                if self._closed:
                    return
                raise StreamTimeoutError(
                    f"no NatNet frame within {self.timeout_s} s (data socket "
                    f"{self.data_address}, server {self.server[0]}:{self.server[1]})"
                )
            msg = _U16x2.unpack_from(data)[0]
            if msg == NAT_FRAMEOFDATA:
                yield self.to_marker_frame(parse_frame_packet(data, self.version))
            elif msg == NAT_SERVERINFO:
                self.server_info = parse_server_info(data)

    def _close_sockets(self) -> None:
        for name in ("_cmd", "_data"):
            s = getattr(self, name, None)
            if s is not None:
                s.close()

    def close(self) -> None:
        """Close the sockets; an iteration in progress ends."""
        self._closed = True
        self._close_sockets()
