"""The low-overhead inference path: :class:`Predictor`, a trained model's frozen weights as
numpy matrix products, input checks included."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from torch import nn

from ctcr_est.configuration import Configuration
from ctcr_est.errors import ConfigurationError, MeasurementError

from ..features import (
    ALLOWS_MISSING,
    DEFLECTION_SCALE,
    NEEDS_REFERENCE,
    UnloadedReference,
    check_inputs,
    encode,
    invariant_features,
)
from .networks import DDCA, Cascade, LinearCascade
from .normalization import check_features

if TYPE_CHECKING:
    from .force_model import ForceModel

__all__ = ["Predictor"]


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
            from ..uncertainty import head_arrays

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
        with np.errstate(over="ignore", invalid="ignore"):  # overflow raises in check_features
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
        check_features(x)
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
        check_features(x)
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
