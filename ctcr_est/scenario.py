"""Dataset scenarios: how configurations, loads and markers are sampled (``configs/scenarios``).

A scenario file is TOML with the keys of :class:`Scenario`; unknown keys are an error naming the
key and the file. The seed paper's scenarios: 1 (alpha = beta = 0), 2 (beta = 0, 0 <= alpha_i <
pi/2), 3 (0 <= alpha_i < pi/2, tubes retracted up to half their length, nested).
"""

from __future__ import annotations

import dataclasses
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ._configs import available, read_config, search_paths
from .configuration import Configuration
from .errors import ConfigurationError
from .loads import GaussianLoads
from .robot import Robot

__all__ = [
    "Scenario",
    "MarkerLayout",
    "load_scenario",
    "available_scenarios",
    "scenario_search_paths",
]

_LAYOUTS = ("even", "material")
_DIRECTIONS = ("d1", "d1d2")


@dataclass(frozen=True)
class MarkerLayout:
    """Where the markers sit on the backbone.

    Attributes
    ----------
    kind : {"even", "material"}
        ``"even"``: ``count`` markers at ``s_k = k S / count``, k = 1..count (evenly spaced on
        (0, S], moving with S). ``"material"``: fixed material points on the tubes, given as
        ``points = [(tube, distance), ...]`` (tube numbered from 1, innermost; distance in m from
        the tube's proximal end): the marker sits at ``s = beta_tube + distance`` and is missing
        (NaN) when that is outside ``(0, L_tube + beta_tube]``.
    count : int
        Number of markers for ``"even"``.
    points : tuple of (int, float)
        Material points for ``"material"``.
    """

    kind: str = "even"
    count: int = 12
    points: tuple[tuple[int, float], ...] = ()

    def __post_init__(self) -> None:
        if self.kind not in _LAYOUTS:
            raise ConfigurationError(f"markers.kind must be one of {_LAYOUTS}, got {self.kind!r}")
        if self.kind == "even":
            if not isinstance(self.count, int) or isinstance(self.count, bool) or self.count < 1:
                raise ConfigurationError(
                    f"markers.count must be an integer >= 1, got {self.count!r}"
                )
        else:
            pts = tuple((int(t), float(d)) for t, d in self.points)
            if not pts:
                raise ConfigurationError("markers.points must list (tube, distance) pairs")
            for k, (t, d) in enumerate(pts):
                if t < 1 or not math.isfinite(d) or d < 0:
                    raise ConfigurationError(f"markers.points[{k}] = {(t, d)!r} is invalid")
            object.__setattr__(self, "points", pts)

    @property
    def n_markers(self) -> int:
        """Number of marker slots ``K``."""
        return self.count if self.kind == "even" else len(self.points)

    def arc_lengths(self, robot: Robot, q: Configuration) -> np.ndarray:
        """Marker arc lengths (m), shape (K,); NaN for a material point that is not exposed."""
        S = robot.length(q)
        if self.kind == "even":
            return S * np.arange(1, self.count + 1) / self.count
        out = np.full(len(self.points), np.nan)
        for k, (tube, dist) in enumerate(self.points):
            if tube > robot.n_tubes:
                raise ConfigurationError(
                    f"markers.points[{k}] names tube {tube} but the robot has {robot.n_tubes}"
                )
            s = q.beta[tube - 1] + dist
            if 0.0 < s <= robot.tubes[tube - 1].L + q.beta[tube - 1] + 1e-12:
                out[k] = min(s, S)
        return out

    def to_dict(self) -> dict[str, Any]:
        """Plain dict (for manifests and checkpoints)."""
        if self.kind == "even":
            return {"kind": "even", "count": self.count}
        return {"kind": "material", "points": [list(p) for p in self.points]}


