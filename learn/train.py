"""Training of the DDCA cascade and the MLP baseline, and the paper's error metric.

Protocols (the seed paper's Sec. II-D and III-A), for a list of datasets ordered by the number of
force peaks (1, 2, ...):

``train_ddca(ds, mode="single")``
    One dataset; cascades are added until a new one lowers the validation profile error by less
    than ``network.cascade_tol`` (0.01 N/m) or ``network.max_cascades`` were trained.
``train_ddca([ds1, ds2, ...], mode="transfer")``
    DDCA-transfer: exactly one new cascade per dataset, trained on that dataset with the earlier
    cascades frozen.
``train_ddca([ds1, ds2, ...], mode="transfer_opt")``
    DDCA-transfer-opt: per dataset, cascades are added until converged as in ``"single"`` (at
    least one per dataset).
``train_mlp([ds1, ..., dsN], depth=...)``
    The baseline trained on the union of the datasets (the paper's fair comparison: the MLP for
    N peaks sees all data with up to N peaks), ``depth`` hidden layers (the DDCA's cascade
    count).
``extend_ddca(model, [ds], mode="transfer")``
    Continue a trained DDCA with new data (transfer, or adaptation to recorded data).

Our additions (off by default, the paper's protocol): ``NetworkOptions(linear_cascade=True)``
fits a closed-form linear cascade first (:func:`fit_linear_cascade`), and ``cumulative=True``
trains each dataset's cascades on the union of the datasets so far. A cascade after the first is
kept only when it lowers the validation error with ``cumulative=True``, except in
``"transfer"`` mode (exactly one per dataset, as in the paper); the paper's protocol keeps at
least one per dataset.

Optimisation follows scikit-learn's ``MLPRegressor`` with the paper's Table I: Adam (lr 1e-3,
beta1 0.9, beta2 0.999, eps 1e-8), minibatches of ``min(200, n)``, at most 200 epochs, and the
per-batch loss ``0.5 mean((z - z_target)^2) + alpha / (2 n_batch) * sum ||W||_F^2`` over the
weight matrices (not biases) of the network being trained, ``alpha = 0.1`` -- scikit-learn's
L2 term, which divides by the minibatch size. Deviations, on purpose: the targets are
standardised (per-entry mean, one global scale, see :class:`learn.models.Normalization`) so the
loss and its tolerance do not depend on the force magnitudes, and stopping watches a held-out
validation split (``validation_fraction`` of each dataset) instead of the training loss: the
epoch counts as no improvement when the validation loss is not below ``best - tol``; training
stops after more than ``n_iter_no_change`` such epochs in a row and the best epoch's weights are
restored.

Training is seeded: one ``torch.Generator`` drives the splits, the initialisation and the
shuffling, and on CPU deterministic algorithms are switched on for the duration of the call, so
two runs with the same options give bit-identical weights.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import json
import logging
import math
import sys
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import torch
from tqdm.auto import tqdm

from ctcr_est.errors import ConfigurationError, CtcrError, MeasurementError
from ctcr_est.robot import Robot

from .features import (
    ALLOWS_MISSING,
    NEEDS_REFERENCE,
    UnloadedReference,
    encode,
    unloaded_reference,
)
from .models import (
    DDCA,
    MLP,
    ForceModel,
    LinearCascade,
    NetworkOptions,
    Normalization,
    check_option_types,
    options_from_dict,
    weight_matrices,
)

__all__ = [
    "TrainingData",
    "TrainingDivergedError",
    "TrainingOptions",
    "extend_ddca",
    "marker_layout_dict",
    "profile_error",
    "profile_rms",
    "train_ddca",
    "train_mlp",
]

log = logging.getLogger(__name__)

Mode = Literal["single", "transfer", "transfer_opt"]


class TrainingDivergedError(CtcrError):
    """The training loss became non-finite (lower ``training.learning_rate``)."""


# ---------------------------------------------------------------------------------------- options
@dataclass(frozen=True)
class TrainingOptions:
    """Optimiser and stopping settings (the ``[training]`` table of a training TOML).

    Parameters
    ----------
    learning_rate, beta1, beta2, eps : float
        Adam settings (Table I: 1e-3, 0.9, 0.999, 1e-8).
    max_epochs : int
        Epochs per network or cascade (200).
    tol : float
        Minimum decrease of the validation loss (standardised units) that counts as progress.
    n_iter_no_change : int
        Stop after more than this many epochs without progress (scikit-learn's 10).
    alpha : float
        L2 penalty, scikit-learn's convention (0.1; see the module docstring).
    batch_size : int
        Minibatch size (scikit-learn's 200, or the training set size when smaller).
    validation_fraction : float
        Share of each dataset held out for stopping, cascade acceptance and residual statistics,
        in (0, 1).
    seed : int
        Seeds splits, initialisation and shuffling.
    augment : bool
        DDCA ReLU cascades: every epoch, draw fresh marker noise and (``"masked"`` encoding)
        dropout on the training split's clean markers (``TrainingData.markers_clean``) instead
        of reusing the dataset's one draw; the validation split keeps its recorded noise.
    device : {"cpu", "cuda", "auto"}
        Where to train; "auto" takes CUDA when available. The returned model is on the CPU.
    num_threads : int or None
        torch intra-op threads during training (restored afterwards); None leaves them.
    progress : bool
        A tqdm bar per network on stderr showing the loss.
    """

    learning_rate: float = 1e-3
    max_epochs: int = 200
    tol: float = 1e-4
    n_iter_no_change: int = 10
    beta1: float = 0.9
    beta2: float = 0.999
    eps: float = 1e-8
    alpha: float = 0.1
    batch_size: int = 200
    validation_fraction: float = 0.2
    seed: int = 0
    device: Literal["cpu", "cuda", "auto"] = "cpu"
    num_threads: int | None = None
    progress: bool = True
    augment: bool = False

    def __post_init__(self) -> None:
        check_option_types(self, "training")
        positive = {"learning_rate": self.learning_rate, "eps": self.eps}
        for name, value in positive.items():
            if not (math.isfinite(value) and value > 0):
                raise ConfigurationError(f"training.{name} must be > 0, got {value!r}")
        for name in ("tol", "alpha"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ConfigurationError(f"training.{name} must be >= 0, got {value!r}")
        for name in ("beta1", "beta2"):
            value = getattr(self, name)
            if not 0 <= value < 1:
                raise ConfigurationError(f"training.{name} must be in [0, 1), got {value!r}")
        for name in ("max_epochs", "batch_size"):
            if getattr(self, name) < 1:
                raise ConfigurationError(
                    f"training.{name} must be >= 1, got {getattr(self, name)!r}"
                )
        if self.n_iter_no_change < 0:
            raise ConfigurationError(
                f"training.n_iter_no_change must be >= 0, got {self.n_iter_no_change!r}"
            )
        if not 0 < self.validation_fraction < 1:
            raise ConfigurationError(
                f"training.validation_fraction must be in (0, 1), got {self.validation_fraction!r}"
            )
        if self.num_threads is not None and self.num_threads < 1:
            raise ConfigurationError(
                f"training.num_threads must be >= 1 or None, got {self.num_threads!r}"
            )

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], origin: str = "training") -> TrainingOptions:
        """From a dict/TOML table; unknown keys raise :class:`ConfigurationError`."""
        return options_from_dict(cls, data, origin)

    def to_dict(self) -> dict[str, Any]:
        """Plain dict (JSON/TOML-serialisable)."""
        return dataclasses.asdict(self)


# ------------------------------------------------------------------------------------------- data
@dataclass(frozen=True, eq=False)
class TrainingData:
    """One training dataset as arrays.

    Parameters
    ----------
    markers : array_like, shape (n, K, 3)
        Marker positions in the base frame (m), finite.
    q : array_like, shape (n, 2m)
        Configurations, alpha (rad) then beta (m).
    f_body : array_like, shape (n, n_s, 2)
        Body-frame load profile on ``linspace(0, S, n_s)`` (N/m), ``n_s = 50`` by convention.
    f_world : array_like, shape (n, n_s, 3), optional
        World-frame load vectors (N/m); needed for ``network.target_frame = "world"``.
    name : str
        A label for logs and history (e.g. ``"scenario1, 2 peaks"``).
    unloaded : learn.features.UnloadedReference, optional
        The unloaded markers ``p0 (n, K, 3)`` and frames ``R0 (n, K, 3, 3)`` of every sample,
        (and response operators) for the ``"deflection"`` and ``"response"`` encodings.
        Training computes them from the robot and ``q`` when
        absent (:meth:`with_unloaded`), so a user never has to.
    markers_clean : array_like, shape (n, K, 3), optional
        The noise-free markers (m), for ``TrainingOptions(augment=True)``: the ReLU cascades
        then see freshly drawn noise (``marker_noise``, m) and, for the ``"masked"``
        encoding, a fresh dropout of ``0..max_missing`` markers every epoch.
    marker_noise : float
    max_missing : int
    """

    markers: np.ndarray
    q: np.ndarray
    f_body: np.ndarray
    f_world: np.ndarray | None = None
    name: str = ""
    unloaded: UnloadedReference | None = None
    markers_clean: np.ndarray | None = None
    marker_noise: float = 0.0
    max_missing: int = 0

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        mk = _float_array("markers", self.markers, 3, missing_rows=True)
        if mk.shape[-1] != 3:
            raise MeasurementError(f"markers must have shape (n, K, 3), got {mk.shape}")
        n = mk.shape[0]
        if n < 2:
            raise MeasurementError(f"a training dataset needs >= 2 samples, got {n}")
        q = _float_array("q", self.q, 2)
        if q.shape[0] != n or q.shape[1] % 2 or q.shape[1] == 0:
            raise MeasurementError(f"q must have shape ({n}, 2m), got {q.shape}")
        fb = _float_array("f_body", self.f_body, 3)
        if fb.shape[0] != n or fb.shape[2] != 2 or fb.shape[1] < 1:
            raise MeasurementError(f"f_body must have shape ({n}, n_s, 2), got {fb.shape}")
        set_(self, "markers", mk)
        set_(self, "q", q)
        set_(self, "f_body", fb)
        if self.f_world is not None:
            fw = _float_array("f_world", self.f_world, 3)
            if fw.shape != (n, fb.shape[1], 3):
                raise MeasurementError(
                    f"f_world must have shape ({n}, {fb.shape[1]}, 3), got {fw.shape}"
                )
            set_(self, "f_world", fw)
        set_(self, "name", str(self.name))
        if self.markers_clean is not None:
            mc = _float_array("markers_clean", self.markers_clean, 3)
            if mc.shape != mk.shape:
                raise MeasurementError(
                    f"markers_clean must have shape {mk.shape} like markers, got {mc.shape}"
                )
            set_(self, "markers_clean", mc)
        if not (math.isfinite(self.marker_noise) and self.marker_noise >= 0):
            raise MeasurementError(f"marker_noise must be >= 0 m, got {self.marker_noise!r}")
        if not isinstance(self.max_missing, int) or not 0 <= self.max_missing < mk.shape[1]:
            raise MeasurementError(
                f"max_missing must be an integer in 0..{mk.shape[1] - 1}, got {self.max_missing!r}"
            )
        if self.unloaded is not None:
            if not isinstance(self.unloaded, UnloadedReference):
                raise MeasurementError(
                    f"unloaded must be an UnloadedReference, got {type(self.unloaded).__name__}"
                )
            if self.unloaded.p0.shape != mk.shape:
                raise MeasurementError(
                    f"unloaded.p0 must have shape {mk.shape} like markers, got "
                    f"{self.unloaded.p0.shape}"
                )

    def with_unloaded(
        self,
        robot: Robot,
        kinematics: Any = None,
        response: bool = False,
        progress: bool = False,
        workers: int = 1,
    ) -> TrainingData:
        """This dataset with its unloaded reference (computed from ``robot`` if absent).

        Parameters
        ----------
        robot : Robot
            The robot the data come from.
        kinematics : ctcr_est.kinematics.UnloadedKinematics, optional
            A shared cache of unloaded shapes (one solve per distinct q).
        response : bool
            The reference must also hold the linear-response operators (``"response"``).
        progress : bool
            A progress bar over the solves.
        workers : int
            Processes for the solves.
        """
        if self.unloaded is not None and (not response or self.unloaded.response is not None):
            return self
        log.info("%s: solving the unloaded shapes of %d samples", self.name or "data", self.n)
        ref = unloaded_reference(
            robot, self.q, self.n_markers, kinematics=kinematics, response=response,
            progress=progress, workers=workers,
        )  # fmt: skip
        return dataclasses.replace(self, unloaded=ref)

    @classmethod
    def from_dataset(
        cls, ds: Any, name: str = "", missing: Literal["error", "drop", "keep"] = "error"
    ) -> TrainingData:
        """From any object with ``markers``, ``q``, ``f_body`` (and optionally ``f_world``).

        Parameters
        ----------
        ds : object
            E.g. a :class:`ctcr_est.Dataset`: ``markers (n, K, 3)`` m, ``q (n, 2m)``,
            ``f_body (n, n_s, 2)`` and ``f_world (n, n_s, 3)`` N/m.
        name : str
            Label for logs and history.
        missing : {"error", "drop", "keep"}
            What to do with samples holding a missing marker (a NaN row: not exposed, or
            occluded): raise :class:`MeasurementError`, leave those samples out (logged), or keep
            them (for the ``"masked"`` encoding, which takes missing markers as input).
        """
        markers = np.asarray(ds.markers, dtype=float)
        arrays = {
            "markers": markers,
            "q": np.asarray(ds.q, dtype=float),
            "f_body": np.asarray(ds.f_body, dtype=float),
        }
        f_world = getattr(ds, "f_world", None)
        if f_world is not None:
            arrays["f_world"] = np.asarray(f_world, dtype=float)
        if missing not in ("error", "drop", "keep"):
            raise ConfigurationError(f"missing must be 'error', 'drop' or 'keep', got {missing!r}")
        if missing == "error" and markers.ndim == 3 and np.isnan(markers).any():
            row = int(np.argwhere(np.isnan(markers))[0][0])
            raise MeasurementError(
                f"{name or 'dataset'}: sample {row} has missing markers (NaN); pass "
                "missing='drop' to leave such samples out or missing='keep' for the 'masked' "
                "encoding"
            )
        p0 = getattr(ds, "markers_unloaded", None)
        R0 = getattr(ds, "frames_unloaded", None)
        unloaded = None
        if p0 is not None and R0 is not None:
            unloaded = UnloadedReference(np.asarray(p0, float), np.asarray(R0, float))
        clean = getattr(ds, "markers_clean", None)
        extra: dict[str, Any] = {}
        if clean is not None and np.shape(clean) == markers.shape and np.isfinite(clean).all():
            arrays["markers_clean"] = np.asarray(clean, dtype=float)
            sc = (getattr(ds, "meta", None) or {}).get("scenario", {}) or {}
            extra["marker_noise"] = float(sc.get("marker_noise", 0.0) or 0.0)
            extra["max_missing"] = int(sc.get("max_missing", 0) or 0)
        if missing == "drop" and markers.ndim == 3:
            ok = np.isfinite(markers).all(axis=(1, 2))
            if not ok.all():
                log.info("%s: dropping %d samples with missing markers", name, int((~ok).sum()))
                arrays = {k: v[ok] for k, v in arrays.items()}
                unloaded = unloaded.subset(ok) if unloaded is not None else None
        return cls(**arrays, name=name, unloaded=unloaded, **extra)

    @property
    def n(self) -> int:
        """Number of samples."""
        return self.markers.shape[0]

    @property
    def n_markers(self) -> int:
        """``K``."""
        return self.markers.shape[1]

    @property
    def n_tubes(self) -> int:
        """``m``."""
        return self.q.shape[1] // 2

    @property
    def n_s(self) -> int:
        """Profile grid size."""
        return self.f_body.shape[1]

    def target(self, frame: str) -> np.ndarray:
        """Flat target profile, shape (n, n_s * c), N/m."""
        if frame == "body":
            return self.f_body.reshape(self.n, -1)
        if self.f_world is None:
            raise ConfigurationError(
                f"network.target_frame='world' needs f_world, which dataset {self.name!r} lacks"
            )
        return self.f_world.reshape(self.n, -1)


def _float_array(name: str, value: Any, ndim: int, missing_rows: bool = False) -> np.ndarray:
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError) as err:
        raise MeasurementError(
            f"{name} must be a numeric array, got {type(value).__name__}"
        ) from err
    if arr.ndim != ndim:
        raise MeasurementError(f"{name} must be {ndim}-D, got shape {arr.shape}")
    bad = ~np.isfinite(arr)
    if missing_rows:  # missing markers: rows NaN in all coordinates
        bad &= ~np.isnan(arr).all(axis=-1, keepdims=True)
    if bad.any():
        idx = tuple(int(i) for i in np.argwhere(bad)[0])
        raise MeasurementError(f"{name}{list(idx)} is not finite ({arr[idx]!r})")
    return arr


# ---------------------------------------------------------------------------------------- metrics
def _diff(pred: Any, target: Any) -> np.ndarray:
    p = np.asarray(pred, dtype=float)
    t = np.asarray(target, dtype=float)
    if p.shape != t.shape or p.ndim < 2:
        raise MeasurementError(
            f"pred and target must have the same shape (..., n_s, c), got {p.shape} and {t.shape}"
        )
    d = p - t
    if not np.isfinite(d).all():
        raise MeasurementError("pred or target holds non-finite values")
    return d


def profile_error(pred: Any, target: Any) -> float:
    """The paper's "RMSE": mean over samples and grid points of the Euclidean error norm.

    ``E = 1/N sum_k 1/I sum_i ||pred_k(i) - target_k(i)||_2``.

    Parameters
    ----------
    pred, target : array_like, shape (n, n_s, c) or (n_s, c)
        Profiles in N/m.

    Returns
    -------
    float, N/m
    """
    d = _diff(pred, target)
    return float(np.sqrt((d * d).sum(-1)).mean())


def profile_rms(pred: Any, target: Any) -> float:
    """True root-mean-square of the error norm, ``sqrt(mean ||pred - target||^2)`` (N/m).

    Same shapes as :func:`profile_error`.
    """
    d = _diff(pred, target)
    return float(np.sqrt((d * d).sum(-1).mean()))


# -------------------------------------------------------------------------------------- internals
@dataclass
class _Split:
    """One dataset, encoded and split; tensors standardised on the training device."""

    x_tr: np.ndarray
    y_tr: np.ndarray
    x_va: np.ndarray
    y_va: np.ndarray
    name: str
    tx_tr: torch.Tensor | None = None
    ty_tr: torch.Tensor | None = None
    tx_va: torch.Tensor | None = None
    ty_va: torch.Tensor | None = None
    augment: Callable[[np.random.Generator], np.ndarray] | None = None

    def to_tensors(self, norm: Normalization, device: torch.device, dtype: torch.dtype) -> None:
        def t(a: np.ndarray) -> torch.Tensor:
            return torch.from_numpy(np.ascontiguousarray(a)).to(device=device, dtype=dtype)

        self.tx_tr, self.ty_tr = t(norm.x(self.x_tr)), t(norm.y(self.y_tr))
        self.tx_va, self.ty_va = t(norm.x(self.x_va)), t(norm.y(self.y_va))

    def augmented(self, norm: Normalization, rng: np.random.Generator) -> torch.Tensor | None:
        """Standardised training inputs with fresh noise and dropout (None without)."""
        if self.augment is None or self.tx_tr is None:
            return None
        x = np.ascontiguousarray(norm.x(self.augment(rng)))
        return torch.from_numpy(x).to(device=self.tx_tr.device, dtype=self.tx_tr.dtype)


def _as_list(datasets: TrainingData | Sequence[TrainingData]) -> list[TrainingData]:
    items = [datasets] if isinstance(datasets, TrainingData) else list(datasets)
    if not items:
        raise ConfigurationError("datasets must hold at least one TrainingData, got none")
    for k, ds in enumerate(items):
        if not isinstance(ds, TrainingData):
            raise ConfigurationError(
                f"datasets[{k}] must be a TrainingData, got {type(ds).__name__}"
            )
    return items


def _common_shape(datasets: list[TrainingData], robot: Robot) -> tuple[int, int, int]:
    if not isinstance(robot, Robot):
        raise ConfigurationError(f"robot must be a Robot, got {type(robot).__name__}")
    first = datasets[0]
    for k, ds in enumerate(datasets):
        got = (ds.n_markers, ds.n_tubes, ds.n_s)
        want = (first.n_markers, first.n_tubes, first.n_s)
        if got != want:
            raise MeasurementError(
                f"datasets[{k}] has (K, m, n_s) = {got} but datasets[0] has {want}"
            )
    if first.n_tubes != robot.n_tubes:
        raise MeasurementError(
            f"q has m={first.n_tubes} tubes but robot {robot.name!r} has {robot.n_tubes}"
        )
    return first.n_markers, first.n_tubes, first.n_s


def marker_layout_dict(layout: Mapping[str, Any] | int | None, K: int) -> dict[str, Any]:
    """Normalise a marker layout description to a JSON-safe dict holding ``"K"``.

    ``None`` means the DESIGN default, ``{"K": K, "rule": "uniform"}`` (K evenly spaced on
    ``(0, S]``); an int is the marker count with that rule.
    """
    if layout is None or (isinstance(layout, int) and not isinstance(layout, bool)):
        k = K if layout is None else int(layout)
        out: dict[str, Any] = {"K": k, "rule": "uniform"}
    elif isinstance(layout, Mapping):
        try:
            out = json.loads(json.dumps(dict(layout)))
        except (TypeError, ValueError) as err:
            raise ConfigurationError(f"marker_layout must be JSON-serialisable: {err}") from err
        out.setdefault("K", K)
    else:
        raise ConfigurationError(f"marker_layout must be a dict or an int, got {layout!r}")
    if out["K"] != K:
        raise ConfigurationError(f"marker_layout K={out['K']!r} but the data has K={K} markers")
    return out


def _with_references(
    datasets: list[TrainingData], robot: Robot, network: NetworkOptions
) -> list[TrainingData]:
    """Attach the unloaded reference the encoding needs (one cache for all datasets)."""
    if network.encoding not in NEEDS_REFERENCE:
        return datasets
    from ctcr_est.kinematics import UnloadedKinematics

    kin = UnloadedKinematics(robot)
    response = network.encoding == "response"
    return [ds.with_unloaded(robot, kin, response) for ds in datasets]


def _split(
    ds: TrainingData,
    frame: str,
    encoding: str,
    frac: float,
    gen: torch.Generator,
    augment: bool = False,
) -> _Split:
    n = ds.n
    n_va = min(max(1, int(round(frac * n))), n - 1)
    perm = torch.randperm(n, generator=gen).numpy()
    va, tr = perm[:n_va], perm[n_va:]
    if encoding not in ALLOWS_MISSING and np.isnan(ds.markers).any():
        n_bad = int(np.isnan(ds.markers).any(axis=(1, 2)).sum())
        raise MeasurementError(
            f"dataset {ds.name or '(unnamed)'}: {n_bad} samples have missing markers; the "
            f"{encoding!r} encoding needs every marker (drop them: TrainingData.from_dataset("
            "..., missing='drop'), or use the 'masked' encoding, which takes missing markers)"
        )
    x = encode(ds.markers, ds.q, encoding, check=False, reference=ds.unloaded)
    y = ds.target(frame)
    aug = None
    if augment:
        aug = _augmenter(ds, tr, encoding)
    return _Split(x[tr], y[tr], x[va], y[va], ds.name, augment=aug)


def _augmenter(
    ds: TrainingData, rows: np.ndarray, encoding: str
) -> Callable[[np.random.Generator], np.ndarray] | None:
    """Fresh noise (and dropout, for encodings that take missing markers) on the training rows'
    clean markers; None when the data carry no clean markers or nothing to draw."""
    dropout = ds.max_missing if encoding in ALLOWS_MISSING else 0
    if ds.markers_clean is None or (ds.marker_noise <= 0 and dropout == 0):
        log.info("%s: nothing to augment (no clean markers, noise or dropout)", ds.name or "data")
        return None
    clean, q = ds.markers_clean[rows], ds.q[rows]
    ref = ds.unloaded.subset(rows) if ds.unloaded is not None else None
    sigma = ds.marker_noise

    def draw(rng: np.random.Generator) -> np.ndarray:
        mk = clean + rng.normal(0.0, 1.0, size=clean.shape) * sigma
        if dropout:
            n, K = clean.shape[0], clean.shape[1]
            counts = rng.integers(0, dropout + 1, size=n)
            ranks = rng.random((n, K)).argsort(axis=1).argsort(axis=1)
            mk[ranks < counts[:, None]] = np.nan
        return encode(mk, q, encoding, check=False, reference=ref)

    return draw


@contextlib.contextmanager
def _torch_context(opts: TrainingOptions) -> Iterator[torch.device]:
    if opts.device == "auto":
        device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    elif opts.device == "cuda":
        if not torch.cuda.is_available():
            raise ConfigurationError("training.device='cuda' but CUDA is not available")
        device = torch.device("cuda")
    else:
        device = torch.device("cpu")
    threads = torch.get_num_threads()
    deterministic = torch.are_deterministic_algorithms_enabled()
    warn_only = torch.is_deterministic_algorithms_warn_only_enabled()
    try:
        if opts.num_threads is not None:
            torch.set_num_threads(opts.num_threads)
        if device.type == "cpu":
            torch.use_deterministic_algorithms(True)
        yield device
    finally:
        torch.set_num_threads(threads)
        torch.use_deterministic_algorithms(deterministic, warn_only=warn_only)


def _fit(
    module: torch.nn.Module,
    x_tr: torch.Tensor,
    y_tr: torch.Tensor,
    x_va: torch.Tensor,
    y_va: torch.Tensor,
    opts: TrainingOptions,
    gen: torch.Generator,
    desc: str,
    x_tr_fn: Callable[[], torch.Tensor] | None = None,
) -> dict[str, Any]:
    """Adam on ``module``'s parameters with the scikit-learn loss; returns the history.

    ``x_tr_fn``: fresh training inputs every epoch (augmentation); ``x_tr`` for the first."""
    params = [p for p in module.parameters() if p.requires_grad]
    optim = torch.optim.Adam(
        params, lr=opts.learning_rate, betas=(opts.beta1, opts.beta2), eps=opts.eps
    )
    weights = weight_matrices(module)
    n = x_tr.shape[0]
    bs = min(opts.batch_size, n)
    best, best_epoch, bad = math.inf, 0, 0
    best_state = copy.deepcopy(module.state_dict())
    train_curve: list[float] = []
    val_curve: list[float] = []
    stop = "max_epochs"
    bar = tqdm(
        range(opts.max_epochs), desc=desc, disable=not opts.progress, file=sys.stderr, leave=False
    )
    for epoch in bar:
        if x_tr_fn is not None and epoch > 0:
            x_tr = x_tr_fn()
        module.train()
        perm = torch.randperm(n, generator=gen).to(x_tr.device)
        total = torch.zeros((), device=x_tr.device, dtype=x_tr.dtype)
        for start in range(0, n, bs):
            idx = perm[start : start + bs]
            pred = module(x_tr[idx])
            loss = 0.5 * torch.mean((pred - y_tr[idx]) ** 2)
            if opts.alpha > 0:
                l2 = sum((w * w).sum() for w in weights)
                loss = loss + (opts.alpha / (2.0 * idx.shape[0])) * l2
            optim.zero_grad(set_to_none=True)
            loss.backward()
            optim.step()
            total += loss.detach() * idx.shape[0]
        module.eval()
        with torch.no_grad():
            val = float(0.5 * torch.mean((module(x_va) - y_va) ** 2))
        train_loss = float(total) / n
        if not (math.isfinite(val) and math.isfinite(train_loss)):
            raise TrainingDivergedError(
                f"{desc}: loss became non-finite at epoch {epoch + 1} (train {train_loss!r}, "
                f"validation {val!r}); lower training.learning_rate={opts.learning_rate!r}"
            )
        train_curve.append(train_loss)
        val_curve.append(val)
        bad = bad + 1 if val > best - opts.tol else 0
        if val < best:
            best, best_epoch = val, epoch + 1
            best_state = copy.deepcopy(module.state_dict())
        bar.set_postfix(loss=f"{train_loss:.4g}", val=f"{val:.4g}")
        if bad > opts.n_iter_no_change:
            stop = "no_improvement"
            break
    bar.close()
    module.load_state_dict(best_state)
    module.eval()
    return {
        "train_loss": train_curve,
        "val_loss": val_curve,
        "epochs": len(train_curve),
        "best_epoch": best_epoch,
        "stop": stop,
    }


def _outputs_nm(net: DDCA | MLP, x: torch.Tensor, norm: Normalization) -> np.ndarray:
    with torch.no_grad():
        z = net(x)
    if z.ndim == 2:
        z = z[None]
    return norm.y_inverse(z.cpu().numpy().astype(float))  # (n_out, n, P)


def _errors(net: DDCA | MLP, split: _Split, norm: Normalization, n_s: int) -> tuple[float, float]:
    assert split.tx_va is not None  # set by to_tensors (internal invariant)
    pred = _outputs_nm(net, split.tx_va, norm)[-1].reshape(split.y_va.shape[0], n_s, -1)
    target = split.y_va.reshape(pred.shape)
    return profile_error(pred, target), profile_rms(pred, target)


def _residual_stats(
    net: DDCA | MLP, split: _Split, norm: Normalization
) -> tuple[np.ndarray, np.ndarray]:
    assert split.tx_va is not None
    r = _outputs_nm(net, split.tx_va, norm) - split.y_va[None]  # (n_out, n_va, P)
    mean = r.mean(axis=1)
    if r.shape[1] > 1:
        cov = np.stack([np.cov(ri, rowvar=False, ddof=1) for ri in r])
    else:
        cov = np.zeros((r.shape[0], r.shape[2], r.shape[2]))
    return mean, cov


def _grow(
    net: DDCA,
    splits: list[_Split],
    norm: Normalization,
    mode: Mode,
    network: NetworkOptions,
    training: TrainingOptions,
    gen: torch.Generator,
    n_s: int,
    round_: int,
    at_least_one: bool = True,
) -> list[dict[str, Any]]:
    """Train cascades per split; ``at_least_one``: keep each split's first cascade even when it
    does not lower the validation error (the paper's protocol)."""
    history: list[dict[str, Any]] = []
    for i, split in enumerate(splits):
        assert split.tx_tr is not None and split.tx_va is not None
        assert split.ty_tr is not None and split.ty_va is not None
        prev = _errors(net, split, norm, n_s)[0] if net.n_cascades else None
        n_max = 1 if mode == "transfer" else network.max_cascades
        for j in range(n_max):
            cascade = net.new_cascade(gen).to(device=split.tx_tr.device, dtype=split.tx_tr.dtype)
            with torch.no_grad():
                in_tr = net.cascade_inputs(split.tx_tr)
                in_va = net.cascade_inputs(split.tx_va)
            index = net.n_cascades
            desc = f"ddca cascade {index + 1} ({split.name or f'dataset {i}'})"
            fresh = None
            if split.augment is not None:
                rng = np.random.default_rng([training.seed, round_, i, j])

                def fresh(split: _Split = split, rng: np.random.Generator = rng) -> torch.Tensor:
                    xa = split.augmented(norm, rng)
                    assert xa is not None
                    with torch.no_grad():
                        return net.cascade_inputs(xa)

            h = _fit(cascade, in_tr, split.ty_tr, in_va, split.ty_va, training, gen, desc, fresh)
            net.append(cascade)
            err, rms = _errors(net, split, norm, n_s)
            # the paper keeps at least one cascade per dataset (DDCA-transfer exactly one); our
            # cumulative protocol keeps a cascade only when it lowers the validation error
            first = j == 0 and (mode == "transfer" or at_least_one)
            keep = prev is None or err < prev or first
            log.info(
                "%s: validation error %.4g N/m (rms %.4g), previous %s, %s",
                desc,
                err,
                rms,
                "-" if prev is None else f"{prev:.4g}",
                "kept" if keep else "rejected",
            )
            history.append(
                {
                    "kind": "cascade",
                    "cascade": index if keep else None,
                    "round": round_,
                    "dataset": i,
                    "dataset_name": split.name,
                    "kept": keep,
                    "val_error": err,
                    "val_rms": rms,
                    "previous_val_error": prev,
                    **h,
                }
            )
            if not keep:
                net.pop()
                break
            converged = prev is not None and prev - err < network.cascade_tol
            prev = err
            if converged:
                break
    return history


def n_geometry_features(network: NetworkOptions, n_inputs: int, n_tubes: int) -> int:
    """How many leading entries of the encoded input describe the markers (the rest: q)."""
    n_q = 3 * n_tubes - 2 if network.encoding in NEEDS_REFERENCE else 3 * n_tubes
    return n_inputs - n_q


LINEAR_PENALTIES = tuple(10.0**k for k in range(-10, 3))
"""Ridge penalties tried for the linear cascade, relative to the mean feature power."""


def fit_linear_cascade(
    splits: list[_Split], norm: Normalization, n_geo: int, n_s: int
) -> tuple[LinearCascade, dict[str, Any]]:
    """Ridge regression of the standardised profile on the linear cascade's features.

    Fitted on the union of the splits' training parts (float64, one eigendecomposition); the
    penalty ``lambda = t * trace(Phi^T Phi) / F`` with ``t`` in :data:`LINEAR_PENALTIES`
    minimising the profile error (N/m) on the union of the validation parts.

    Returns
    -------
    LinearCascade
        On the CPU, float64 (the caller casts it).
    dict
        History entry: ``kind = "linear"``, the chosen penalty, validation error and RMS.
    """
    assert all(s.tx_tr is not None and s.tx_va is not None for s in splits)
    d = splits[0].tx_tr.shape[1]  # type: ignore[union-attr]
    P = splits[0].ty_tr.shape[1]  # type: ignore[union-attr]
    lin = LinearCascade(d, n_geo, P).double()

    def stack(name: str) -> torch.Tensor:
        return torch.cat([getattr(s, name).detach().cpu().double() for s in splits])

    with torch.no_grad():
        phi_tr, phi_va = lin.features(stack("tx_tr")), lin.features(stack("tx_va"))
    y_tr = stack("ty_tr")
    mean_phi, mean_y = phi_tr.mean(0), y_tr.mean(0)
    A, B = phi_tr - mean_phi, y_tr - mean_y
    gram = A.T @ A
    evals, evecs = torch.linalg.eigh(gram)
    rhs = evecs.T @ (A.T @ B)
    scale = float(torch.trace(gram)) / gram.shape[0]
    target = np.concatenate([s.y_va for s in splits]).reshape(-1, n_s, P // n_s)
    best: tuple[float, float, float, torch.Tensor] | None = None
    for t in LINEAR_PENALTIES:
        lam = t * max(scale, 1e-300)
        W = evecs @ (rhs / (evals.clamp(min=0.0) + lam)[:, None])  # (F, P)
        z = (phi_va - mean_phi) @ W + mean_y
        pred = norm.y_inverse(z.numpy()).reshape(target.shape)
        err = profile_error(pred, target)
        if best is None or err < best[0]:
            best = (err, profile_rms(pred, target), t, W)
    assert best is not None
    err, rms, t, W = best
    with torch.no_grad():
        lin.out.weight.copy_(W.T)
        lin.out.bias.copy_(mean_y - mean_phi @ W)
    log.info("linear cascade: validation error %.4g N/m (rms %.4g), penalty %.0e", err, rms, t)
    entry = {
        "kind": "linear",
        "cascade": 0,
        "round": 0,
        "dataset": None,
        "dataset_name": "all",
        "kept": True,
        "val_error": err,
        "val_rms": rms,
        "penalty": t,
        "n_features": lin.n_features,
    }
    return lin, entry


def _meta_training(training: TrainingOptions, mode: str, datasets: list[TrainingData]) -> dict:
    return {
        "options": training.to_dict(),
        "mode": mode,
        "datasets": [{"name": ds.name, "n": ds.n} for ds in datasets],
    }


# ------------------------------------------------------------------------------------- public API
def train_ddca(
    datasets: TrainingData | Sequence[TrainingData],
    *,
    robot: Robot,
    mode: Mode = "single",
    network: NetworkOptions | None = None,
    training: TrainingOptions | None = None,
    marker_layout: Mapping[str, Any] | int | None = None,
    scenario: Mapping[str, Any] | None = None,
    cumulative: bool = False,
) -> ForceModel:
    """Train a DDCA cascade (see the module docstring for the modes).

    Parameters
    ----------
    datasets : TrainingData or sequence of TrainingData
        One dataset for ``"single"``; for the transfer modes, ordered by peak count (1, 2, ...).
        All share ``K``, ``m`` and ``n_s``.
    robot : Robot
        The robot the data was simulated or recorded on (saved in the checkpoint).
    mode : {"single", "transfer", "transfer_opt"}
    network, training : NetworkOptions, TrainingOptions, optional
        Defaults as in the paper.
    marker_layout : dict or int, optional
        Marker layout description (default ``{"K": K, "rule": "uniform"}``).
    scenario : dict, optional
        Scenario description of the data (JSON-serialisable), saved in the checkpoint.
    cumulative : bool
        Transfer modes only: the cascades of dataset ``k`` are trained (and accepted) on the
        union of datasets ``1..k`` instead of dataset ``k`` alone, so a cascade for more peaks
        does not forget the fewer-peak data (the paper's protocol is ``False``).

    Returns
    -------
    ForceModel
        ``kind="ddca"``, on the CPU; ``predict_all`` returns ``(n_cascades, n, n_s, c)``.
        The input normalisation is fitted on the union of the datasets' training splits.

    Raises
    ------
    ConfigurationError
        Bad options or mode, world target without ``f_world``.
    MeasurementError
        Datasets of different shapes or a robot with another tube count.
    TrainingDivergedError
        The loss became non-finite.
    """
    items = _as_list(datasets)
    if mode not in ("single", "transfer", "transfer_opt"):
        raise ConfigurationError(
            f"mode must be 'single', 'transfer' or 'transfer_opt', got {mode!r}"
        )
    if not isinstance(cumulative, bool):
        raise ConfigurationError(f"cumulative must be True or False, got {cumulative!r}")
    if mode == "single" and len(items) != 1:
        raise ConfigurationError(
            f"mode='single' takes one dataset, got {len(items)}; use 'transfer' or 'transfer_opt'"
        )
    network = network or NetworkOptions()
    training = training or TrainingOptions()
    K, m, n_s = _common_shape(items, robot)
    layout = marker_layout_dict(marker_layout, K)
    _check_scenario(scenario)
    items = _with_references(items, robot, network)
    with _torch_context(training) as device:
        gen = torch.Generator().manual_seed(training.seed)
        splits = [
            _split(ds, network.target_frame, network.encoding, training.validation_fraction, gen,
                   augment=training.augment)
            for ds in items
        ]  # fmt: skip
        norm = Normalization.fit(
            np.concatenate([s.x_tr for s in splits]), np.concatenate([s.y_tr for s in splits])
        )
        dtype = network.torch_dtype
        for s in splits:
            s.to_tensors(norm, device, dtype)
        originals = splits
        if cumulative:
            splits = _cumulative(splits)
            for s in splits:
                s.to_tensors(norm, device, dtype)
        net = DDCA(norm.x_mean.shape[0], splits[0].y_tr.shape[1], network.hidden)
        net.to(device=device, dtype=dtype)
        history: list[dict[str, Any]] = []
        if network.linear_cascade:
            n_geo = n_geometry_features(network, net.n_inputs, m)
            lin, entry = fit_linear_cascade(originals, norm, n_geo, n_s)
            net.append(lin.to(device=device, dtype=dtype))
            history.append(entry)
        history += _grow(
            net, splits, norm, mode, network, training, gen, n_s, 0, at_least_one=not cumulative
        )
        res_mean, res_cov = _residual_stats(net, splits[-1], norm)
    net.cpu()
    return ForceModel(
        kind="ddca",
        net=net,
        norm=norm,
        network=network,
        robot=robot,
        n_markers=K,
        n_tubes=m,
        n_s=n_s,
        marker_layout=layout,
        scenario=scenario,
        history=history,
        residual_mean=res_mean,
        residual_cov=res_cov,
        training={**_meta_training(training, mode, items), "cumulative": bool(cumulative)},
    )


def _cumulative(splits: list[_Split]) -> list[_Split]:
    """Split ``k`` replaced by the union of splits ``0..k`` (train and validation parts)."""
    out = []
    for k in range(len(splits)):
        part = splits[: k + 1]
        out.append(
            _Split(
                np.concatenate([p.x_tr for p in part]),
                np.concatenate([p.y_tr for p in part]),
                np.concatenate([p.x_va for p in part]),
                np.concatenate([p.y_va for p in part]),
                splits[k].name if k == 0 else f"{splits[0].name} .. {splits[k].name}",
            )
        )
    return out


def extend_ddca(
    model: ForceModel,
    datasets: TrainingData | Sequence[TrainingData],
    *,
    mode: Literal["transfer", "transfer_opt"] = "transfer",
    training: TrainingOptions | None = None,
) -> ForceModel:
    """Add cascades to a trained DDCA, keeping its cascades and normalisation frozen.

    Parameters
    ----------
    model : ForceModel
        A ``kind="ddca"`` model; it is not changed (the result holds a copy of its network).
    datasets : TrainingData or sequence of TrainingData
        New data with the model's ``K``, ``m`` and ``n_s``.
    mode : {"transfer", "transfer_opt"}
        One cascade per dataset, or cascades until converged per dataset.
    training : TrainingOptions, optional

    Returns
    -------
    ForceModel
        The extended model; history and residual statistics (on the last new dataset's
        validation split) updated.
    """
    if not isinstance(model, ForceModel) or model.kind != "ddca":
        raise ConfigurationError(f"extend_ddca needs a DDCA ForceModel, got {model!r}")
    if mode not in ("transfer", "transfer_opt"):
        raise ConfigurationError(f"mode must be 'transfer' or 'transfer_opt', got {mode!r}")
    items = _as_list(datasets)
    training = training or TrainingOptions()
    K, m, n_s = _common_shape(items, model.robot)
    if (K, m, n_s) != (model.n_markers, model.n_tubes, model.n_s):
        raise MeasurementError(
            f"data has (K, m, n_s) = {(K, m, n_s)} but the model was trained on "
            f"{(model.n_markers, model.n_tubes, model.n_s)}"
        )
    network = model.network
    norm = model.norm
    round_ = 1 + max((int(h.get("round", 0)) for h in model.history), default=-1)
    items = _with_references(items, model.robot, network)
    with _torch_context(training) as device:
        gen = torch.Generator().manual_seed(training.seed)
        splits = [
            _split(ds, network.target_frame, network.encoding, training.validation_fraction, gen)
            for ds in items
        ]
        for s in splits:
            s.to_tensors(norm, device, network.torch_dtype)
        net = copy.deepcopy(model.net).to(device)
        assert isinstance(net, DDCA)
        history = _grow(net, splits, norm, mode, network, training, gen, n_s, round_)
        res_mean, res_cov = _residual_stats(net, splits[-1], norm)
    net.cpu()
    meta = dict(model.training)
    meta["extensions"] = [*meta.get("extensions", []), _meta_training(training, mode, items)]
    return ForceModel(
        kind="ddca",
        net=net,
        norm=norm,
        network=network,
        robot=model.robot,
        n_markers=K,
        n_tubes=m,
        n_s=n_s,
        marker_layout=model.marker_layout,
        scenario=model.scenario,
        history=[*model.history, *history],
        residual_mean=res_mean,
        residual_cov=res_cov,
        training=meta,
    )


def train_mlp(
    datasets: TrainingData | Sequence[TrainingData],
    *,
    robot: Robot,
    depth: int,
    network: NetworkOptions | None = None,
    training: TrainingOptions | None = None,
    marker_layout: Mapping[str, Any] | int | None = None,
    scenario: Mapping[str, Any] | None = None,
) -> ForceModel:
    """Train the MLP baseline on the union of ``datasets``.

    Parameters
    ----------
    datasets : TrainingData or sequence of TrainingData
        Their union is the training set (each is split separately, so the validation split holds
        every dataset in proportion).
    robot : Robot
    depth : int
        Hidden layers of ``network.hidden`` units; the paper uses the DDCA's cascade count
        (``ddca_model.n_cascades``).
    network, training, marker_layout, scenario
        As in :func:`train_ddca` (``network.cascade_tol`` and ``max_cascades`` are unused).

    Returns
    -------
    ForceModel
        ``kind="mlp"``; ``predict_all`` returns ``(1, n, n_s, c)``. Residual statistics are on
        the last dataset's validation split.
    """
    items = _as_list(datasets)
    if isinstance(depth, bool) or not isinstance(depth, int) or depth < 1:
        raise ConfigurationError(f"depth must be an int >= 1, got {depth!r}")
    network = network or NetworkOptions()
    training = training or TrainingOptions()
    K, m, n_s = _common_shape(items, robot)
    layout = marker_layout_dict(marker_layout, K)
    _check_scenario(scenario)
    items = _with_references(items, robot, network)
    with _torch_context(training) as device:
        gen = torch.Generator().manual_seed(training.seed)
        splits = [
            _split(ds, network.target_frame, network.encoding, training.validation_fraction, gen)
            for ds in items
        ]
        union = _Split(
            np.concatenate([s.x_tr for s in splits]),
            np.concatenate([s.y_tr for s in splits]),
            np.concatenate([s.x_va for s in splits]),
            np.concatenate([s.y_va for s in splits]),
            "union",
        )
        norm = Normalization.fit(union.x_tr, union.y_tr)
        dtype = network.torch_dtype
        union.to_tensors(norm, device, dtype)
        splits[-1].to_tensors(norm, device, dtype)
        net = MLP(norm.x_mean.shape[0], union.y_tr.shape[1], depth, network.hidden)
        net.reset_parameters(gen)
        net.to(device=device, dtype=dtype)
        assert union.tx_tr is not None and union.ty_tr is not None
        assert union.tx_va is not None and union.ty_va is not None
        desc = f"mlp depth {depth}"
        h = _fit(net, union.tx_tr, union.ty_tr, union.tx_va, union.ty_va, training, gen, desc)
        err, rms = _errors(net, union, norm, n_s)
        log.info("%s: validation error %.4g N/m (rms %.4g)", desc, err, rms)
        res_mean, res_cov = _residual_stats(net, splits[-1], norm)
    net.cpu()
    history = [
        {
            "kind": "mlp",
            "round": 0,
            "dataset": None,
            "dataset_name": "union",
            "kept": True,
            "val_error": err,
            "val_rms": rms,
            **h,
        }
    ]
    return ForceModel(
        kind="mlp",
        net=net,
        norm=norm,
        network=network,
        robot=robot,
        n_markers=K,
        n_tubes=m,
        n_s=n_s,
        marker_layout=layout,
        scenario=scenario,
        history=history,
        residual_mean=res_mean,
        residual_cov=res_cov,
        training=_meta_training(training, "union", items),
    )


def _check_scenario(scenario: Mapping[str, Any] | None) -> None:
    if scenario is None:
        return
    if not isinstance(scenario, Mapping):
        raise ConfigurationError(f"scenario must be a dict, got {type(scenario).__name__}")
    try:
        json.dumps(dict(scenario))
    except (TypeError, ValueError) as err:
        raise ConfigurationError(f"scenario must be JSON-serialisable: {err}") from err
