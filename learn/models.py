"""The networks: the DDCA cascade of shallow learners and the MLP baseline, and the trained bundle.

Layers of abstraction, bottom up:

* :class:`Cascade`, :class:`DDCA`, :class:`MLP` are plain ``torch.nn.Module`` objects working on
  *standardised* flat tensors: input ``x (batch, d)`` (the encoded input minus its training mean,
  divided by its training standard deviation) and output ``z (batch, P)`` with ``P = n_s * c``
  (``n_s = 50`` grid points, ``c = 2`` body or ``3`` world components), where the profile in N/m
  is ``f = z * y_scale + y_mean`` (per-entry training mean, one global scale: the training RMS
  of the centred targets, so every entry keeps its weight in the N/m error metric).
* :class:`ForceModel` bundles a trained network with its encoding, normalisation, robot, marker
  layout, scenario, training history and validation residual statistics; it maps markers and
  configurations to profiles in N/m and is what :mod:`learn.checkpoint` saves.
* :class:`Predictor` is the low-overhead single-sample path: the frozen weights exported to
  numpy matrix products, input checks included.

DDCA (the seed paper's Sec. II-D): cascade ``n`` (``n = 1..N``) is one hidden layer of ReLU units
fed with ``(x, z_1, ..., z_{n-1})``, the standardised input and the standardised predictions of
the earlier cascades; every cascade is trained to the target profile and frozen afterwards, and
:meth:`DDCA.forward` returns every cascade's prediction, shape ``(N, batch, P)``. Optionally
(``NetworkOptions(linear_cascade=True)``) the first cascade is a :class:`LinearCascade`, a
closed-form ridge regression on the input and its marker x configuration products.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal, TypeVar

import numpy as np
import torch
from torch import nn

from ctcr_est.configuration import Configuration
from ctcr_est.errors import ConfigurationError, MeasurementError
from ctcr_est.robot import Robot

from .features import (
    ALLOWS_MISSING,
    DEFLECTION_SCALE,
    ENCODINGS,
    NEEDS_REFERENCE,
    UnloadedReference,
    check_inputs,
    encode,
    invariant_features,
    unloaded_reference,
)

__all__ = [
    "DDCA",
    "MLP",
    "Cascade",
    "LinearCascade",
    "ForceModel",
    "Normalization",
    "NetworkOptions",
    "Predictor",
    "glorot_init_",
]

T = TypeVar("T")


# ---------------------------------------------------------------------------------------- options
def options_from_dict(cls: type[T], data: Mapping[str, Any], origin: str) -> T:
    """Build the frozen option dataclass ``cls`` from a dict (e.g. a TOML table).

    Unknown keys raise :class:`ConfigurationError` naming the key and ``origin``; so do values
    the class rejects. Lists are turned into tuples.
    """
    if not isinstance(data, Mapping):
        raise ConfigurationError(f"{origin}: expected a table, got {type(data).__name__}")
    names = [f.name for f in dataclasses.fields(cls)]  # type: ignore[arg-type]
    unknown = sorted(set(data) - set(names))
    if unknown:
        raise ConfigurationError(f"{origin}: unknown option(s) {unknown}; known: {names}")
    values = {k: tuple(v) if isinstance(v, list) else v for k, v in data.items()}
    try:
        return cls(**values)
    except ConfigurationError as err:
        raise ConfigurationError(f"{origin}: {err}") from err


def check_option_types(obj: Any, prefix: str) -> None:
    """Reject option values whose type does not match the dataclass annotation (bool is no int)."""
    hints = typing.get_type_hints(type(obj))
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if not _type_ok(value, hints[f.name]):
            raise ConfigurationError(
                f"{prefix}.{f.name} must be {_type_name(hints[f.name])}, got {value!r}"
            )


def _type_ok(value: Any, hint: Any) -> bool:
    origin = typing.get_origin(hint)
    if origin is Literal:
        return value in typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        return any(_type_ok(value, h) for h in typing.get_args(hint))
    if hint is type(None):
        return value is None
    if hint is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if hint is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if origin is tuple:
        return isinstance(value, tuple)
    return isinstance(value, hint)


def _type_name(hint: Any) -> str:
    if typing.get_origin(hint) is Literal:
        return "one of " + ", ".join(repr(a) for a in typing.get_args(hint))
    return str(hint).replace("typing.", "")


@dataclass(frozen=True)
class NetworkOptions:
    """Architecture of the learned model (the ``[network]`` table of a training TOML).

    Parameters
    ----------
    hidden : int
        Units of each hidden layer: of every DDCA cascade, and of every MLP layer (480, the
        paper's grid-search optimum).
    encoding : {"raw", "invariant", "deflection", "response"}
        Input encoding, see :mod:`learn.features`.
    target_frame : {"body", "world"}
        Train on the body-frame profile ``f_body (50, 2)`` or the world vectors
        ``f_world (50, 3)`` (N/m).
    cascade_tol : float
        A new cascade is kept only while it lowers the validation profile error by at least
        this much (N/m; 0.01 as the paper's convergence criterion).
    max_cascades : int
        The most cascades trained per dataset in ``"single"`` and ``"transfer_opt"`` modes.
    dtype : {"float32", "float64"}
        Parameter dtype.
    linear_cascade : bool
        DDCA only: start with a closed-form :class:`LinearCascade` (ridge regression on the
        standardised input and its marker x configuration products, on every training dataset,
        its penalty chosen on the validation splits); the shallow ReLU cascades then learn what
        is not linear. The load-to-deflection map of a CTCR is nearly linear for moderate loads,
        which a ReLU network learns only slowly from a few hundred samples.
    """

    hidden: int = 480
    encoding: Literal["raw", "invariant", "deflection", "response", "masked"] = "raw"
    target_frame: Literal["body", "world"] = "body"
    cascade_tol: float = 0.01
    max_cascades: int = 8
    dtype: Literal["float32", "float64"] = "float32"
    linear_cascade: bool = False

    def __post_init__(self) -> None:
        check_option_types(self, "network")
        if self.hidden < 1:
            raise ConfigurationError(f"network.hidden must be >= 1, got {self.hidden!r}")
        if self.encoding not in ENCODINGS:
            raise ConfigurationError(f"network.encoding must be one of {ENCODINGS}")
        if not (math.isfinite(self.cascade_tol) and self.cascade_tol >= 0):
            raise ConfigurationError(
                f"network.cascade_tol must be >= 0 N/m, got {self.cascade_tol!r}"
            )
        if self.max_cascades < 1:
            raise ConfigurationError(
                f"network.max_cascades must be >= 1, got {self.max_cascades!r}"
            )

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], origin: str = "network") -> NetworkOptions:
        """From a dict/TOML table; unknown keys raise :class:`ConfigurationError`."""
        return options_from_dict(cls, data, origin)

    def to_dict(self) -> dict[str, Any]:
        """Plain dict (JSON/TOML-serialisable)."""
        return dataclasses.asdict(self)

    @property
    def torch_dtype(self) -> torch.dtype:
        """The parameter dtype as a torch dtype."""
        return torch.float32 if self.dtype == "float32" else torch.float64


# ---------------------------------------------------------------------------------------- modules
def glorot_init_(layer: nn.Linear, generator: torch.Generator) -> None:
    """scikit-learn's initialisation for ReLU layers: W and b ~ U(-r, r), r = sqrt(6/(in+out))."""
    bound = math.sqrt(6.0 / (layer.in_features + layer.out_features))
    with torch.no_grad():
        for p in (layer.weight, layer.bias):
            draw = torch.rand(p.shape, generator=generator, dtype=torch.float64)
            p.copy_(((2.0 * draw - 1.0) * bound).to(p.dtype))


class Cascade(nn.Module):
    """One shallow learner: ``z = W2 relu(W1 x + b1) + b2``.

    Parameters
    ----------
    n_inputs, n_hidden, n_outputs : int
        Widths; cascade ``n`` of a DDCA has ``n_inputs = d + (n - 1) P``.
    """

    def __init__(self, n_inputs: int, n_hidden: int, n_outputs: int) -> None:
        super().__init__()
        self.hidden = nn.Linear(n_inputs, n_hidden)
        self.out = nn.Linear(n_hidden, n_outputs)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``x (batch, n_inputs) -> (batch, n_outputs)``."""
        return self.out(torch.relu(self.hidden(x)))

    def reset_parameters(self, generator: torch.Generator) -> None:
        """Seeded scikit-learn-style initialisation (see :func:`glorot_init_`)."""
        glorot_init_(self.hidden, generator)
        glorot_init_(self.out, generator)


class LinearCascade(nn.Module):
    """A closed-form first learner: ``z = W [x, vec(x_geo x_q^T)] + b``.

    The standardised input ``x (batch, d)`` splits into its geometry part ``x_geo`` (the first
    ``n_geo`` entries: the marker features) and its configuration part ``x_q`` (the rest). The
    features are ``x`` and every product ``x_geo[i] * x_q[j]``, so the learner is linear in the
    markers with a map that varies linearly with the configuration encoding. Fitted by ridge
    regression (:func:`learn.train.fit_linear_cascade`), never by gradient steps.

    Parameters
    ----------
    n_inputs : int
        ``d``.
    n_geo : int
        Geometry entries of the input, ``0 <= n_geo <= d``.
    n_outputs : int
        ``P``.
    """

    def __init__(self, n_inputs: int, n_geo: int, n_outputs: int) -> None:
        super().__init__()
        if not 0 <= n_geo <= n_inputs:
            raise ConfigurationError(f"n_geo must be in [0, {n_inputs}], got {n_geo}")
        self.n_inputs = int(n_inputs)
        self.n_geo = int(n_geo)
        self.n_features = self.n_inputs + self.n_geo * (self.n_inputs - self.n_geo)
        self.out = nn.Linear(self.n_features, n_outputs)

    def features(self, x: torch.Tensor) -> torch.Tensor:
        """``x (batch, d) -> (batch, n_features)``."""
        g, q = x[:, : self.n_geo], x[:, self.n_geo :]
        return torch.cat([x, (g[:, :, None] * q[:, None, :]).reshape(x.shape[0], -1)], dim=-1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``x (batch, d) -> (batch, P)``."""
        return self.out(self.features(x))


def _input_width(cascade: nn.Module) -> int:
    if isinstance(cascade, LinearCascade):
        return cascade.n_inputs
    assert isinstance(cascade, Cascade)  # internal invariant: only learners are appended
    return cascade.hidden.in_features


class DDCA(nn.Module):
    """Deep direct cascade architecture: a growing list of frozen shallow learners.

    Parameters
    ----------
    n_inputs : int
        Width ``d`` of the standardised encoded input.
    n_outputs : int
        Width ``P`` of the standardised flat profile (100 for 50 x 2).
    hidden : int
        Hidden units of each cascade.
    """

    def __init__(self, n_inputs: int, n_outputs: int, hidden: int = 480) -> None:
        super().__init__()
        self.n_inputs = int(n_inputs)
        self.n_outputs = int(n_outputs)
        self.hidden_units = int(hidden)
        self.cascades = nn.ModuleList()

    @property
    def n_cascades(self) -> int:
        """Number of cascades ``N``."""
        return len(self.cascades)

    def cascade_input_width(self, index: int) -> int:
        """Input width of cascade ``index`` (0-based): ``d + index * P``."""
        return self.n_inputs + index * self.n_outputs

    def new_cascade(self, generator: torch.Generator) -> Cascade:
        """A freshly initialised cascade that would come next (not yet appended)."""
        p = next(self.parameters(), None)
        c = Cascade(self.cascade_input_width(self.n_cascades), self.hidden_units, self.n_outputs)
        c.reset_parameters(generator)
        if p is not None:
            c = c.to(device=p.device, dtype=p.dtype)
        return c

    def append(self, cascade: Cascade | LinearCascade) -> None:
        """Append a trained cascade and freeze it (``requires_grad = False``).

        A :class:`LinearCascade` may only come first.
        """
        expected = self.cascade_input_width(self.n_cascades)
        if isinstance(cascade, LinearCascade) and self.n_cascades:
            raise ConfigurationError("a linear cascade can only be the first cascade")
        width = _input_width(cascade)
        if width != expected or cascade.out.out_features != self.n_outputs:
            raise ConfigurationError(
                f"cascade {self.n_cascades} must map {expected} -> {self.n_outputs}, got "
                f"{width} -> {cascade.out.out_features}"
            )
        for p in cascade.parameters():
            p.requires_grad_(False)
        self.cascades.append(cascade)

    def pop(self) -> nn.Module:
        """Remove and return the last cascade."""
        c = self.cascades[-1]
        del self.cascades[-1]
        return c

    @property
    def linear(self) -> LinearCascade | None:
        """The closed-form first cascade, if the DDCA has one."""
        first = self.cascades[0] if self.cascades else None
        return first if isinstance(first, LinearCascade) else None

    def cascade_inputs(self, x: torch.Tensor, n: int | None = None) -> torch.Tensor:
        """The input of cascade ``n`` (default: the next one): ``(x, z_1, ..., z_n)`` concatenated."""
        n = self.n_cascades if n is None else n
        feats = [x]
        for c in self.cascades[:n]:
            feats.append(c(torch.cat(feats, dim=-1)))
        return torch.cat(feats, dim=-1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """All cascade predictions: ``x (batch, d) -> (N, batch, P)`` (standardised)."""
        if not self.cascades:
            raise ConfigurationError("the DDCA has no cascade yet")
        feats = [x]
        outs = []
        for c in self.cascades:
            z = c(torch.cat(feats, dim=-1) if len(feats) > 1 else x)
            feats.append(z)
            outs.append(z)
        return torch.stack(outs)


class MLP(nn.Module):
    """The baseline: ``depth`` fully connected ReLU layers of ``hidden`` units, linear output.

    Parameters
    ----------
    n_inputs, n_outputs : int
        Widths ``d`` and ``P``.
    depth : int
        Number of hidden layers (the paper uses the DDCA's number of cascades).
    hidden : int
        Units per hidden layer.
    """

    def __init__(self, n_inputs: int, n_outputs: int, depth: int, hidden: int = 480) -> None:
        super().__init__()
        if depth < 1:
            raise ConfigurationError(f"mlp depth must be >= 1, got {depth!r}")
        self.n_inputs = int(n_inputs)
        self.n_outputs = int(n_outputs)
        self.hidden_units = int(hidden)
        widths = [n_inputs] + [hidden] * depth
        self.layers = nn.ModuleList(nn.Linear(a, b) for a, b in zip(widths[:-1], widths[1:]))
        self.out = nn.Linear(hidden, n_outputs)

    @property
    def depth(self) -> int:
        """Number of hidden layers."""
        return len(self.layers)

    def reset_parameters(self, generator: torch.Generator) -> None:
        """Seeded scikit-learn-style initialisation (see :func:`glorot_init_`)."""
        for layer in [*self.layers, self.out]:
            glorot_init_(layer, generator)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``x (batch, d) -> (batch, P)`` (standardised)."""
        for layer in self.layers:
            x = torch.relu(layer(x))
        return self.out(x)


def weight_matrices(module: nn.Module) -> list[torch.Tensor]:
    """The weight matrices (not biases) of every ``nn.Linear`` in ``module``: the L2 penalty's."""
    return [m.weight for m in module.modules() if isinstance(m, nn.Linear)]


# ---------------------------------------------------------------------------------- normalisation
@dataclass(frozen=True, eq=False)
class Normalization:
    """Training statistics of inputs and targets.

    Attributes
    ----------
    x_mean, x_std : np.ndarray, shape (d,)
        Mean and standard deviation of the encoded input (constant features get std 1).
    y_mean : np.ndarray, shape (P,)
        Mean of the flat target profile (N/m).
    y_scale : float
        Root-mean-square of the centred target (N/m), one value for all entries.
    """

    x_mean: np.ndarray
    x_std: np.ndarray
    y_mean: np.ndarray
    y_scale: float

    @classmethod
    def fit(cls, x: np.ndarray, y: np.ndarray) -> Normalization:
        """Statistics of ``x (n, d)`` and ``y (n, P)``."""
        x_mean = x.mean(axis=0)
        x_std = x.std(axis=0)
        tiny = 1e-9 * np.maximum(1.0, np.abs(x_mean))
        x_std = np.where(x_std > tiny, x_std, 1.0)
        y_mean = y.mean(axis=0)
        y_scale = float(np.sqrt(np.mean((y - y_mean) ** 2)))
        if not y_scale > 1e-12:
            y_scale = 1.0
        return cls(x_mean, x_std, y_mean, y_scale)

    def x(self, x: np.ndarray) -> np.ndarray:
        """Standardise inputs ``(n, d)``; subnormal-sized entries (< 1e-30) are set to 0."""
        z = (x - self.x_mean) / self.x_std
        z[np.abs(z) < 1e-30] = 0.0  # float32 subnormals slow the matrix products down
        return z

    def y(self, y: np.ndarray) -> np.ndarray:
        """Standardise targets ``(n, P)`` (N/m -> dimensionless)."""
        return (y - self.y_mean) / self.y_scale

    def y_inverse(self, z: np.ndarray) -> np.ndarray:
        """Standardised outputs ``(..., P)`` back to N/m."""
        return z * self.y_scale + self.y_mean


# ---------------------------------------------------------------------------------------- bundle
class ForceModel:
    """A trained DDCA or MLP with everything needed to use it and to check what it was made for.

    Built by :func:`learn.train.train_ddca`, :func:`learn.train.train_mlp` and
    :func:`learn.checkpoint.load_checkpoint`; not meant to be assembled by hand.

    Attributes
    ----------
    kind : {"ddca", "mlp"}
    net : DDCA or MLP
        The torch module (standardised in and out).
    norm : Normalization
    network : NetworkOptions
    robot : Robot
        The robot the training data came from.
    n_markers, n_tubes, n_s : int
        ``K``, ``m`` and the profile grid size (50).
    marker_layout : dict
        Marker layout description (at least ``{"K": K}``).
    scenario : dict
        Scenario description of the training data (free form, JSON-serialisable).
    history : list of dict
        One entry per trained network/cascade (also rejected ones): ``dataset``, ``kept``,
        ``val_error`` (N/m), ``val_rms`` (N/m), ``train_loss`` and ``val_loss`` per epoch.
    residual_mean : np.ndarray, shape (n_outputs, P)
        Mean validation residual ``prediction - target`` (N/m) of every output (every cascade of
        a DDCA, one row for an MLP), flat in the row-major order of ``(n_s, c)``:
        ``[f_1(s_0), f_2(s_0), f_1(s_1), ...]``.
    residual_cov : np.ndarray, shape (n_outputs, P, P)
        Covariance of that residual ((N/m)^2, ``ddof = 1``); the second moment is
        ``residual_cov + outer(residual_mean, residual_mean)``. Computed on the validation split
        of the last training dataset.
    training : dict
        The training options used (plain dict).
    """

    def __init__(
        self,
        *,
        kind: Literal["ddca", "mlp"],
        net: DDCA | MLP,
        norm: Normalization,
        network: NetworkOptions,
        robot: Robot,
        n_markers: int,
        n_tubes: int,
        n_s: int,
        marker_layout: Mapping[str, Any],
        scenario: Mapping[str, Any] | None = None,
        history: Sequence[Mapping[str, Any]] = (),
        residual_mean: np.ndarray | None = None,
        residual_cov: np.ndarray | None = None,
        training: Mapping[str, Any] | None = None,
    ) -> None:
        if kind not in ("ddca", "mlp"):
            raise ConfigurationError(f"kind must be 'ddca' or 'mlp', got {kind!r}")
        self.kind = kind
        self.net = net
        self.norm = norm
        self.network = network
        self.robot = robot
        self.n_markers = int(n_markers)
        self.n_tubes = int(n_tubes)
        self.n_s = int(n_s)
        self.marker_layout = dict(marker_layout)
        self.scenario = dict(scenario or {})
        self.history = [dict(h) for h in history]
        n_out, P = self.n_outputs, self.n_profile
        self.residual_mean = (
            np.zeros((n_out, P)) if residual_mean is None else np.asarray(residual_mean, float)
        )
        self.residual_cov = (
            np.zeros((n_out, P, P)) if residual_cov is None else np.asarray(residual_cov, float)
        )
        self.training = dict(training or {})
        self.uncertainty: Any = None  # learn.uncertainty.UncertaintyHead, when fitted
        self.uncertainty_info: dict[str, Any] = {}
        self.domain: dict[str, Any] = {}  # the training domain (learn.domain), when recorded
        # ctcr_est.kinematics_table.KinematicsTable: the unloaded markers at learned speed for
        # the estimator's per-frame path (training and batch evaluation solve exactly)
        self.kinematics_table: Any = None
        self.net.eval()

    # ------------------------------------------------------------------ shapes
    @property
    def n_components(self) -> int:
        """Profile components: 2 (body frame) or 3 (world frame)."""
        return 2 if self.network.target_frame == "body" else 3

    @property
    def n_profile(self) -> int:
        """Flat profile width ``P = n_s * n_components``."""
        return self.n_s * self.n_components

    @property
    def n_cascades(self) -> int:
        """Cascades of a DDCA; the number of hidden layers of an MLP."""
        return self.net.n_cascades if isinstance(self.net, DDCA) else self.net.depth

    @property
    def n_outputs(self) -> int:
        """Profiles returned by :meth:`predict_all`: ``n_cascades`` for a DDCA, 1 for an MLP."""
        return self.net.n_cascades if isinstance(self.net, DDCA) else 1

    @property
    def device(self) -> torch.device:
        """Where the network's parameters live."""
        p = next(self.net.parameters(), None)
        return p.device if p is not None else torch.device("cpu")

    def to(self, device: str | torch.device) -> ForceModel:
        """Move the network to ``device`` (in place); returns ``self``."""
        self.net.to(device)
        return self

    # ------------------------------------------------------------------ inference
    @property
    def kinematics(self) -> Any:
        """The unloaded-shape cache of the ``"deflection"``/``"response"`` encodings (made on
        first use)."""
        kin = getattr(self, "_kinematics", None)
        if kin is None:
            from ctcr_est.kinematics import UnloadedKinematics

            kin = self._kinematics = UnloadedKinematics(self.robot)
        return kin

    def reference(self, q: Any, s_markers: Any = None) -> UnloadedReference:
        """The unloaded markers and frames at configurations ``q (n, 2m)`` (cached per q).

        ``s_markers (n, K)`` (m) default to the training layout, K evenly spaced on (0, S].
        """
        return unloaded_reference(
            self.robot, q, self.n_markers, s_markers=s_markers, kinematics=self.kinematics,
            response=self.network.encoding == "response",
        )  # fmt: skip

    def encode(
        self, markers: Any, q: Any, reference: UnloadedReference | None = None
    ) -> np.ndarray:
        """Checked, encoded and standardised inputs, shape (n, d), float64.

        ``reference`` (the unloaded markers and frames, ``"deflection"`` and ``"response"``
        encodings only) is computed from the robot and ``q`` when not given.
        """
        markers, q = _coerce(
            markers, q, self.n_markers, self.n_tubes, self.network.encoding in ALLOWS_MISSING
        )
        if self.network.encoding in NEEDS_REFERENCE and reference is None:
            reference = self.reference(q)
        with np.errstate(over="ignore", invalid="ignore"):  # overflow is reported just below
            x = self.norm.x(
                encode(markers, q, self.network.encoding, check=False, reference=reference)
            )
        _check_features(x, float(torch.finfo(self.network.torch_dtype).max))
        return x

    def predict_all(
        self,
        markers: Any,
        q: Any,
        batch_size: int = 65536,
        reference: UnloadedReference | None = None,
    ) -> np.ndarray:
        """Every output's profile.

        Parameters
        ----------
        markers : array_like, shape (K, 3) or (n, K, 3)
            Marker positions in the base frame (m), finite.
        q : array_like or Configuration, shape (2m,) or (n, 2m)
            Configurations, alpha (rad) then beta (m).
        batch_size : int
            Samples per forward pass.
        reference : UnloadedReference, optional
            Unloaded markers and frames (``"deflection"``/``"response"``); computed when not
            given.

        Returns
        -------
        np.ndarray, shape (n_outputs, n, n_s, c)
            N/m; ``n_outputs`` is the number of cascades (1 for an MLP). A single sample keeps
            ``n = 1``.
        """
        x = self.encode(markers, q, reference)
        dev, dtype = self.device, self.network.torch_dtype
        outs = []
        with torch.inference_mode():
            for start in range(0, x.shape[0], batch_size):
                xb = torch.from_numpy(x[start : start + batch_size]).to(dev, dtype)
                z = self.net(xb)
                if z.ndim == 2:
                    z = z[None]
                outs.append(z.cpu().numpy().astype(float))
        z = np.concatenate(outs, axis=1)
        f = self.norm.y_inverse(z)
        return f.reshape(f.shape[0], f.shape[1], self.n_s, self.n_components)

    def predict(
        self,
        markers: Any,
        q: Any,
        cascade: int = -1,
        reference: UnloadedReference | None = None,
    ) -> np.ndarray:
        """Profile of one output (default the last cascade).

        Returns
        -------
        np.ndarray, shape (n, n_s, c) for batched input, (n_s, c) for ``markers (K, 3)``; N/m.
        """
        out = self.predict_all(markers, q, reference=reference)[cascade]
        return out[0] if np.ndim(markers) == 2 else out

    def predict_std(
        self, markers: Any, q: Any, reference: UnloadedReference | None = None
    ) -> np.ndarray:
        """One-sigma band of the deepest output from the uncertainty head (N/m).

        Returns
        -------
        np.ndarray, shape (n, n_s, c) for batched input, (n_s, c) for ``markers (K, 3)``.

        Raises
        ------
        ConfigurationError
            The model has no uncertainty head (``learn.fit_uncertainty``).
        """
        if self.uncertainty is None:
            raise ConfigurationError(
                "this model has no uncertainty head; fit one with learn.fit_uncertainty"
            )
        from .uncertainty import head_inputs

        head = self.uncertainty
        x = head_inputs(self, self.encode(markers, q, reference))
        with torch.inference_mode():
            xt = torch.from_numpy(x).to(self.device, self.network.torch_dtype)
            sig = head.sigma(xt).cpu().numpy().astype(float)
        out = sig.reshape(sig.shape[0], self.n_s, self.n_components)
        return out[0] if np.ndim(markers) == 2 else out

    def predictor(self) -> Predictor:
        """The fast single-sample numpy path over the current (frozen) weights."""
        return Predictor(self)

    def __repr__(self) -> str:
        return (
            f"ForceModel(kind={self.kind!r}, n_cascades={self.n_cascades}, "
            f"hidden={self.network.hidden}, encoding={self.network.encoding!r}, "
            f"target_frame={self.network.target_frame!r}, K={self.n_markers}, "
            f"robot={self.robot.name!r})"
        )


def _coerce(
    markers: Any, q: Any, K: int, m: int, allow_missing: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    if isinstance(q, Configuration):
        q = q.as_vector()
    mk, qq = check_inputs(markers, q, n_markers=K, n_tubes=m, allow_missing=allow_missing)
    if isinstance(mk, torch.Tensor):
        mk = mk.detach().cpu().numpy().astype(float)
    if isinstance(qq, torch.Tensor):
        qq = qq.detach().cpu().numpy().astype(float)
    return mk, qq


def _check_features(x: np.ndarray, limit: float = np.inf) -> None:
    """Raise when encoded inputs overflow (markers absurdly far from the robot, e.g. 1e300);
    ``limit``: the largest magnitude the network's dtype holds."""
    ok = np.isfinite(x) & (np.abs(x) < limit)
    if not ok.all():
        row = int(np.argwhere(~np.atleast_2d(ok))[0][0])
        raise MeasurementError(
            f"markers of sample {row} give non-finite network inputs: they lie absurdly far "
            "from the robot (check units: metres, and the registration to the base frame)"
        )


# ------------------------------------------------------------------------------------ fast path
class Predictor:
    """Single-sample inference as plain numpy matrix products over the frozen weights.

    Input checks are included (shape ``(K, 3)``, finite). Weights are copied at construction:
    retraining the model afterwards does not change an existing predictor. Thread-safe (no
    shared buffers); numpy's BLAS threads are not touched, set ``OMP_NUM_THREADS=1`` or use
    threadpoolctl for strictly one-core timings.

    Parameters
    ----------
    model : ForceModel
    """

    def __init__(self, model: ForceModel) -> None:
        self.n_markers = model.n_markers
        self.n_tubes = model.n_tubes
        self.n_s = model.n_s
        self.n_components = model.n_components
        self.encoding = model.network.encoding
        self._allow_missing = self.encoding in ALLOWS_MISSING
        dt: Any = np.float32 if model.network.dtype == "float32" else np.float64
        self._dtype = dt
        norm = model.norm
        self._x_mean: np.ndarray = norm.x_mean.astype(dt)
        self._x_inv_std: np.ndarray = (1.0 / norm.x_std).astype(dt)
        self._y_mean: np.ndarray = norm.y_mean.astype(dt)
        self._y_scale = dt(norm.y_scale)
        self._d = norm.x_mean.shape[0]
        self._P = model.n_profile

        def arr(t: torch.Tensor) -> np.ndarray:
            return np.ascontiguousarray(t.detach().cpu().numpy().astype(dt))

        net = model.net
        self._cascades: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []
        self._layers: list[tuple[np.ndarray, np.ndarray]] = []
        self._linear: tuple[int, np.ndarray, np.ndarray] | None = None
        if isinstance(net, DDCA):
            self.kind = "ddca"
            for c in net.cascades:
                if isinstance(c, LinearCascade):
                    self._linear = (c.n_geo, arr(c.out.weight.T), arr(c.out.bias))
                    continue
                assert isinstance(c, Cascade)
                w1, b1 = arr(c.hidden.weight.T), arr(c.hidden.bias)
                self._cascades.append((w1, b1, arr(c.out.weight.T), arr(c.out.bias)))
        else:
            self.kind = "mlp"
            for lin in net.layers:
                assert isinstance(lin, nn.Linear)
                self._layers.append((arr(lin.weight.T), arr(lin.bias)))
            self._out = (arr(net.out.weight.T), arr(net.out.bias))
        n_linear = int(self._linear is not None)
        self.n_outputs = len(self._cascades) + n_linear if self.kind == "ddca" else 1
        self._head: tuple[np.ndarray, ...] | None = None
        if model.uncertainty is not None:
            from .uncertainty import head_arrays

            self._head = head_arrays(model.uncertainty, dt)
        self._model = model if self.encoding in NEEDS_REFERENCE else None
        self._references: dict[tuple[float, ...], tuple[Any, ...]] = {}

    def reference(self, q: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """Unloaded markers ``p0 (K, 3)`` (m), frames ``R0 (K, 3, 3)`` and, for the
        ``"response"`` encoding, the response operator ``M (RESPONSE_WIDTH, 3K)`` at ``q (2m,)``.

        The training layout (K evenly spaced on (0, S]); cached per ``q``, so a stream at a
        fixed configuration solves the unloaded shape once.
        """
        qq = np.asarray(q.as_vector() if isinstance(q, Configuration) else q, dtype=float)
        key = tuple(qq.tolist())
        ref = self._references.get(key)
        if ref is None:
            if self._model is None:
                raise ConfigurationError(
                    f"the {self.encoding!r} encoding uses no unloaded reference"
                )
            r = self._model.reference(qq[None])
            ref = (r.p0[0], r.R0[0], None if r.response is None else r.response[0])
            if len(self._references) > 1024:
                self._references.clear()
            self._references[key] = ref
        return ref

    def _features(self, markers: Any, q: Any, reference: Any = None) -> np.ndarray:
        with np.errstate(over="ignore", invalid="ignore"):  # overflow raises in _check_features
            return self._features_unchecked(markers, q, reference)

    def _features_unchecked(self, markers: Any, q: Any, reference: Any = None) -> np.ndarray:
        if isinstance(q, Configuration):
            q = q.as_vector()
        mk = np.asarray(markers, dtype=float)
        qq = np.asarray(q, dtype=float)
        if mk.shape != (self.n_markers, 3):
            raise MeasurementError(f"markers must have shape ({self.n_markers}, 3), got {mk.shape}")
        if qq.shape != (2 * self.n_tubes,):
            raise MeasurementError(f"q must have shape ({2 * self.n_tubes},), got {qq.shape}")
        if not (np.isfinite(mk).all() and np.isfinite(qq).all()):
            # raises naming the first non-finite entry (NaN rows pass for "masked")
            check_inputs(mk, qq, allow_missing=self._allow_missing)
        m = self.n_tubes
        if self.encoding == "raw":
            geo = mk.reshape(-1)
        elif self.encoding in NEEDS_REFERENCE:
            p0, R0, M = self.reference(qq) if reference is None else reference
            d = mk - p0
            if self._allow_missing:
                miss = np.isnan(d[:, 0])
                d[miss] = 0.0
            # R0^T d per marker: (K, 3) <- sum_j R0[k, j, i] d[k, j]
            geo = DEFLECTION_SCALE * (R0 * d[:, :, None]).sum(axis=1).reshape(-1)
            if self._allow_missing:
                geo = np.concatenate([geo, miss.astype(float)])
            if self.encoding == "response":
                geo = np.concatenate([geo, M @ d.reshape(-1)])
        else:
            geo = invariant_features(mk[None])[0]
        a = qq[1:m] - qq[0] if self.encoding in NEEDS_REFERENCE else qq[:m]
        x = np.concatenate([geo, np.sin(a), np.cos(a), qq[m:]]).astype(self._dtype)
        x = (x - self._x_mean) * self._x_inv_std
        _check_features(x)
        # flush subnormal floats (e.g. torsion of a locally planar polyline): they make the
        # matrix products an order of magnitude slower and carry no information
        x[np.abs(x) < 1e-30] = 0.0
        return x

    def _run(self, x: np.ndarray, keep_all: bool) -> list[np.ndarray]:
        if self.kind == "mlp":
            h = x
            for w, b in self._layers:
                h = np.maximum(h @ w + b, 0.0)
            w, b = self._out
            return [h @ w + b]
        d, P = self._d, self._P
        n = self.n_outputs
        buf = np.empty(d + P * (n - 1), dtype=self._dtype)
        buf[:d] = x
        outs = []
        k0 = 0
        if self._linear is not None:
            ng, w, b = self._linear
            z = np.concatenate([x, np.outer(x[:ng], x[ng:]).reshape(-1)]) @ w + b
            if n > 1:
                buf[d : d + P] = z
            if keep_all or n == 1:
                outs.append(z)
            k0 = 1
        for j, (w1, b1, w2, b2) in enumerate(self._cascades):
            k = j + k0
            h = np.maximum(buf[: d + P * k] @ w1 + b1, 0.0)
            z = h @ w2 + b2
            if k + 1 < n:
                buf[d + P * k : d + P * (k + 1)] = z
            if keep_all or k + 1 == n:
                outs.append(z)
        return outs

    def __call__(self, markers: Any, q: Any, reference: Any = None) -> np.ndarray:
        """The last output's profile.

        Parameters
        ----------
        markers : array_like, shape (K, 3)
            Marker positions in the base frame (m), finite.
        q : array_like or Configuration, shape (2m,)
            alpha (rad) then beta (m).
        reference : (p0 (K, 3), R0 (K, 3, 3), M (RESPONSE_WIDTH, 3K) or None), optional
            Unloaded markers (m), frames and response operator at ``q`` (the
            ``"deflection"``/``"response"`` encodings); default :meth:`reference` (cached per q).

        Returns
        -------
        np.ndarray, shape (n_s, c), N/m (model dtype).
        """
        z = self._run(self._features(markers, q, reference), keep_all=False)[-1]
        return (z * self._y_scale + self._y_mean).reshape(self.n_s, self.n_components)

    @property
    def has_uncertainty(self) -> bool:
        """The model carries an uncertainty head (:meth:`with_std` works)."""
        return self._head is not None

    def _sigma(self, x: np.ndarray, z: np.ndarray) -> np.ndarray:
        """The head's sigma for standardised inputs ``x`` and the deepest output ``z``."""
        if self._head is None:
            raise ConfigurationError(
                "this model has no uncertainty head; fit one with learn.fit_uncertainty"
            )
        w1, b1, w2, b2, scale = self._head
        d = x.shape[-1]
        h = x @ w1[:d]  # the head's input is [x, z] (learn.uncertainty.head_inputs)
        h += z @ w1[d:]
        h += b1
        np.maximum(h, 0.0, out=h)
        log_sigma = h @ w2
        log_sigma += b2
        # bounded: inputs far outside training must give a huge sigma, not an overflow
        np.minimum(log_sigma, 30.0, out=log_sigma)
        np.maximum(log_sigma, -30.0, out=log_sigma)
        np.exp(log_sigma, out=log_sigma)
        log_sigma *= scale
        return log_sigma

    def with_std(
        self, markers: Any, q: Any, reference: Any = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """The last output's profile and its one-sigma band, each (n_s, c), N/m.

        The features are computed once for both; arguments as for :meth:`__call__`.
        """
        x = self._features(markers, q, reference)
        z = self._run(x, keep_all=False)[-1]
        mean = (z * self._y_scale + self._y_mean).reshape(self.n_s, self.n_components)
        return mean, self._sigma(x, z).reshape(self.n_s, self.n_components)

    def batch(
        self,
        markers: np.ndarray,
        q: np.ndarray,
        reference: UnloadedReference | None = None,
        with_std: bool = False,
    ) -> Any:
        """The last output's profiles for a batch, as numpy matrix products.

        Parameters
        ----------
        markers : np.ndarray, shape (n, K, 3)
            Marker positions (m), finite (checked).
        q : np.ndarray, shape (n, 2m)
            Configurations, alpha (rad) then beta (m).
        reference : UnloadedReference, optional
            Unloaded markers and frames of every sample (``"deflection"``/``"response"``);
            computed per distinct q when not given.

        with_std : bool
            Also return the uncertainty head's one-sigma band.

        Returns
        -------
        np.ndarray, shape (n, n_s, c), N/m (model dtype); with ``with_std`` a pair
        ``(profiles, sigma)`` of that shape.
        """
        mk, qq = check_inputs(
            markers, q, n_markers=self.n_markers, n_tubes=self.n_tubes,
            allow_missing=self._allow_missing,
        )  # fmt: skip
        if self.encoding in NEEDS_REFERENCE and reference is None:
            assert self._model is not None  # set for these encodings in __init__
            reference = self._model.reference(qq)
        with np.errstate(over="ignore", invalid="ignore"):  # overflow raises just below
            x = encode(mk, qq, self.encoding, check=False, reference=reference).astype(self._dtype)
            x = (x - self._x_mean) * self._x_inv_std
        _check_features(x)
        x[np.abs(x) < 1e-30] = 0.0
        if self.kind == "mlp":
            h = x
            for w, b in self._layers:
                h = np.maximum(h @ w + b, 0.0)
            w, b = self._out
            z = h @ w + b
        else:
            d, P = self._d, self._P
            n_c = self.n_outputs
            buf = np.empty((x.shape[0], d + P * (n_c - 1)), dtype=self._dtype)
            buf[:, :d] = x
            k0 = 0
            if self._linear is not None:
                ng, w, b = self._linear
                prod = (x[:, :ng, None] * x[:, None, ng:]).reshape(x.shape[0], -1)
                z = np.concatenate([x, prod], axis=1) @ w + b
                if n_c > 1:
                    buf[:, d : d + P] = z
                k0 = 1
            for j, (w1, b1, w2, b2) in enumerate(self._cascades):
                k = j + k0
                z = np.maximum(buf[:, : d + P * k] @ w1 + b1, 0.0) @ w2 + b2
                if k + 1 < n_c:
                    buf[:, d + P * k : d + P * (k + 1)] = z
        mean = (z * self._y_scale + self._y_mean).reshape(-1, self.n_s, self.n_components)
        if with_std:
            return mean, self._sigma(x, z).reshape(-1, self.n_s, self.n_components)
        return mean

    def predict_all(self, markers: Any, q: Any, reference: Any = None) -> np.ndarray:
        """Every output's profile, shape (n_outputs, n_s, c), N/m."""
        zs = np.stack(self._run(self._features(markers, q, reference), keep_all=True))
        return (zs * self._y_scale + self._y_mean).reshape(-1, self.n_s, self.n_components)
