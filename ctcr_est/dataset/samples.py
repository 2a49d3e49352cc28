"""The in-memory dataset (:class:`Dataset`) and what every shard of one holds: the arrays
(:data:`FIELDS`) and their shapes (:class:`ShardLayout`; the profile length ``N_PROFILE`` is
:data:`ctcr_est.estimate.N_PROFILE`)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..errors import ConfigurationError
from ..estimate import N_PROFILE
from ..robot import Robot
from ..scenario import Scenario

__all__ = [
    "FORMAT_VERSION",
    "FIELDS",
    "FINITE_FIELDS",
    "ShardLayout",
    "Dataset",
]

FORMAT_VERSION = 1
"""The manifest's ``format_version`` this ctcr-est writes and reads."""

FIELDS = ("index", "q", "loads", "s_markers", "markers_clean", "markers", "f_body", "f_world")
"""The arrays of every shard and of a :class:`Dataset`, in this order (shapes:
:meth:`ShardLayout.shapes`)."""

FINITE_FIELDS = ("q", "loads", "f_body", "f_world")
"""Arrays that must be finite; markers and their arc lengths may hold NaN (hidden markers)."""


@dataclass(frozen=True)
class ShardLayout:
    """What every shard of one dataset holds: ``m`` tubes, ``K`` markers, ``N`` load components."""

    n_tubes: int
    n_markers: int
    n_peaks: int

    @classmethod
    def of(cls, robot: Robot, scenario: Scenario) -> ShardLayout:
        """The layout of the samples of ``scenario`` for ``robot``."""
        return cls(robot.n_tubes, scenario.markers.n_markers, scenario.n_peaks)

    def shapes(self, n: int) -> dict[str, tuple[int, ...]]:
        """The shape of every array of ``n`` samples."""
        m, K, N = self.n_tubes, self.n_markers, self.n_peaks
        return {
            "index": (n,),
            "q": (n, 2 * m),
            "loads": (n, N, 4),
            "s_markers": (n, K),
            "markers_clean": (n, K, 3),
            "markers": (n, K, 3),
            "f_body": (n, N_PROFILE, 2),
            "f_world": (n, N_PROFILE, 3),
        }

    def describe(self, n: int) -> str:
        """The layout of ``n`` samples in words (for error messages)."""
        return (
            f"n = {n} samples, K = {self.n_markers} markers, m = {self.n_tubes} tubes, "
            f"N = {self.n_peaks} loads, {N_PROFILE} profile points"
        )


@dataclass(frozen=True)
class Dataset:
    """Samples of (markers, configuration) with their force profiles.

    Attributes
    ----------
    index : ndarray, shape (n,)
        Sample numbers (failed samples are absent; see ``failures``).
    q : ndarray, shape (n, 2m)
        Configurations ``(alpha_1..alpha_m, beta_1..beta_m)`` (rad, m).
    loads : ndarray, shape (n, N, 4)
        Gaussian parameters per component: ``ax, ay`` (N/m), ``mu`` (m), ``c`` (1/m^2).
    s_markers : ndarray, shape (n, K)
        Marker arc lengths (m); NaN for a marker that is not exposed.
    markers_clean, markers : ndarray, shape (n, K, 3)
        Marker positions (m) in the base frame without and with the scenario's noise; NaN rows
        for markers that are not exposed.
    f_body : ndarray, shape (n, 50, 2)
        Body-frame force density on ``linspace(0, S, 50)`` (N/m).
    f_world : ndarray, shape (n, 50, 3)
        The same as world-frame vectors ``R(s) [fx, fy, 0]`` (N/m).
    meta : dict
        The manifest: resolved scenario, robot, versions, counts.
    failures : list of dict
        Samples whose solve failed: index, q, loads and the reason.
    """

    index: np.ndarray
    q: np.ndarray
    loads: np.ndarray
    s_markers: np.ndarray
    markers_clean: np.ndarray
    markers: np.ndarray
    f_body: np.ndarray
    f_world: np.ndarray
    meta: dict[str, Any] = field(default_factory=dict)
    failures: list[dict[str, Any]] = field(default_factory=list)

    def __len__(self) -> int:
        return int(self.index.shape[0])

    @property
    def robot(self) -> Robot:
        """The robot the data were generated for."""
        return Robot.from_dict(self.meta["robot"], origin="dataset manifest")

    @property
    def scenario(self) -> Scenario:
        """The resolved scenario."""
        return Scenario.from_dict(self.meta["scenario"], origin="dataset manifest")

    @property
    def s_grid(self) -> np.ndarray:
        """Profile arc lengths per sample (m), shape (n, 50)."""
        m = self.q.shape[1] // 2
        tubes = self.meta["robot"]["tube"]
        L1 = float(tubes[0]["L_s"]) + float(tubes[0]["L_c"])
        S = L1 + self.q[:, m]
        return S[:, None] * np.linspace(0.0, 1.0, N_PROFILE)[None, :]

    def subset(self, rows: np.ndarray | slice) -> Dataset:
        """The samples at ``rows`` (positions, not sample numbers)."""
        arrays = {name: getattr(self, name)[rows] for name in FIELDS}
        return Dataset(meta=self.meta, failures=self.failures, **arrays)

    def split(self, train_fraction: float = 0.6, seed: int = 0) -> tuple[Dataset, Dataset]:
        """Random split into (train, test) with ``train_fraction`` of the samples in train."""
        if not 0.0 < train_fraction < 1.0:
            raise ConfigurationError(f"train_fraction must be in (0, 1), got {train_fraction!r}")
        order = np.random.default_rng(seed).permutation(len(self))
        k = int(round(train_fraction * len(self)))
        return self.subset(np.sort(order[:k])), self.subset(np.sort(order[k:]))

    @staticmethod
    def concatenate(parts: list[Dataset]) -> Dataset:
        """Join datasets of the same robot and marker layout (e.g. several peak counts).

        Load arrays with fewer components are padded with zero-amplitude components.
        """
        if not parts:
            raise ConfigurationError("concatenate needs at least one dataset")
        n_max = max(p.loads.shape[1] for p in parts)
        arrays: dict[str, list[np.ndarray]] = {name: [] for name in FIELDS}
        for p in parts:
            if p.meta.get("robot_hash") != parts[0].meta.get("robot_hash"):
                raise ConfigurationError("cannot concatenate datasets of different robots")
            if p.markers.shape[1] != parts[0].markers.shape[1]:
                raise ConfigurationError("cannot concatenate datasets with different marker counts")
            for name in FIELDS:
                value = getattr(p, name)
                if name == "loads" and value.shape[1] < n_max:
                    pad = np.zeros((value.shape[0], n_max - value.shape[1], 4))
                    pad[:, :, 2] = 0.5 * float(np.nanmax(p.s_markers))
                    pad[:, :, 3] = 1000.0
                    value = np.concatenate([value, pad], axis=1)
                arrays[name].append(value)
        meta = dict(parts[0].meta)
        meta["parts"] = [p.meta.get("scenario", {}).get("name") for p in parts]
        return Dataset(
            meta=meta,
            failures=[f for p in parts for f in p.failures],
            **{k: np.concatenate(v) for k, v in arrays.items()},
        )