@dataclass(frozen=True)
class Scenario:
    """How a dataset is sampled.

    Attributes
    ----------
    name : str
    robot : str
        Robot name or path (``configs/robots``); the generator may be given a Robot instead.
    n_peaks : int
        Number of Gaussian components N per sample (1 to 7).
    amplitude_max : float
        Bound on each component's amplitude norm ``|(ax, ay)|`` (N/m).
    mu_range : (float, float)
        Peak locations as fractions of S, ``0 < lo < hi < 1`` (away from base and tip).
    c : float
        Concentration of every component (1/m^2); 1000 gives sigma of about 22 mm.
    directions : {"d1", "d1d2"}
        Forces along d1 only (``ay = 0``), or along d1 and d2 (uniform in the disk).
    alpha_range : (float, float)
        Every ``alpha_i`` uniform in ``[lo, hi)`` (rad); ``(0, 0)`` fixes them at 0.
    retraction_max : float
        Tube i's ``beta_i`` uniform in ``(-retraction_max * L_i, 0]``, resampled until nested;
        0 keeps all tubes fully extended.
    markers : MarkerLayout
    marker_noise : float
        Standard deviation of isotropic Gaussian marker noise (m).
    n_samples : int
    seed : int
    n_peaks_min : int, optional
        With ``n_peaks_min < n_peaks``, each sample draws its own count uniformly in
        ``n_peaks_min..n_peaks`` (mixed counts in one dataset); the absent components are stored
        as zero-amplitude rows of ``loads`` (amplitude 0, ``mu`` 0.5 S). None: every sample has
        ``n_peaks``.
    c_range : (float, float), optional
        Each component's concentration log-uniform in ``[lo, hi]`` (1/m^2) instead of the fixed
        ``c``.
    max_missing : int
        Marker dropout: each sample hides a uniform number ``0..max_missing`` of randomly chosen
        markers (NaN rows of ``markers``; ``markers_clean`` keeps them).
    """

    name: str = "scenario"
    robot: str = "paper_2tube"
    n_peaks: int = 1
    amplitude_max: float = 1.0
    mu_range: tuple[float, float] = (0.1, 0.9)
    c: float = 1000.0
    directions: str = "d1"
    alpha_range: tuple[float, float] = (0.0, 0.0)
    retraction_max: float = 0.0
    markers: MarkerLayout = dataclasses.field(default_factory=MarkerLayout)
    marker_noise: float = 0.0
    n_samples: int = 1000
    seed: int = 0
    description: str = ""
    n_peaks_min: int | None = None
    c_range: tuple[float, float] | None = None
    max_missing: int = 0

    def __post_init__(self) -> None:
        def bad(field: str, value: Any, why: str) -> ConfigurationError:
            return ConfigurationError(f"scenario {self.name!r}: {field} = {value!r} {why}")

        if not isinstance(self.n_peaks, int) or not 0 <= self.n_peaks <= 7:
            raise bad("n_peaks", self.n_peaks, "must be an integer in 0..7")
        if not (math.isfinite(self.amplitude_max) and self.amplitude_max >= 0):
            raise bad("amplitude_max", self.amplitude_max, "must be >= 0 N/m")
        lo, hi = (float(v) for v in self.mu_range)
        if not 0.0 < lo < hi < 1.0:
            raise bad("mu_range", self.mu_range, "must satisfy 0 < lo < hi < 1 (fractions of S)")
        object.__setattr__(self, "mu_range", (lo, hi))
        if not (math.isfinite(self.c) and self.c > 0):
            raise bad("c", self.c, "must be > 0 1/m^2")
        if self.directions not in _DIRECTIONS:
            raise bad("directions", self.directions, f"must be one of {_DIRECTIONS}")
        a_lo, a_hi = (float(v) for v in self.alpha_range)
        if not (math.isfinite(a_lo) and math.isfinite(a_hi) and a_lo <= a_hi):
            raise bad("alpha_range", self.alpha_range, "must be finite with lo <= hi")
        object.__setattr__(self, "alpha_range", (a_lo, a_hi))
        if not 0.0 <= self.retraction_max < 1.0:
            raise bad("retraction_max", self.retraction_max, "must be in [0, 1)")
        if not (math.isfinite(self.marker_noise) and self.marker_noise >= 0):
            raise bad("marker_noise", self.marker_noise, "must be >= 0 m")
        if not isinstance(self.n_samples, int) or self.n_samples < 1:
            raise bad("n_samples", self.n_samples, "must be an integer >= 1")
        if not isinstance(self.seed, int) or self.seed < 0:
            raise bad("seed", self.seed, "must be an integer >= 0")
        if not isinstance(self.markers, MarkerLayout):
            raise bad("markers", self.markers, "must be a MarkerLayout")
        if self.n_peaks_min is not None and (
            not isinstance(self.n_peaks_min, int)
            or isinstance(self.n_peaks_min, bool)
            or not 0 <= self.n_peaks_min <= self.n_peaks
        ):
            raise bad(
                "n_peaks_min",
                self.n_peaks_min,
                f"must be an integer in 0..n_peaks ({self.n_peaks})",
            )
        if self.c_range is not None:
            c_lo, c_hi = (float(v) for v in self.c_range)
            if not (math.isfinite(c_lo) and math.isfinite(c_hi) and 0 < c_lo <= c_hi):
                raise bad("c_range", self.c_range, "must satisfy 0 < lo <= hi (1/m^2)")
            object.__setattr__(self, "c_range", (c_lo, c_hi))
        if (
            not isinstance(self.max_missing, int)
            or isinstance(self.max_missing, bool)
            or not 0 <= self.max_missing < self.markers.n_markers
        ):
            raise bad(
                "max_missing",
                self.max_missing,
                f"must be an integer in 0..{self.markers.n_markers - 1} (fewer than the markers)",
            )

    @property
    def peak_counts(self) -> tuple[int, int]:
        """Smallest and largest number of Gaussian components per sample."""
        lo = self.n_peaks if self.n_peaks_min is None else self.n_peaks_min
        return lo, self.n_peaks

    # ---------------------------------------------------------------- sampling
    def sample(
        self, robot: Robot, index: int
    ) -> tuple[Configuration, GaussianLoads, np.random.Generator]:
        """Configuration and loads of sample ``index``; depends only on ``(seed, index)``.

        Returns the generator too (positioned after the draws), for the marker noise.
        """
        rng = np.random.default_rng([self.seed, index])
        m = robot.n_tubes
        a_lo, a_hi = self.alpha_range
        alpha = rng.uniform(a_lo, a_hi, size=m) if a_hi > a_lo else np.full(m, a_lo)
        beta = np.zeros(m)
        if self.retraction_max > 0:
            lengths = robot.lengths
            for _ in range(10_000):
                beta = -rng.uniform(0.0, self.retraction_max, size=m) * lengths
                ends = lengths + beta
                if np.all(np.diff(beta) >= 0) and np.all(np.diff(ends) <= 0):
                    break
            else:  # pragma: no cover - only for pathological robots
                raise ConfigurationError(
                    f"scenario {self.name!r}: could not sample a nested configuration"
                )
        q = Configuration(alpha=tuple(alpha), beta=tuple(beta))
        S = robot.length(q)
        n = self.n_peaks
        n_lo, _ = self.peak_counts
        # the new options draw after the seed scenarios' draws, so those reproduce unchanged
        n_used = n if n_lo == n else int(rng.integers(n_lo, n + 1))
        if self.directions == "d1":
            ax = rng.uniform(-self.amplitude_max, self.amplitude_max, size=n)
            ay = np.zeros(n)
        else:
            radius = self.amplitude_max * np.sqrt(rng.uniform(0.0, 1.0, size=n))
            angle = rng.uniform(0.0, 2.0 * np.pi, size=n)
            ax, ay = radius * np.cos(angle), radius * np.sin(angle)
        lo, hi = self.mu_range
        mu = rng.uniform(lo * S, hi * S, size=n)
        if self.c_range is not None:
            c_lo, c_hi = self.c_range
            c = np.exp(rng.uniform(math.log(c_lo), math.log(c_hi), size=n))
        else:
            c = np.full(n, self.c)
        if n_used < n:
            ax[n_used:], ay[n_used:], mu[n_used:] = 0.0, 0.0, 0.5 * S
        loads = GaussianLoads(ax=tuple(ax), ay=tuple(ay), mu=tuple(mu), c=tuple(c))
        return q, loads, rng

    def dropout(self, rng: np.random.Generator) -> np.ndarray:
        """Which markers this sample hides, shape (K,) bool (draws only if ``max_missing``)."""
        K = self.markers.n_markers
        hide = np.zeros(K, dtype=bool)
        if self.max_missing > 0:
            count = int(rng.integers(0, self.max_missing + 1))
            hide[rng.choice(K, size=count, replace=False)] = True
        return hide

    # ---------------------------------------------------------------- (de)serialisation
    def to_dict(self) -> dict[str, Any]:
        """Plain dict (resolved scenario, for manifests)."""
        out = dataclasses.asdict(self)
        out["markers"] = self.markers.to_dict()
        out["mu_range"] = list(self.mu_range)
        out["alpha_range"] = list(self.alpha_range)
        # the workspace options are written only when used, so the seed scenarios' manifests
        # (and the resume keys of their datasets) are those of earlier versions
        if self.c_range is not None:
            out["c_range"] = list(self.c_range)
        else:
            del out["c_range"]
        if self.n_peaks_min is None:
            del out["n_peaks_min"]
        if self.max_missing == 0:
            del out["max_missing"]
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any], origin: str = "scenario") -> Scenario:
        """Build from the TOML structure; unknown keys raise naming ``origin``."""
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise ConfigurationError(
                f"{origin}: unknown key(s) {sorted(unknown)}; known: {sorted(known)}"
            )
        kwargs = dict(data)
        markers = kwargs.get("markers", {})
        if isinstance(markers, dict):
            bad = set(markers) - {"kind", "count", "points"}
            if bad:
                raise ConfigurationError(f"{origin}: unknown key(s) {sorted(bad)} in [markers]")
            kwargs["markers"] = MarkerLayout(**markers)
        for key in ("mu_range", "alpha_range", "c_range"):
            if key in kwargs and not (key == "c_range" and kwargs[key] is None):
                value = kwargs[key]
                if not isinstance(value, (list, tuple)) or len(value) != 2:
                    raise ConfigurationError(f"{origin}: {key} must be [lo, hi], got {value!r}")
                kwargs[key] = tuple(float(v) for v in value)
        for key in ("amplitude_max", "c", "marker_noise", "retraction_max"):
            if key in kwargs and isinstance(kwargs[key], int) and not isinstance(kwargs[key], bool):
                kwargs[key] = float(kwargs[key])
        try:
            return cls(**kwargs)
        except TypeError as err:
            raise ConfigurationError(f"{origin}: {err}") from err

    def replace(self, **changes: Any) -> Scenario:
        """A copy with some fields changed (validated again)."""
        unknown = set(changes) - {f.name for f in dataclasses.fields(self)}
        if unknown:
            raise ConfigurationError(f"unknown scenario field(s) {sorted(unknown)}")
        return dataclasses.replace(self, **changes)


def scenario_search_paths() -> list[Path]:
    """Folders searched for ``NAME.toml`` by :func:`load_scenario` (see ``robot_search_paths``)."""
    return search_paths("scenarios")


def available_scenarios() -> list[str]:
    """Names of the scenario files found."""
    return available("scenarios")


def load_scenario(name_or_path: str | os.PathLike[str] | Scenario) -> Scenario:
    """Load a scenario from ``configs/scenarios/NAME.toml`` or a TOML path."""
    if isinstance(name_or_path, Scenario):
        return name_or_path
    path, data = read_config("scenarios", "scenario", name_or_path)
    data.setdefault("name", path.stem)
    return Scenario.from_dict(data, origin=str(path))
