"""Input encodings of (markers, q) for the learned models.

Four encodings, all vectorised over a leading batch dimension and written once for numpy and
torch (the array type in is the array type out):

``"raw"`` (the seed paper's)
    The flattened marker positions ``(x_1, y_1, z_1, ..., x_K, y_K, z_K)`` in the robot base
    frame (m) followed by the configuration encoding. Width ``3 K + 3 m``.

``"invariant"``
    Features of the marker polyline that do not change when every marker is moved by one rigid
    motion (rotation and translation), followed by the configuration encoding. With the segment
    vectors ``e_k = p_{k+1} - p_k`` (``k = 1..K-1``):

    * segment lengths ``|e_k|`` (m), ``K - 1`` values;
    * discrete curvatures ``kappa_k = theta_k / (0.5 (|e_k| + |e_{k+1}|))`` (1/m), with the
      turning angle ``theta_k = atan2(|e_k x e_{k+1}|, e_k . e_{k+1})``, ``K - 2`` values;
    * torsion pairs ``(kappa_k kappa_{k+1} cos phi_k, kappa_k kappa_{k+1} sin phi_k)`` (1/m^2),
      where ``phi_k`` is the signed dihedral angle between the osculating planes of
      ``(e_k, e_{k+1})`` and ``(e_{k+1}, e_{k+2})``, ``2 (K - 3)`` values. Weighting by the
      curvatures keeps them smooth and defined (zero) where the polyline is locally straight and
      the dihedral angle is not.

    Width ``(K - 1) + (K - 2) + 2 max(K - 3, 0) + 3 m``; needs ``K >= 3``. The torsion sign flips
    under a reflection, so the encoding is invariant to proper rigid motions only.

``"deflection"``
    The marker displacements from the unloaded robot at the same ``q``, expressed in the
    unloaded material frames at the markers' arc lengths and in millimetres,
    ``1e3 R0_k^T (p_k - p0_k)`` for ``k = 1..K`` (components along d1, d2, d3), followed by the
    relative configuration encoding (:func:`encode_q_relative`). Width ``3 K + 3 m - 2``.
    Raw positions move by centimetres with the rotations and the retraction while a load moves
    them by a fraction of a millimetre; this encoding removes the kinematics, so the network sees the load's effect alone, in the frame
    in which the body-frame load acts. It needs the unloaded markers ``p0 (n, K, 3)`` and frames
    ``R0 (n, K, 3, 3)`` (an :class:`UnloadedReference`), which
    :class:`ctcr_est.kinematics.UnloadedKinematics` computes from the robot and ``q``
    (:func:`unloaded_reference`).

``"response"``
    The ``"deflection"`` features followed by physics features: the regularised
    least-squares amplitudes (N/m) of a dictionary of body-frame Gaussians that explain the
    marker displacements through the unloaded robot's *linear response* at ``q``
    (:meth:`ctcr_est.kinematics.UnloadedKinematics.response_operator`; :data:`RESPONSE`: 24
    Gaussians per direction, c = 1000 1/m^2, two relative ridge penalties, one suited to clean
    and one to noisy markers), then the relative configuration encoding. Width
    ``3 K + 96 + 3 m - 2``. The load-to-deflection map is nearly linear, and its dependence on
    q (rotations, retraction, where the outer tube ends) is exactly what the linear response
    carries, so the network no longer has to learn it from a few hundred samples.

The configuration ``q = (alpha_1..alpha_m, beta_1..beta_m)`` is encoded as
``(sin alpha_1..sin alpha_m, cos alpha_1..cos alpha_m, beta_1..beta_m)`` (beta in m), which is
continuous across the 2 pi wrap of the rotations; the deflection-based encodings use the
relative rotations ``alpha_i - alpha_1`` instead (:func:`encode_q_relative`).

``"masked"`` (the shipped workspace model's)
    The ``"deflection"`` features with missing markers allowed: a missing marker (a NaN row)
    contributes a zero deflection, and ``K`` mask values follow (1.0 for a missing marker, 0.0
    for a seen one), then the relative configuration encoding. Width ``4 K + 3 m - 2``. A
    network trained on it with marker dropout sees which markers are missing instead of an
    interpolated guess of them.

Missing markers (NaN rows) are accepted by ``"masked"`` only; for the other encodings any
non-finite marker raises :class:`~ctcr_est.errors.MeasurementError`, and what to do with
missing markers (reject the frame, impute, fall back to the optimisation estimator) is the
estimator's job.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import torch

from ctcr_est.errors import ConfigurationError, MeasurementError

__all__ = [
    "DEFLECTION_SCALE",
    "ALLOWS_MISSING",
    "ENCODINGS",
    "NEEDS_REFERENCE",
    "RESPONSE",
    "RESPONSE_WIDTH",
    "Encoding",
    "UnloadedReference",
    "check_inputs",
    "deflection_features",
    "encode",
    "encode_q",
    "encode_q_relative",
    "encoding_width",
    "invariant_features",
    "masked_features",
    "raw_features",
    "response_features",
    "unloaded_reference",
]

Encoding = Literal["raw", "invariant", "deflection", "response", "masked"]
ENCODINGS: tuple[str, ...] = ("raw", "invariant", "deflection", "response", "masked")

RESPONSE: dict[str, Any] = {"n_grid": 24, "c": 1000.0, "penalties": (1e-4, 1e-2)}
"""The ``"response"`` encoding's dictionary (Gaussians per direction, their concentration in
1/m^2) and relative ridge penalties (chosen on validation data: the smaller suits clean
markers, the larger 0.1 mm noise)."""

RESPONSE_WIDTH = 2 * RESPONSE["n_grid"] * len(RESPONSE["penalties"])
"""Number of linear-response features."""

NEEDS_REFERENCE = ("deflection", "response", "masked")
"""Encodings computed against the unloaded robot (an :class:`UnloadedReference`)."""

ALLOWS_MISSING = ("masked",)
"""Encodings that take missing markers (NaN rows) as input."""

DEFLECTION_SCALE = 1e3
"""Unit of the ``"deflection"`` features: millimetres per metre."""


@dataclass(frozen=True, eq=False)
class UnloadedReference:
    """The unloaded robot at the markers, for the ``"deflection"`` encoding.

    Attributes
    ----------
    p0 : np.ndarray, shape (n, K, 3)
        Unloaded marker positions in the base frame (m).
    R0 : np.ndarray, shape (n, K, 3, 3)
        Unloaded material frames at the markers (columns d1, d2, d3 in the base frame).
    response : np.ndarray, shape (n, RESPONSE_WIDTH, 3K), optional
        The linear-response operators (``"response"`` encoding): marker displacements (m,
        flattened (K, 3)) to dictionary amplitudes (N/m).
    """

    p0: np.ndarray
    R0: np.ndarray
    response: np.ndarray | None = None

    def __post_init__(self) -> None:
        p0 = np.asarray(self.p0, dtype=float)
        R0 = np.asarray(self.R0, dtype=float)
        if p0.ndim == 2:
            p0 = p0[None]
        if R0.ndim == 3:
            R0 = R0[None]
        if p0.ndim != 3 or p0.shape[-1] != 3:
            raise MeasurementError(f"unloaded markers p0 must be (n, K, 3), got {p0.shape}")
        if R0.shape != p0.shape + (3,):
            raise MeasurementError(
                f"unloaded frames R0 must be {p0.shape + (3,)} like p0, got {R0.shape}"
            )
        object.__setattr__(self, "p0", p0)
        object.__setattr__(self, "R0", R0)
        if self.response is not None:
            M = np.asarray(self.response)
            if M.ndim == 2:
                M = M[None]
            if M.ndim != 3 or M.shape[0] != p0.shape[0] or M.shape[2] != 3 * p0.shape[1]:
                raise MeasurementError(
                    f"response operators must be (n, rows, 3K) = ({p0.shape[0]}, rows, "
                    f"{3 * p0.shape[1]}), got {M.shape}"
                )
            object.__setattr__(self, "response", M)

    @property
    def n(self) -> int:
        """Number of samples."""
        return self.p0.shape[0]

    def subset(self, rows: Any) -> UnloadedReference:
        """The reference of the samples at ``rows``."""
        M = None if self.response is None else self.response[rows]
        return UnloadedReference(self.p0[rows], self.R0[rows], M)

    @staticmethod
    def concatenate(parts: list[UnloadedReference]) -> UnloadedReference:
        """Join the references of several datasets (all with or all without operators)."""
        with_ops = [p.response is not None for p in parts]
        if any(with_ops) and not all(with_ops):
            raise MeasurementError("cannot join references with and without response operators")
        M = np.concatenate([p.response for p in parts]) if all(with_ops) else None
        return UnloadedReference(
            np.concatenate([p.p0 for p in parts]), np.concatenate([p.R0 for p in parts]), M
        )


def unloaded_reference(
    robot: Any,
    q: Any,
    n_markers: int,
    s_markers: Any = None,
    kinematics: Any = None,
    response: bool = False,
    progress: bool = False,
    workers: int = 1,
) -> UnloadedReference:
    """Unloaded markers and frames at ``q`` from the forward model.

    Parameters
    ----------
    robot : ctcr_est.Robot
    q : array_like, shape (n, 2m) or (2m,)
        Configurations, alpha (rad) then beta (m).
    n_markers : int
        ``K`` (markers evenly spaced on ``(0, S]`` unless ``s_markers`` is given).
    s_markers : array_like, shape (n, K) or (K,), optional
        Marker arc lengths (m).
    kinematics : ctcr_est.kinematics.UnloadedKinematics, optional
        A cache to reuse (one is made for ``robot`` otherwise).
    response : bool
        Also the linear-response operators of the ``"response"`` encoding (:data:`RESPONSE`).
    progress : bool
        A progress bar over the distinct configurations.
    workers : int
        Processes for the solves (``s_markers`` default and no response operators only; the
        shapes then stay in the workers, not in ``kinematics``' cache).

    Returns
    -------
    UnloadedReference
    """
    from ctcr_est.kinematics import UnloadedKinematics

    qa = np.atleast_2d(np.asarray(q, dtype=float))
    if workers > 1 and s_markers is None and not response and qa.shape[0] >= 4 * workers:
        return _parallel_reference(robot, qa, n_markers, workers, progress)
    kin = kinematics if kinematics is not None else UnloadedKinematics(robot)
    p0, R0, M = kin.at_markers(
        q,
        s_markers=s_markers,
        n_markers=n_markers,
        response=RESPONSE if response else None,
        progress=progress,
    )
    return UnloadedReference(p0, R0, M)


def _reference_chunk(args: tuple[dict[str, Any], np.ndarray, int]) -> tuple[Any, Any]:
    from ctcr_est.kinematics import UnloadedKinematics
    from ctcr_est.robot import Robot

    robot_dict, q, K = args
    p0, R0, _ = UnloadedKinematics(Robot.from_dict(robot_dict), cache_size=16).at_markers(
        q, n_markers=K
    )
    return p0, R0


def _parallel_reference(
    robot: Any, q: np.ndarray, K: int, workers: int, progress: bool
) -> UnloadedReference:
    """:func:`unloaded_reference` over ``workers`` processes, in chunks of 500 samples."""
    from concurrent.futures import ProcessPoolExecutor

    chunks = [q[i : i + 500] for i in range(0, q.shape[0], 500)]
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=q.shape[0], desc="unloaded shapes", unit="q")
    parts = []
    with ProcessPoolExecutor(max_workers=workers) as pool:
        for chunk, part in zip(chunks, pool.map(_reference_chunk,
                                                [(robot.to_dict(), c, K) for c in chunks])):  # fmt: skip
            parts.append(part)
            if bar is not None:
                bar.update(chunk.shape[0])
    if bar is not None:
        bar.close()
    return UnloadedReference(np.concatenate([p[0] for p in parts]),
                             np.concatenate([p[1] for p in parts]))  # fmt: skip


def _is_torch(x: Any) -> bool:
    return isinstance(x, torch.Tensor)


def check_inputs(
    markers: Any,
    q: Any,
    n_markers: int | None = None,
    n_tubes: int | None = None,
    allow_missing: bool = False,
) -> tuple[Any, Any]:
    """Validate and batch marker positions and configurations.

    Parameters
    ----------
    markers : array_like or torch.Tensor, shape (K, 3) or (n, K, 3)
        Marker positions in the robot base frame (m). Must be finite.
    q : array_like or torch.Tensor, shape (2m,) or (n, 2m)
        Configurations, alpha (rad) then beta (m). Must be finite.
    n_markers, n_tubes : int, optional
        Expected ``K`` and ``m``; checked when given.
    allow_missing : bool
        Accept missing markers: rows that are NaN in all three coordinates (the ``"masked"``
        encoding). A partly NaN row or an infinite entry still raises.

    Returns
    -------
    markers : shape (n, K, 3)
    q : shape (n, 2m)
        Float arrays (numpy ``float64`` unless a torch tensor was passed, which is kept).

    Raises
    ------
    MeasurementError
        Wrong shapes, a batch size mismatch, or a non-finite marker or configuration entry.
    """
    if not _is_torch(markers):
        try:
            markers = np.asarray(markers, dtype=float)
        except (TypeError, ValueError) as err:
            raise MeasurementError(
                f"markers must be a numeric array (K, 3), got {markers!r}"
            ) from err
    if not _is_torch(q):
        try:
            q = np.asarray(q, dtype=float)
        except (TypeError, ValueError) as err:
            raise MeasurementError(f"q must be a numeric array (2m,), got {q!r}") from err
    if markers.ndim == 2:
        markers = markers[None]
    if q.ndim == 1:
        q = q[None]
    if markers.ndim != 3 or markers.shape[-1] != 3:
        raise MeasurementError(
            f"markers must have shape (K, 3) or (n, K, 3), got {tuple(markers.shape)}"
        )
    if q.ndim != 2 or q.shape[-1] % 2 or q.shape[-1] == 0:
        raise MeasurementError(f"q must have shape (2m,) or (n, 2m), got {tuple(q.shape)}")
    if markers.shape[0] != q.shape[0]:
        raise MeasurementError(f"markers hold {markers.shape[0]} samples but q holds {q.shape[0]}")
    if n_markers is not None and markers.shape[1] != n_markers:
        raise MeasurementError(f"markers must hold K={n_markers} markers, got {markers.shape[1]}")
    if n_tubes is not None and q.shape[1] != 2 * n_tubes:
        raise MeasurementError(f"q must have 2m={2 * n_tubes} entries, got {q.shape[1]}")
    if allow_missing:
        _check_missing_rows(markers)
    else:
        _check_finite("markers", markers)
    _check_finite("q", q)
    return markers, q


def _check_missing_rows(markers: Any) -> None:
    """Raise unless every non-finite marker entry belongs to a row that is NaN throughout."""
    t = _is_torch(markers)
    nan = torch.isnan(markers) if t else np.isnan(markers)
    missing = nan.all(-1)
    ok = (torch.isfinite(markers) if t else np.isfinite(markers)) | missing[..., None]
    if not bool(ok.all()):
        bad = (~ok).nonzero()
        idx = tuple(int(v) for v in (bad[0] if t else np.transpose(bad)[0]))
        raise MeasurementError(
            f"markers{list(idx)} is {float(markers[idx])!r}: a missing marker must be NaN in "
            "all three coordinates, and every other entry finite"
        )


def _check_finite(name: str, x: Any) -> None:
    ok = torch.isfinite(x) if _is_torch(x) else np.isfinite(x)
    if not bool(ok.all()):
        bad = (~ok).nonzero()
        idx = tuple(int(v) for v in (bad[0] if _is_torch(x) else np.transpose(bad)[0]))
        raise MeasurementError(
            f"{name}{list(idx)} is not finite ({float(x[idx])!r}); missing markers (NaN rows) "
            "must be handled before the learned model"
        )


def encode_q(q: Any) -> Any:
    """Configuration encoding ``(sin alpha, cos alpha, beta)``.

    Parameters
    ----------
    q : np.ndarray or torch.Tensor, shape (n, 2m)
        alpha (rad) then beta (m).

    Returns
    -------
    shape (n, 3m), same array type as ``q``.
    """
    m = q.shape[-1] // 2
    alpha, beta = q[..., :m], q[..., m:]
    if _is_torch(q):
        return torch.cat([torch.sin(alpha), torch.cos(alpha), beta], dim=-1)
    return np.concatenate([np.sin(alpha), np.cos(alpha), beta], axis=-1)


def encode_q_relative(q: Any) -> Any:
    """Configuration encoding of the ``"deflection"`` encoding: relative rotations and beta.

    ``(sin(alpha_2 - alpha_1)..sin(alpha_m - alpha_1), cos(...), beta_1..beta_m)``: a rotation
    of every tube by the same angle turns the whole robot about the base z axis and leaves the
    deflections in the material frames (and the body-frame load) unchanged, so only the
    relative rotations carry information.

    Parameters
    ----------
    q : np.ndarray or torch.Tensor, shape (n, 2m)

    Returns
    -------
    shape (n, 3m - 2), same array type as ``q``.
    """
    m = q.shape[-1] // 2
    rel, beta = q[..., 1:m] - q[..., :1], q[..., m:]
    if _is_torch(q):
        return torch.cat([torch.sin(rel), torch.cos(rel), beta], dim=-1)
    return np.concatenate([np.sin(rel), np.cos(rel), beta], axis=-1)


def raw_features(markers: Any) -> Any:
    """Flattened marker positions, shape (n, K, 3) -> (n, 3K), in m."""
    return markers.reshape(markers.shape[0], -1)


def invariant_features(markers: Any) -> Any:
    """Rigid-motion-invariant polyline features (see the module docstring).

    Parameters
    ----------
    markers : np.ndarray or torch.Tensor, shape (n, K, 3), K >= 3
        Marker positions (m), ordered from base to tip.

    Returns
    -------
    shape (n, (K-1) + (K-2) + 2 max(K-3, 0)): segment lengths (m), discrete curvatures (1/m),
    curvature-weighted torsion pairs (1/m^2).

    Raises
    ------
    MeasurementError
        Fewer than 3 markers, or two consecutive markers at the same place.
    """
    t = _is_torch(markers)
    K = markers.shape[1]
    if K < 3:
        raise MeasurementError(f"the invariant encoding needs K >= 3 markers, got K={K}")
    e = markers[:, 1:, :] - markers[:, :-1, :]  # (n, K-1, 3)
    length = _norm(e, t)  # (n, K-1)
    if bool((length <= 1e-12).any()):
        raise MeasurementError("two consecutive markers coincide: segment length 0 m")
    c = _cross(e[:, :-1, :], e[:, 1:, :], t)  # (n, K-2, 3) binormal * |e_k||e_k+1| sin theta
    dot = (e[:, :-1, :] * e[:, 1:, :]).sum(-1)
    theta = (torch.atan2 if t else np.arctan2)(_norm(c, t), dot)
    kappa = theta / (0.5 * (length[:, :-1] + length[:, 1:]))  # (n, K-2)
    parts = [length, kappa]
    if K >= 4:
        c1, c2 = c[:, :-1, :], c[:, 1:, :]
        # signed dihedral: atan2(|e_k+1| e_k . (c2), c1 . c2) up to positive factors
        y = length[:, 1:-1] * (e[:, :-2, :] * c2).sum(-1)
        x = (c1 * c2).sum(-1)
        phi = (torch.atan2 if t else np.arctan2)(y, x)
        w = kappa[:, :-1] * kappa[:, 1:]
        cos, sin = (torch.cos, torch.sin) if t else (np.cos, np.sin)
        parts += [w * cos(phi), w * sin(phi)]
    return torch.cat(parts, dim=-1) if t else np.concatenate(parts, axis=-1)


def _cross(a: Any, b: Any, t: bool) -> Any:
    """Cross product over the last axis (np.cross is slow for small arrays)."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    parts = [a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0]
    return torch.stack(parts, dim=-1) if t else np.stack(parts, axis=-1)


def _norm(x: Any, t: bool) -> Any:
    return torch.linalg.vector_norm(x, dim=-1) if t else np.sqrt((x * x).sum(-1))


def _check_reference(markers: Any, reference: UnloadedReference) -> tuple[int, int]:
    """``(n, K)`` of ``markers``; raises unless ``reference`` fits them (n or 1 rows, finite)."""
    n, K = markers.shape[0], markers.shape[1]
    if reference.p0.shape[1] != K or reference.n not in (1, n):
        raise MeasurementError(
            f"unloaded reference has (n, K) = {reference.p0.shape[:2]} but markers {(n, K)}"
        )
    if not (np.isfinite(reference.p0).all() and np.isfinite(reference.R0).all()):
        raise MeasurementError("the unloaded reference holds non-finite markers or frames")
    return n, K


def deflection_features(markers: Any, reference: UnloadedReference) -> Any:
    """Marker displacements in the unloaded material frames (mm), see the module docstring.

    Parameters
    ----------
    markers : np.ndarray or torch.Tensor, shape (n, K, 3)
        Measured marker positions (m).
    reference : UnloadedReference
        Unloaded markers and frames of the same ``n`` samples (or of one sample, broadcast).

    Returns
    -------
    shape (n, 3K): ``1e3 R0_k^T (p_k - p0_k)``, the components along (d1, d2, d3) per marker.

    Raises
    ------
    MeasurementError
        The reference has another marker count or sample count, or is not finite.
    """
    n, K = _check_reference(markers, reference)
    d: Any  # torch tensors or numpy arrays, like the markers
    R0: Any
    if _is_torch(markers):
        p0 = torch.as_tensor(reference.p0, dtype=markers.dtype, device=markers.device)
        R0 = torch.as_tensor(reference.R0, dtype=markers.dtype, device=markers.device)
        d = torch.einsum("nkji,nkj->nki", R0.expand(n, -1, -1, -1), markers - p0)
    else:
        R0 = np.broadcast_to(reference.R0, (n,) + reference.R0.shape[1:])
        d = np.einsum("nkji,nkj->nki", R0, markers - reference.p0)
    return DEFLECTION_SCALE * d.reshape(n, 3 * K)


def response_features(markers: Any, reference: UnloadedReference) -> Any:
    """Linear-response amplitudes (N/m) explaining the marker displacements.

    Parameters
    ----------
    markers : np.ndarray or torch.Tensor, shape (n, K, 3)
        Measured marker positions (m).
    reference : UnloadedReference
        With ``response`` operators ``(n or 1, RESPONSE_WIDTH, 3K)``.

    Returns
    -------
    shape (n, RESPONSE_WIDTH)
    """
    if reference.response is None:
        raise ConfigurationError(
            "the 'response' encoding needs the linear-response operators: "
            "learn.features.unloaded_reference(robot, q, K, response=True)"
        )
    n, _ = _check_reference(markers, reference)
    d: Any  # torch tensors or numpy arrays, like the markers
    M: Any
    if _is_torch(markers):
        M = torch.as_tensor(reference.response, dtype=markers.dtype, device=markers.device)
        p0 = torch.as_tensor(reference.p0, dtype=markers.dtype, device=markers.device)
        d = (markers - p0).reshape(n, -1)
        return torch.einsum("nrk,nk->nr", M.expand(n, -1, -1), d)
    d = (markers - reference.p0).reshape(n, -1)
    M = np.broadcast_to(reference.response, (n,) + reference.response.shape[1:])
    return np.einsum("nrk,nk->nr", M, d)


def masked_features(markers: Any, reference: UnloadedReference) -> Any:
    """Deflections (mm) with missing markers as zeros, then the missing-marker mask.

    Parameters
    ----------
    markers : np.ndarray or torch.Tensor, shape (n, K, 3)
        Measured marker positions (m); NaN rows are missing markers.
    reference : UnloadedReference

    Returns
    -------
    shape (n, 4K): ``deflection_features`` (3K, zero for a missing marker) and the mask (K:
    1.0 missing, 0.0 seen).
    """
    n, K = _check_reference(markers, reference)
    miss: Any  # torch tensors or numpy arrays, like the markers
    filled: Any
    if _is_torch(markers):
        miss = torch.isnan(markers).all(-1)  # (n, K)
        p0 = torch.as_tensor(reference.p0, dtype=markers.dtype, device=markers.device)
        filled = torch.where(miss[..., None], p0.expand(n, -1, -1), markers)
        d = deflection_features(filled, reference)
        return torch.cat([d, miss.to(d.dtype)], dim=-1)
    miss = np.isnan(markers).all(-1)
    filled = np.where(miss[..., None], np.broadcast_to(reference.p0, markers.shape), markers)
    d = deflection_features(filled, reference)
    return np.concatenate([d, miss.astype(d.dtype)], axis=-1)


def encoding_width(encoding: str, n_markers: int, n_tubes: int) -> int:
    """Number of features of ``encoding`` for ``K = n_markers`` and ``m = n_tubes``."""
    _check_encoding(encoding)
    K = n_markers
    if encoding == "raw":
        return 3 * K + 3 * n_tubes
    if encoding == "deflection":
        return 3 * K + 3 * n_tubes - 2
    if encoding == "masked":
        return 4 * K + 3 * n_tubes - 2
    if encoding == "response":
        return 3 * K + RESPONSE_WIDTH + 3 * n_tubes - 2
    return (K - 1) + (K - 2) + 2 * max(K - 3, 0) + 3 * n_tubes


def _check_encoding(encoding: str) -> None:
    if encoding not in ENCODINGS:
        raise ConfigurationError(f"encoding must be one of {list(ENCODINGS)}, got {encoding!r}")


def encode(
    markers: Any,
    q: Any,
    encoding: str = "raw",
    check: bool = True,
    reference: UnloadedReference | None = None,
) -> Any:
    """Encode markers and configurations as network inputs (not yet standardised).

    Parameters
    ----------
    markers : array_like or torch.Tensor, shape (K, 3) or (n, K, 3)
        Marker positions in the base frame (m), finite.
    q : array_like or torch.Tensor, shape (2m,) or (n, 2m)
        Configurations, alpha (rad) then beta (m).
    encoding : {"raw", "invariant", "deflection", "response", "masked"}
        See the module docstring.
    check : bool
        Validate shapes and finiteness (:func:`check_inputs`); pass False only for inputs that
        were already checked.
    reference : UnloadedReference, optional
        The unloaded markers and frames (and the response operators); required for
        ``"deflection"`` and ``"response"``.

    Returns
    -------
    np.ndarray or torch.Tensor, shape (n, encoding_width(encoding, K, m))
    """
    _check_encoding(encoding)
    if check:
        markers, q = check_inputs(markers, q, allow_missing=encoding in ALLOWS_MISSING)
    if encoding in NEEDS_REFERENCE:
        if reference is None:
            raise ConfigurationError(
                f"the {encoding!r} encoding needs the unloaded reference (p0, R0): "
                "learn.features.unloaded_reference(robot, q, K)"
            )
        if encoding == "masked":
            geo = masked_features(markers, reference)
        else:
            geo = deflection_features(markers, reference)
        if encoding == "response":
            extra = response_features(markers, reference)
            cat = torch.cat if _is_torch(geo) else np.concatenate
            geo = cat([geo, extra.to(geo.dtype) if _is_torch(extra) else extra], -1)
    elif encoding == "raw":
        geo = raw_features(markers)
    else:
        geo = invariant_features(markers)
    qe = encode_q_relative(q) if encoding in NEEDS_REFERENCE else encode_q(q)
    if _is_torch(geo):
        return torch.cat([geo, qe.to(geo.dtype)], dim=-1)
    return np.concatenate([geo, qe], axis=-1)
