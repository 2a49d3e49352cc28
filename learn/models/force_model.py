"""The trained bundle: :class:`ForceModel` maps markers and configurations to profiles in N/m
(the network with its encoding, normalisation, robot, marker layout, training history and
validation residual statistics; what :mod:`learn.checkpoint` saves)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, Literal

import numpy as np
import torch

from ctcr_est.configuration import Configuration
from ctcr_est.errors import ConfigurationError
from ctcr_est.robot import Robot

from ..features import (
    ALLOWS_MISSING,
    NEEDS_REFERENCE,
    UnloadedReference,
    check_inputs,
    encode,
    unloaded_reference,
)
from ..options import NetworkOptions
from .networks import DDCA, MLP
from .normalization import Normalization, check_features
from .predictor import Predictor

__all__ = ["ForceModel"]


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
        check_features(x, float(torch.finfo(self.network.torch_dtype).max))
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
        from ..uncertainty import head_inputs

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
