"""Tubes, robots and their segment topology.

Tubes are numbered from the innermost (index 0 in code, tube 1 in the documentation). Each tube
has a straight proximal part of length ``L_s`` followed by a curved distal part of length ``L_c``
with constant pre-curvature ``kappa`` about its local x axis, ``u* = (kappa, 0, 0)``.
All quantities are SI: metres, 1/m, pascals.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ._checks import finite_float, positive_float
from ._configs import available, read_config, search_paths
from .configuration import Configuration
from .errors import ConfigurationError, DataFileError

__all__ = ["Tube", "Robot", "Segment", "load_robot", "robot_search_paths", "available_robots"]

_TUBE_KEYS = {"L_s", "L_c", "kappa", "d_out", "d_in", "E", "nu", "G"}

# Physical ranges of tube parameters (SI). Outside them the mechanics degenerate (a zero
# stiffness, a segment of 1e-300 m) or the solvers' scaling breaks down long before any tube
# one could build: refused when the tube is made, not deep inside a solve.
PART_LENGTH_MIN = 1e-6  # m: a straight or curved part is 0 or at least 1 um
TUBE_LENGTH_RANGE = (1e-3, 100.0)  # m
DIAMETER_RANGE = (1e-5, 1.0)  # m, outer diameter
WALL_MIN = 1e-6  # m, (d_out - d_in) / 2
MODULUS_RANGE = (1e3, 1e16)  # Pa, E and G: silicone to 10^4 x diamond (rigid-limit studies)
KAPPA_MAX = 1e4  # 1/m (a 0.1 mm radius)


def _in_range(name: str, value: float, lo: float, hi: float, unit: str) -> float:
    if not lo <= value <= hi:
        raise ConfigurationError(
            f"{name} = {value!r} {unit} lies outside the physical range [{lo:g}, {hi:g}] {unit}"
        )
    return value


_ROBOT_KEYS = {"name", "tube", "source", "description"}


@dataclass(frozen=True)
class Tube:
    """One elastic tube of a concentric tube robot.

    Parameters
    ----------
    L_s : float
        Straight length (m), >= 0.
    L_c : float
        Curved length (m), >= 0; ``L_s + L_c > 0``.
    kappa : float
        Pre-curvature of the curved part (1/m), about the tube's local x axis.
    d_out, d_in : float
        Outer and inner diameter (m), ``0 <= d_in < d_out``.
    E : float
        Young's modulus (Pa), > 0.
    nu : float, optional
        Poisson ratio, ``-1 < nu < 0.5``. Exactly one of ``nu`` and ``G`` must be given.
    G : float, optional
        Shear modulus (Pa), > 0.
    """

    L_s: float
    L_c: float
    kappa: float
    d_out: float
    d_in: float
    E: float
    nu: float | None = None
    G: float | None = None

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        L_s = finite_float("tube.L_s", self.L_s)
        L_c = finite_float("tube.L_c", self.L_c)
        if L_s < 0:
            raise ConfigurationError(f"tube.L_s must be >= 0 m, got {self.L_s!r}")
        if L_c < 0:
            raise ConfigurationError(f"tube.L_c must be >= 0 m, got {self.L_c!r}")
        if L_s + L_c <= 0:
            raise ConfigurationError(
                f"tube length L_s + L_c must be > 0 m, got L_s={self.L_s!r}, L_c={self.L_c!r}"
            )
        for name, part in (("tube.L_s", L_s), ("tube.L_c", L_c)):
            if 0.0 < part < PART_LENGTH_MIN:
                raise ConfigurationError(
                    f"{name} = {part!r} m: a tube part is 0 or at least {PART_LENGTH_MIN:g} m"
                )
        _in_range("tube length L_s + L_c", L_s + L_c, *TUBE_LENGTH_RANGE, "m")
        set_(self, "L_s", L_s)
        set_(self, "L_c", L_c)
        kappa = finite_float("tube.kappa", self.kappa)
        set_(self, "kappa", _in_range("tube.kappa", kappa, -KAPPA_MAX, KAPPA_MAX, "1/m"))
        d_out = _in_range("tube.d_out", positive_float("tube.d_out", self.d_out),
                          *DIAMETER_RANGE, "m")  # fmt: skip
        d_in = finite_float("tube.d_in", self.d_in)
        if d_in < 0:
            raise ConfigurationError(f"tube.d_in must be >= 0 m, got {self.d_in!r}")
        if d_in >= d_out:
            raise ConfigurationError(
                f"tube.d_in must be < d_out, got d_in={self.d_in!r} >= d_out={self.d_out!r}"
            )
        if d_out - d_in < 2 * WALL_MIN:
            raise ConfigurationError(
                f"tube wall (d_out - d_in) / 2 = {(d_out - d_in) / 2!r} m is thinner than "
                f"{WALL_MIN:g} m (d_out={self.d_out!r}, d_in={self.d_in!r})"
            )
        set_(self, "d_out", d_out)
        set_(self, "d_in", d_in)
        set_(self, "E", _in_range("tube.E", positive_float("tube.E", self.E), *MODULUS_RANGE, "Pa"))
        if (self.nu is None) == (self.G is None):
            raise ConfigurationError(
                f"give exactly one of tube.nu and tube.G, got nu={self.nu!r}, G={self.G!r}"
            )
        if self.nu is not None:
            nu = finite_float("tube.nu", self.nu)
            if not -1.0 < nu < 0.5:
                raise ConfigurationError(f"tube.nu must be in (-1, 0.5), got {self.nu!r}")
            set_(self, "nu", nu)
        else:
            set_(self, "G", _in_range("tube.G", positive_float("tube.G", self.G), *MODULUS_RANGE,
                                      "Pa"))  # fmt: skip

    @property
    def L(self) -> float:
        """Total length ``L_s + L_c`` (m)."""
        return self.L_s + self.L_c

    @property
    def shear_modulus(self) -> float:
        """Shear modulus (Pa): ``G`` if given, else ``E / (2 (1 + nu))``."""
        if self.G is not None:
            return self.G
        nu = float(self.nu) if self.nu is not None else 0.0  # exactly one is set (__post_init__)
        return self.E / (2.0 * (1.0 + nu))

    @property
    def I(self) -> float:  # noqa: E743 - the conventional symbol
        """Second moment of area (m^4)."""
        return math.pi / 64.0 * (self.d_out**4 - self.d_in**4)

    @property
    def J(self) -> float:
        """Polar moment of area (m^4), ``2 I``."""
        return 2.0 * self.I

    @property
    def bending_stiffness(self) -> float:
        """``E I`` (N m^2)."""
        return self.E * self.I

    @property
    def torsional_stiffness(self) -> float:
        """``G J`` (N m^2)."""
        return self.shear_modulus * self.J

    def to_dict(self) -> dict[str, float]:
        """Tube parameters as a plain dict (the robot TOML keys)."""
        out = {
            "L_s": self.L_s,
            "L_c": self.L_c,
            "kappa": self.kappa,
            "d_out": self.d_out,
            "d_in": self.d_in,
            "E": self.E,
        }
        if self.nu is not None:
            out["nu"] = self.nu
        elif self.G is not None:
            out["G"] = self.G
        return out


@dataclass(frozen=True)
class Segment:
    """A piece of the exposed backbone where no tube starts, ends or changes curvature.

    Attributes
    ----------
    s0, s1 : float
        Arc-length bounds (m), ``s0 < s1``.
    present : tuple of bool
        ``present[i]`` is True when tube i covers this segment.
    curved : tuple of bool
        ``curved[i]`` is True when tube i is present and in its curved part here.
    """

    s0: float
    s1: float
    present: tuple[bool, ...]
    curved: tuple[bool, ...]

    @property
    def length(self) -> float:
        """Segment length (m)."""
        return self.s1 - self.s0


@dataclass(frozen=True)
class Robot:
    """A concentric tube robot: tubes listed innermost first.

    Parameters
    ----------
    tubes : sequence of Tube
        At least one tube; ``tubes[0]`` is the innermost.
    name : str
        A short name for files and logs.
    source : str
        Where the numbers come from (a citation).
    """

    tubes: tuple[Tube, ...]
    name: str = "robot"
    source: str = ""
    _hash: str = field(default="", init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        tubes = tuple(self.tubes)
        if len(tubes) < 1:
            raise ConfigurationError("robot.tubes must hold at least one tube, got none")
        for k, tube in enumerate(tubes):
            if not isinstance(tube, Tube):
                raise ConfigurationError(f"robot.tubes[{k}] must be a Tube, got {tube!r}")
        for k in range(1, len(tubes)):
            inner, outer = tubes[k - 1], tubes[k]
            if inner.d_out > outer.d_in + 1e-12:
                raise ConfigurationError(
                    f"tubes must nest: tube {k} d_out={inner.d_out!r} m exceeds "
                    f"tube {k + 1} d_in={outer.d_in!r} m"
                )
        object.__setattr__(self, "tubes", tubes)
        object.__setattr__(self, "name", str(self.name))
        object.__setattr__(self, "source", str(self.source))
        object.__setattr__(self, "_hash", _digest(self.to_dict(with_meta=False)))

    # ------------------------------------------------------------------ properties
    @property
    def n_tubes(self) -> int:
        """Number of tubes ``m``."""
        return len(self.tubes)

    @property
    def lengths(self) -> np.ndarray:
        """Total tube lengths ``L_i`` (m), shape (m,)."""
        return np.array([t.L for t in self.tubes])

    @property
    def bending_stiffness(self) -> np.ndarray:
        """``E_i I_i`` (N m^2), shape (m,)."""
        return np.array([t.bending_stiffness for t in self.tubes])

    @property
    def torsional_stiffness(self) -> np.ndarray:
        """``G_i J_i`` (N m^2), shape (m,)."""
        return np.array([t.torsional_stiffness for t in self.tubes])

    @property
    def kappa(self) -> np.ndarray:
        """Pre-curvatures (1/m), shape (m,)."""
        return np.array([t.kappa for t in self.tubes])

    @property
    def hash(self) -> str:
        """SHA-256 (hex, 16 characters) of the tube parameters; the name is not part of it."""
        return self._hash

    def default_configuration(self) -> Configuration:
        """All tubes unrotated and fully extended: ``alpha = beta = 0``."""
        m = self.n_tubes
        return Configuration(alpha=(0.0,) * m, beta=(0.0,) * m)

    # ------------------------------------------------------------------ geometry
    def length(self, q: Configuration) -> float:
        """Exposed robot length ``S = L_1 + beta_1`` (m) for configuration ``q``."""
        self.check_configuration(q)
        return float(self.tubes[0].L + q.beta[0])

    def check_configuration(self, q: Configuration) -> None:
        """Raise :class:`ConfigurationError` unless ``q`` is valid and nested for this robot."""
        if not isinstance(q, Configuration):
            raise ConfigurationError(f"q must be a Configuration, got {type(q).__name__}")
        m = self.n_tubes
        if q.n_tubes != m:
            raise ConfigurationError(
                f"q has {q.n_tubes} tubes but robot {self.name!r} has {m}: alpha={q.alpha}"
            )
        ends = [t.L + b for t, b in zip(self.tubes, q.beta)]
        for i in range(m):
            if ends[i] <= 0:
                raise ConfigurationError(
                    f"beta[{i}]={q.beta[i]!r} m retracts tube {i + 1} (L={self.tubes[i].L!r} m) "
                    "completely behind the base plate"
                )
        for i in range(1, m):
            if q.beta[i - 1] > q.beta[i] + 1e-12:
                raise ConfigurationError(
                    f"non-nested configuration: beta[{i - 1}]={q.beta[i - 1]!r} > "
                    f"beta[{i}]={q.beta[i]!r} (inner tubes must start behind outer ones)"
                )
            if ends[i - 1] < ends[i] - 1e-12:
                raise ConfigurationError(
                    f"non-nested configuration: tube {i} ends at {ends[i - 1]!r} m before "
                    f"tube {i + 1} at {ends[i]!r} m (need L_{i}+beta_{i} >= L_{i + 1}+beta_{i + 1})"
                )

    def transition_points(self, q: Configuration) -> list[tuple[float, str, int]]:
        """Arc lengths in ``(0, S)`` where a tube ends or its curved part begins.

        Returns
        -------
        list of (s, kind, tube_index)
            Sorted by ``s``; ``kind`` is ``"curve"`` (curved part begins) or ``"end"``.
        """
        S = self.length(q)
        out: list[tuple[float, str, int]] = []
        for i, (tube, beta) in enumerate(zip(self.tubes, q.beta)):
            s_curve = beta + tube.L_s
            s_end = beta + tube.L
            if tube.L_c > 0 and 0.0 < s_curve < S:
                out.append((float(s_curve), "curve", i))
            if i > 0 and s_end < S:
                out.append((float(s_end), "end", i))
        out.sort(key=lambda item: (item[0], item[1], item[2]))
        return out

    def segments(self, q: Configuration, merge_tol: float = 1e-9) -> list[Segment]:
        """Split ``[0, S]`` at every transition point.

        Transition points closer than ``merge_tol`` (m) are merged, so no segment is shorter.
        """
        S = self.length(q)
        cuts = [0.0]
        for s, _, _ in self.transition_points(q):
            if s - cuts[-1] > merge_tol and S - s > merge_tol:
                cuts.append(s)
        cuts.append(S)
        segs = []
        for s0, s1 in zip(cuts[:-1], cuts[1:]):
            mid = 0.5 * (s0 + s1)
            present = []
            curved = []
            for tube, beta in zip(self.tubes, q.beta):
                here = mid < beta + tube.L
                present.append(bool(here))
                curved.append(bool(here and tube.L_c > 0 and mid > beta + tube.L_s))
            segs.append(Segment(s0, s1, tuple(present), tuple(curved)))
        return segs

    def topology(self, q: Configuration) -> tuple[tuple[bool, ...], ...]:
        """The segment topology: per segment, which tubes are present and which curved.

        Two configurations with the same topology can share one collocation model.
        """
        return tuple(seg.present + seg.curved for seg in self.segments(q))

    # ------------------------------------------------------------------ serialisation
    def to_dict(self, with_meta: bool = True) -> dict[str, Any]:
        """The robot as the TOML structure (``name``, ``source``, ``tube`` list)."""
        out: dict[str, Any] = {"tube": [t.to_dict() for t in self.tubes]}
        if with_meta:
            out = {"name": self.name, "source": self.source, **out}
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any], origin: str = "robot") -> Robot:
        """Build a robot from the TOML structure; unknown keys raise naming ``origin``."""
        if not isinstance(data, dict):
            raise DataFileError(f"{origin}: expected a table, got {type(data).__name__}")
        unknown = set(data) - _ROBOT_KEYS
        if unknown:
            raise ConfigurationError(f"{origin}: unknown key(s) {sorted(unknown)}")
        tubes_raw = data.get("tube")
        if not isinstance(tubes_raw, list) or not tubes_raw:
            raise ConfigurationError(f"{origin}: needs at least one [[tube]] table")
        tubes = []
        for k, raw in enumerate(tubes_raw):
            if not isinstance(raw, dict):
                raise ConfigurationError(f"{origin}: tube {k + 1} must be a table")
            bad = set(raw) - _TUBE_KEYS
            if bad:
                raise ConfigurationError(f"{origin}: tube {k + 1} has unknown key(s) {sorted(bad)}")
            missing = {"L_s", "L_c", "kappa", "d_out", "d_in", "E"} - set(raw)
            if missing:
                raise ConfigurationError(f"{origin}: tube {k + 1} lacks key(s) {sorted(missing)}")
            try:
                tubes.append(Tube(**raw))
            except ConfigurationError as err:
                raise ConfigurationError(f"{origin}: tube {k + 1}: {err}") from err
        return cls(
            tubes=tuple(tubes),
            name=str(data.get("name", "robot")),
            source=str(data.get("source", "")),
        )

    def to_toml(self) -> str:
        """The robot as TOML text in the ``configs/robots`` format."""
        lines = [f"name = {json.dumps(self.name)}"]
        if self.source:
            lines.append(f"source = {json.dumps(self.source)}")
        for tube in self.tubes:
            lines.append("")
            lines.append("[[tube]]")
            for key, value in tube.to_dict().items():
                lines.append(f"{key} = {value!r}")
        return "\n".join(lines) + "\n"


def _digest(data: Any) -> str:
    text = json.dumps(data, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def robot_search_paths() -> list[Path]:
    """Folders searched for ``NAME.toml`` by :func:`load_robot`, in order.

    ``$CTCR_EST_CONFIGS/robots`` if set, the repository's ``configs/robots`` (source checkout or
    editable install), then ``<prefix>/share/ctcr-est/configs/robots`` (wheel install).
    """
    return search_paths("robots")


def available_robots() -> list[str]:
    """Names of the robot files found on :func:`robot_search_paths`."""
    return available("robots")


def load_robot(name_or_path: str | os.PathLike[str]) -> Robot:
    """Load a robot from ``configs/robots/NAME.toml`` or from a path to a TOML file.

    Raises
    ------
    DataFileError
        The file is missing or is not valid TOML.
    ConfigurationError
        The file has unknown keys or invalid tube parameters.
    """
    path, data = read_config("robots", "robot", name_or_path)
    robot = Robot.from_dict(data, origin=str(path))
    if "name" not in data:
        robot = Robot(tubes=robot.tubes, name=path.stem, source=robot.source)
    return robot
