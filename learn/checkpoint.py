"""Checkpoints: one safetensors file holding the weights, the statistics and the metadata.

Layout of ``NAME.safetensors`` (written atomically, never pickled):

tensors
    ``net.<state-dict key>`` -- the network weights (``net.cascades.<n>.hidden.weight``, ...,
    or ``net.layers.<k>.weight``, ``net.out.weight`` for an MLP), in the model dtype;
    ``norm.x_mean``, ``norm.x_std`` (d,) and ``norm.y_mean`` (P,) -- float64 normalisation
    statistics; ``residual.mean`` (n_outputs, P) and ``residual.cov`` (n_outputs, P, P) --
    float64 validation residual statistics of every output (every cascade), flat in the
    row-major order of the ``(n_s, c)`` profile, ``[f_1(s_0), f_2(s_0), f_1(s_1), ...]``, in N/m
    and (N/m)^2; the full ``P x P`` covariance (100 x 100 for the body profile), ``ddof = 1``.
header metadata
    one key, ``"ctcr_est"``, a JSON document: ``format`` (``"ctcr-est/learned-model"``),
    ``format_version``, ``architecture`` (kind, n_cascades, hidden sizes, input/output widths,
    cascade input widths, encoding, target frame, n_s, components, dtype), ``normalization``
    (``y_scale``), ``robot`` (``robot.to_dict()`` and ``robot.hash``), ``marker_layout``,
    ``scenario``, ``network`` options, ``training`` (options, mode, dataset names and sizes),
    ``history`` (per trained network/cascade: losses per epoch, validation errors), ``residual``
    (description of the residual tensors) and ``versions`` (ctcr-est, torch, numpy,
    safetensors, python). Optional: ``uncertainty`` (the variance head: tensors
    ``uncertainty.*``, its calibration), ``domain`` (the training domain, ``learn.domain``) and
    ``kinematics_table`` (tensors ``kinematics.values`` float32 and ``kinematics.trusted``
    uint8, ``ctcr_est.kinematics_table``).
integrity
    ``integrity`` in the header: ``algorithm`` (``"sha256"``), ``tensors`` -- the digest of every
    tensor in name order (name, dtype and shape as JSON, a NUL byte, the little-endian bytes)
    -- and ``metadata`` -- the digest of the canonical JSON of the header without
    ``integrity`` (sorted keys, no spaces). Written by :func:`save_checkpoint`, checked by
    :func:`load_checkpoint`, which also refuses non-finite tensors and shapes that do not fit
    the header. A file saved before the digests existed loads after the same validation, with a
    logged warning; :func:`seal_checkpoint` records its digests.

:func:`read_checkpoint_metadata` reads only the JSON.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import platform
import struct
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import safetensors
import safetensors.torch
import torch

from ctcr_est._io import atomic_write_bytes
from ctcr_est.errors import CheckpointMismatchError, ConfigurationError, CtcrError, DataFileError
from ctcr_est.robot import Robot

from .models import DDCA, MLP, Cascade, ForceModel, LinearCascade, NetworkOptions, Normalization

__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "load_checkpoint",
    "read_checkpoint_metadata",
    "save_checkpoint",
    "seal_checkpoint",
]

log = logging.getLogger(__name__)

FORMAT = "ctcr-est/learned-model"
FORMAT_VERSION = 1
_META_KEY = "ctcr_est"
_MAX_HEADER = 100_000_000
_INTEGRITY = "integrity"
_ALGORITHM = "sha256"


def _versions() -> dict[str, str]:
    try:
        from importlib.metadata import version

        pkg = version("ctcr-est")
    except Exception:  # noqa: BLE001 - not installed as a distribution
        pkg = "unknown"
    return {
        "ctcr_est": pkg,
        "torch": torch.__version__,
        "numpy": np.__version__,
        "safetensors": safetensors.__version__,
        "python": platform.python_version(),
    }


def _architecture(model: ForceModel) -> dict[str, Any]:
    net = model.net
    arch: dict[str, Any] = {
        "kind": model.kind,
        "n_inputs": net.n_inputs,
        "n_outputs": net.n_outputs,
        "n_s": model.n_s,
        "n_components": model.n_components,
        "n_markers": model.n_markers,
        "n_tubes": model.n_tubes,
        "encoding": model.network.encoding,
        "target_frame": model.network.target_frame,
        "dtype": model.network.dtype,
    }
    if isinstance(net, DDCA):
        arch["n_cascades"] = net.n_cascades
        if net.linear is not None:
            arch["linear_cascade"] = {
                "n_geo": net.linear.n_geo,
                "n_features": net.linear.n_features,
            }
        layers = [c.hidden for c in net.cascades if isinstance(c, Cascade)]
        arch["hidden_sizes"] = [lin.out_features for lin in layers]
        arch["cascade_inputs"] = [lin.in_features for lin in layers]
    else:
        arch["n_cascades"] = 0
        arch["depth"] = net.depth
        arch["hidden_sizes"] = [lin.out_features for lin in net.layers]
    return arch


def _json_safe(obj: Any) -> Any:
    """Replace non-finite floats (JSON has none) by None, recursively."""
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {k: _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    return obj


def _tensor_digest(tensors: Mapping[str, torch.Tensor]) -> str:
    """sha256 over the tensors in name order: name, dtype and shape as JSON, NUL, the bytes."""
    h = hashlib.sha256()
    for name in sorted(tensors):
        t = tensors[name].detach().cpu().contiguous()
        head = json.dumps([name, str(t.dtype).removeprefix("torch."), list(t.shape)])
        h.update(head.encode("utf-8") + b"\0")
        h.update(t.reshape(-1).view(torch.uint8).numpy().data)
    return h.hexdigest()


def _meta_digest(meta: Mapping[str, Any]) -> str:
    """sha256 over the canonical JSON (sorted keys, no spaces) of ``meta`` without its digests."""
    rest = {k: v for k, v in meta.items() if k != _INTEGRITY}
    text = json.dumps(rest, sort_keys=True, separators=(",", ":"), ensure_ascii=True)
    return hashlib.sha256(text.encode("ascii")).hexdigest()


def _sealed_header(text: str, tensors: Mapping[str, torch.Tensor]) -> str:
    """The header JSON ``text`` with its ``integrity`` record (re)computed for ``tensors``."""
    meta = json.loads(text)
    meta.pop(_INTEGRITY, None)
    meta[_INTEGRITY] = {
        "algorithm": _ALGORITHM,
        "tensors": _tensor_digest(tensors),
        "metadata": _meta_digest(meta),
    }
    return json.dumps(meta, allow_nan=False)


def _non_finite(tensors: Mapping[str, torch.Tensor]) -> tuple[str, int, int] | None:
    """The first tensor (name order) holding NaN or inf: ``(name, count, size)``, else None."""
    for name in sorted(tensors):
        t = tensors[name].detach().cpu()
        if not (t.is_floating_point() or t.is_complex()):
            continue
        try:
            finite = np.isfinite(t.numpy())  # numpy: no thread start-up on small tensors
        except TypeError:  # a dtype numpy lacks (bfloat16)
            finite = torch.isfinite(t).numpy()
        if not finite.all():
            return name, int(finite.size - np.count_nonzero(finite)), int(finite.size)
    return None


def save_checkpoint(model: ForceModel, path: str | os.PathLike[str]) -> Path:
    """Write ``model`` to ``path`` (``.safetensors`` appended if missing), atomically.

    Parameters
    ----------
    model : ForceModel
    path : str or path-like

    Returns
    -------
    Path
        The file written; its header records the content digests (``integrity``).

    Raises
    ------
    ConfigurationError
        ``model`` is not a ForceModel, a tensor (weights, statistics, head, kinematics table)
        holds NaN or inf, or the metadata is not JSON-serialisable.
    """
    if not isinstance(model, ForceModel):
        raise ConfigurationError(f"save_checkpoint needs a ForceModel, got {type(model).__name__}")
    target = Path(path)
    if target.suffix != ".safetensors":
        target = target.with_name(target.name + ".safetensors")
    tensors = _tensors(model)
    meta = _metadata(model)
    bad = _non_finite(tensors)
    if bad is not None:
        raise ConfigurationError(
            f"cannot save checkpoint {str(target)!r}: tensor {bad[0]!r} holds {bad[1]} non-finite "
            f"value(s) of {bad[2]} (the file could not be loaded)"
        )
    try:
        text = json.dumps(_json_safe(meta), allow_nan=False)
    except (TypeError, ValueError) as err:
        raise ConfigurationError(f"checkpoint metadata is not JSON-serialisable: {err}") from err
    data = safetensors.torch.save(tensors, metadata={_META_KEY: _sealed_header(text, tensors)})
    return atomic_write_bytes(target, data)


def _tensors(model: ForceModel) -> dict[str, torch.Tensor]:
    """Every tensor of a checkpoint of ``model``, by name (the module docstring's layout)."""
    tensors: dict[str, torch.Tensor] = {
        f"net.{k}": v.detach().cpu().contiguous() for k, v in model.net.state_dict().items()
    }

    def f64(a: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(np.ascontiguousarray(a, dtype=np.float64))

    tensors["norm.x_mean"] = f64(model.norm.x_mean)
    tensors["norm.x_std"] = f64(model.norm.x_std)
    tensors["norm.y_mean"] = f64(model.norm.y_mean)
    tensors["residual.mean"] = f64(model.residual_mean)
    tensors["residual.cov"] = f64(model.residual_cov)
    head = getattr(model, "uncertainty", None)
    if head is not None:
        for k, v in head.state_dict().items():
            tensors[f"uncertainty.{k}"] = v.detach().cpu().contiguous()
    table = getattr(model, "kinematics_table", None)
    if table is not None:
        tensors["kinematics.values"] = torch.from_numpy(
            np.ascontiguousarray(table.values, dtype=np.float32)
        )
        tensors["kinematics.trusted"] = torch.from_numpy(table.trusted.astype(np.uint8))
    return tensors


def _metadata(model: ForceModel) -> dict[str, Any]:
    """The header JSON of a checkpoint of ``model``, without its ``integrity`` record."""
    meta = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "architecture": _architecture(model),
        "normalization": {"y_scale": model.norm.y_scale},
        "robot": {"config": model.robot.to_dict(), "hash": model.robot.hash},
        "marker_layout": model.marker_layout,
        "scenario": model.scenario,
        "network": model.network.to_dict(),
        "training": model.training,
        "history": model.history,
        "residual": {
            "mean": "residual.mean, (n_outputs, P), N/m",
            "cov": "residual.cov, (n_outputs, P, P), (N/m)^2, ddof=1",
            "order": "row-major (n_s, c): [f_1(s_0), f_2(s_0), f_1(s_1), ...]",
            "outputs": "one row per cascade (DDCA) or one row (MLP)",
            "split": "validation split of the last training dataset",
        },
        "versions": _versions(),
    }
    head = getattr(model, "uncertainty", None)
    if head is not None:
        meta["uncertainty"] = {
            "kind": "variance head (learn.uncertainty.UncertaintyHead)",
            "n_inputs": head.n_inputs,
            "hidden": head.n_hidden,
            "n_outputs": head.out.out_features,
            **dict(getattr(model, "uncertainty_info", {}) or {}),
        }
    if getattr(model, "domain", None):
        meta["domain"] = model.domain
    table = getattr(model, "kinematics_table", None)
    if table is not None:
        meta["kinematics_table"] = table.to_meta()
    return meta


def seal_checkpoint(path: str | os.PathLike[str]) -> Path:
    """Record the content digests in a checkpoint saved before they existed, in place.

    The file is first validated as :func:`load_checkpoint` does (finite tensors, shapes that
    fit the header); the tensors and every other header field are written back unchanged, with
    the ``integrity`` record added (atomically).

    Parameters
    ----------
    path : str or path-like
        A checkpoint written by :func:`save_checkpoint`.

    Returns
    -------
    Path
        ``path``.

    Raises
    ------
    DataFileError
        The file fails validation, or already holds digests that do not match it.
    CheckpointMismatchError
        Another format or format version.
    """
    _load(path, None, None, warn_unsealed=False)
    data, _ = _read(path)
    (n,) = struct.unpack("<Q", data[:8])
    header = dict(json.loads(data[8 : 8 + n])["__metadata__"])
    tensors = safetensors.torch.load(data)
    header[_META_KEY] = _sealed_header(header[_META_KEY], tensors)
    out = safetensors.torch.save(tensors, metadata=header)
    return atomic_write_bytes(Path(path), out)


def _read(path: str | os.PathLike[str]) -> tuple[bytes, dict[str, Any]]:
    p = Path(path)
    try:
        data = p.read_bytes()
    except FileNotFoundError as err:
        raise DataFileError(f"checkpoint {str(p)!r} does not exist") from err
    except OSError as err:
        raise DataFileError(f"checkpoint {str(p)!r} cannot be read: {err}") from err
    if len(data) < 8:
        raise DataFileError(f"checkpoint {str(p)!r} is truncated ({len(data)} bytes)")
    (n,) = struct.unpack("<Q", data[:8])
    if n > min(_MAX_HEADER, len(data) - 8):
        raise DataFileError(
            f"checkpoint {str(p)!r} is truncated or not a safetensors file "
            f"(header of {n} bytes, file of {len(data)})"
        )
    try:
        header = json.loads(data[8 : 8 + n])
        text = header["__metadata__"][_META_KEY]
        meta = json.loads(text)
    except (ValueError, KeyError, TypeError) as err:
        raise DataFileError(
            f"checkpoint {str(p)!r} has no readable ctcr-est metadata: {err}"
        ) from err
    if not isinstance(meta, dict):
        raise DataFileError(f"checkpoint {str(p)!r}: metadata is not a JSON object")
    return data, meta


def read_checkpoint_metadata(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The JSON metadata of a checkpoint, without building the model.

    Raises
    ------
    DataFileError
        Missing, truncated or malformed file.
    """
    return _read(path)[1]


def _values_match(a: Any, b: Any) -> bool:
    if isinstance(a, bool) or isinstance(b, bool):
        return a == b
    if isinstance(a, (int, float)) and isinstance(b, (int, float)):
        return math.isclose(a, b, rel_tol=1e-9, abs_tol=1e-12)
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_values_match(x, y) for x, y in zip(a, b))
    if isinstance(a, Mapping) and isinstance(b, Mapping):
        return set(a) == set(b) and all(_values_match(a[k], b[k]) for k in a)
    return a == b


def _check_layout(stored: dict[str, Any], wanted: Mapping[str, Any] | int) -> None:
    if isinstance(wanted, int) and not isinstance(wanted, bool):
        if wanted != stored.get("K"):
            raise CheckpointMismatchError(
                f"trained for K={stored.get('K')!r} markers, asked for K={wanted}"
            )
        return
    if not isinstance(wanted, Mapping):
        raise ConfigurationError(f"marker_layout must be a dict or an int, got {wanted!r}")
    want = json.loads(json.dumps(dict(wanted)))
    for key in sorted(set(stored) | set(want)):
        if key not in stored or key not in want or not _values_match(stored[key], want[key]):
            raise CheckpointMismatchError(
                f"marker layout mismatch on {key!r}: checkpoint has "
                f"{stored.get(key, '<missing>')!r}, asked for {want.get(key, '<missing>')!r}"
            )


def load_checkpoint(
    path: str | os.PathLike[str],
    robot: Robot | None = None,
    marker_layout: Mapping[str, Any] | int | None = None,
) -> ForceModel:
    """Rebuild a :class:`~learn.models.ForceModel` from a checkpoint (weights only, no pickle).

    Parameters
    ----------
    path : str or path-like
        A file written by :func:`save_checkpoint`.
    robot : Robot, optional
        When given, its hash must equal the checkpoint's (the name does not matter).
    marker_layout : dict or int, optional
        When given, must equal the stored layout (an int compares only ``K``).

    Returns
    -------
    ForceModel
        On the CPU, in eval mode; ``model.robot`` is the stored robot.

    Raises
    ------
    DataFileError
        Missing, truncated or corrupt file; a tensor holding NaN or inf; weights or statistics
        whose shapes or dtypes do not fit the stored architecture; content digests that do not
        match (the file was modified after it was saved).
    CheckpointMismatchError
        Another format or version, another robot, another marker layout.
    """
    return _load(path, robot, marker_layout, warn_unsealed=True)


def _load(
    path: str | os.PathLike[str],
    robot: Robot | None,
    marker_layout: Mapping[str, Any] | int | None,
    *,
    warn_unsealed: bool,
) -> ForceModel:
    """:func:`load_checkpoint`; ``warn_unsealed``: log a warning for a file without digests."""
    data, meta = _read(path)
    where = f"checkpoint {str(path)!r}"
    header = _Header.parse(where, meta)
    _check_request(where, header, robot, marker_layout)
    integrity = _integrity_record(where, meta)
    try:
        tensors = safetensors.torch.load(data)
    except Exception as err:  # noqa: BLE001 - SafetensorError is not exported portably
        raise DataFileError(f"{where} is truncated or corrupt: {err}") from err
    bad = _non_finite(tensors)
    if bad is not None:
        raise DataFileError(
            f"{where}: tensor {bad[0]!r} holds {bad[1]} non-finite value(s) of {bad[2]} "
            "(NaN or inf)"
        )
    arch = header.arch
    if not isinstance(arch, dict):
        raise DataFileError(
            f"{where}: header field 'architecture' is {_short(arch)}, not an object"
        )
    model, used = _rebuild(where, header, arch, meta, tensors)
    _check_consistency(where, model, arch, tensors, used)
    _check_digests(where, meta, tensors, integrity, warn_unsealed)
    return model


@dataclass(frozen=True)
class _Header:
    """The header fields every checkpoint has: the stored robot and its recorded hash, the
    architecture (an object, checked after the tensors are read), marker layout, network
    options and the targets' scale."""

    robot: Robot
    robot_hash: str
    arch: Any
    layout: dict[str, Any]
    network: NetworkOptions
    y_scale: float

    @classmethod
    def parse(cls, where: str, meta: Mapping[str, Any]) -> _Header:
        """Checked: our format and version, every field present, the robot's hash."""
        if meta.get("format") != FORMAT:
            raise CheckpointMismatchError(
                f"{where}: format {meta.get('format')!r} is not {FORMAT!r}"
            )
        if meta.get("format_version") != FORMAT_VERSION:
            raise CheckpointMismatchError(
                f"{where}: format_version {meta.get('format_version')!r} is not supported "
                f"(this ctcr-est reads {FORMAT_VERSION})"
            )
        try:
            stored_robot = Robot.from_dict(meta["robot"]["config"], origin=f"{where} robot")
            stored_hash = meta["robot"]["hash"]
            arch = meta["architecture"]
            layout = dict(meta["marker_layout"])
            network = NetworkOptions.from_dict(meta["network"], origin=f"{where} network")
            y_scale = float(meta["normalization"]["y_scale"])
        except (KeyError, TypeError, ValueError) as err:
            raise DataFileError(f"{where}: incomplete metadata ({err!r})") from err
        if stored_robot.hash != stored_hash:
            raise DataFileError(
                f"{where}: stored robot parameters hash to {stored_robot.hash}, header says "
                f"{stored_hash} (corrupt metadata)"
            )
        return cls(stored_robot, stored_hash, arch, layout, network, y_scale)


def _check_request(
    where: str,
    header: _Header,
    robot: Robot | None,
    marker_layout: Mapping[str, Any] | int | None,
) -> None:
    """The caller's robot (by hash) and marker layout, when given, must be the checkpoint's."""
    if robot is not None:
        if not isinstance(robot, Robot):
            raise ConfigurationError(f"robot must be a Robot, got {type(robot).__name__}")
        if robot.hash != header.robot_hash:
            raise CheckpointMismatchError(
                f"{where} was trained for robot {header.robot.name!r} (hash "
                f"{header.robot_hash}), not for robot {robot.name!r} (hash {robot.hash})"
            )
    if marker_layout is not None:
        try:
            _check_layout(header.layout, marker_layout)
        except CheckpointMismatchError as err:
            raise CheckpointMismatchError(f"{where}: {err}") from err


def _integrity_record(where: str, meta: Mapping[str, Any]) -> dict[str, Any] | None:
    """The header's ``integrity`` record (None in a file saved before digests), checked."""
    integrity = meta.get(_INTEGRITY)
    if integrity is not None and not (
        isinstance(integrity, dict)
        and integrity.get("algorithm") == _ALGORITHM
        and all(isinstance(integrity.get(k), str) for k in ("tensors", "metadata"))
    ):
        raise DataFileError(
            f"{where}: header field {_INTEGRITY!r} is {_short(integrity)}, expected "
            f"{{'algorithm': {_ALGORITHM!r}, 'tensors': <hex digest>, 'metadata': <hex digest>}}"
        )
    return integrity


def _rebuild(
    where: str,
    header: _Header,
    arch: Mapping[str, Any],
    meta: Mapping[str, Any],
    tensors: Mapping[str, torch.Tensor],
) -> tuple[ForceModel, set[str]]:
    """The model from the header and the tensors, and the names of the tensors it used;
    weights that do not fit the architecture are a :class:`DataFileError`."""
    network = header.network
    try:
        net = _build(arch, network)
        state = {k[4:]: v for k, v in tensors.items() if k.startswith("net.")}
        _check_dtypes(where, "net.", state, net.state_dict())
        net.load_state_dict(state, strict=True)
        used = {f"net.{k}" for k in state}
        norm = Normalization(
            x_mean=tensors["norm.x_mean"].numpy().copy(),
            x_std=tensors["norm.x_std"].numpy().copy(),
            y_mean=tensors["norm.y_mean"].numpy().copy(),
            y_scale=header.y_scale,
        )
        residual_mean = tensors["residual.mean"].numpy().copy()
        residual_cov = tensors["residual.cov"].numpy().copy()
        used |= {"norm.x_mean", "norm.x_std", "norm.y_mean", "residual.mean", "residual.cov"}
        model = ForceModel(
            kind=arch["kind"],
            net=net,
            norm=norm,
            network=network,
            robot=header.robot,
            n_markers=int(arch["n_markers"]),
            n_tubes=int(arch["n_tubes"]),
            n_s=int(arch["n_s"]),
            marker_layout=header.layout,
            scenario=meta.get("scenario") or {},
            history=meta.get("history") or [],
            residual_mean=residual_mean,
            residual_cov=residual_cov,
            training=meta.get("training") or {},
        )
        uinfo = meta.get("uncertainty")
        if uinfo is not None:
            used |= _attach_uncertainty(where, model, arch, uinfo, tensors)
        model.domain = dict(meta.get("domain") or {})
        tmeta = meta.get("kinematics_table")
        if tmeta is not None:
            used |= _attach_table(where, model, tmeta, tensors)
    except (KeyError, RuntimeError, TypeError, ValueError) as err:
        if isinstance(err, CtcrError) and not isinstance(err, ConfigurationError):
            raise
        raise DataFileError(f"{where}: weights do not fit the stored architecture: {err}") from err
    return model, used


def _attach_uncertainty(
    where: str,
    model: ForceModel,
    arch: Mapping[str, Any],
    uinfo: Mapping[str, Any],
    tensors: Mapping[str, torch.Tensor],
) -> set[str]:
    """Give ``model`` its stored variance head (header ``uncertainty``, tensors
    ``uncertainty.*``, their names returned); a head that does not fit the network raises."""
    from .uncertainty import UncertaintyHead

    net, network = model.net, model.network
    P = int(arch["n_s"]) * (2 if network.target_frame == "body" else 3)
    if int(uinfo["n_inputs"]) != net.n_inputs + P or int(uinfo["n_outputs"]) != P:
        raise DataFileError(
            f"{where}: the uncertainty head takes {uinfo['n_inputs']} inputs and gives "
            f"{uinfo['n_outputs']} outputs; the network needs {net.n_inputs} + {P} and {P}"
        )
    head = UncertaintyHead(
        int(uinfo["n_inputs"]), int(uinfo["n_outputs"]), int(uinfo["hidden"])
    ).to(network.torch_dtype)
    head_state = {k[12:]: v for k, v in tensors.items() if k.startswith("uncertainty.")}
    _check_dtypes(where, "uncertainty.", head_state, head.state_dict())
    head.load_state_dict(head_state, strict=True)
    head.eval()
    model.uncertainty = head
    model.uncertainty_info = {
        k: v for k, v in uinfo.items() if k not in ("kind", "n_inputs", "n_outputs")
    }
    return {f"uncertainty.{k}" for k in head_state}


def _attach_table(
    where: str,
    model: ForceModel,
    tmeta: dict[str, Any],
    tensors: Mapping[str, torch.Tensor],
) -> set[str]:
    """Give ``model`` its stored kinematics table (header ``kinematics_table``, tensors
    ``kinematics.values`` and ``kinematics.trusted``, their names returned)."""
    from ctcr_est.kinematics_table import KinematicsTable

    trusted = tensors["kinematics.trusted"]
    if trusted.dtype != torch.uint8 or bool((trusted > 1).any()):
        raise DataFileError(
            f"{where}: tensor 'kinematics.trusted' must be uint8 0/1, got {trusted.dtype} "
            f"with maximum {int(trusted.max()) if trusted.numel() else 0}"
        )
    model.kinematics_table = KinematicsTable.from_meta(
        model.robot,
        tmeta,
        tensors["kinematics.values"].numpy().copy(),
        trusted.numpy().astype(bool),
    )
    return {"kinematics.values", "kinematics.trusted"}


def _check_digests(
    where: str,
    meta: Mapping[str, Any],
    tensors: Mapping[str, torch.Tensor],
    integrity: Mapping[str, Any] | None,
    warn_unsealed: bool,
) -> None:
    """The tensors' and the header's digests must be those recorded (``integrity``); a file
    without them is logged (``warn_unsealed``)."""
    if integrity is None:
        if warn_unsealed:
            log.warning(
                "%s was saved without content digests (by a ctcr-est that did not record them): "
                "it is checked for finite values and shapes only; "
                "learn.checkpoint.seal_checkpoint(path) records them",
                where,
            )
        return
    for part, got in (
        ("tensors", _tensor_digest(tensors)),
        ("metadata", _meta_digest(meta)),
    ):
        if got != integrity[part]:
            raise DataFileError(
                f"{where}: the {part} hash to sha256 {got[:16]}..., the header records "
                f"{integrity[part][:16]}...: the file was modified or corrupted after it "
                "was saved"
            )


def _short(value: Any, limit: int = 80) -> str:
    """``repr(value)``, cut to ``limit`` characters."""
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _check_dtypes(
    where: str, prefix: str, state: Mapping[str, torch.Tensor], wanted: Mapping[str, torch.Tensor]
) -> None:
    """Stored tensors must have the module's dtype (``load_state_dict`` would cast silently)."""
    for key, value in state.items():
        if key in wanted and value.dtype != wanted[key].dtype:
            raise DataFileError(
                f"{where}: tensor {prefix + key!r} is {value.dtype}, the architecture's dtype "
                f"is {wanted[key].dtype}"
            )


def _check_consistency(
    where: str,
    model: ForceModel,
    arch: Mapping[str, Any],
    tensors: Mapping[str, torch.Tensor],
    used: set[str],
) -> None:
    """Statistics shapes, counts and scales against the header's architecture."""
    d, P, n_out = model.net.n_inputs, model.n_profile, model.n_outputs
    if int(arch["n_outputs"]) != P:
        raise DataFileError(
            f"{where}: architecture n_outputs = {arch['n_outputs']!r}, but n_s * components = "
            f"{model.n_s} * {model.n_components} = {P}"
        )
    if model.kind == "ddca" and arch.get("n_cascades") != model.n_cascades:
        raise DataFileError(
            f"{where}: architecture n_cascades = {arch.get('n_cascades')!r}, the weights hold "
            f"{model.n_cascades} cascade(s)"
        )
    K = model.marker_layout.get("K", model.n_markers)
    if K != model.n_markers:
        raise DataFileError(
            f"{where}: marker_layout K = {K!r}, architecture n_markers = {model.n_markers}"
        )
    wanted = {
        "norm.x_mean": (d,),
        "norm.x_std": (d,),
        "norm.y_mean": (P,),
        "residual.mean": (n_out, P),
        "residual.cov": (n_out, P, P),
    }
    for name, shape in wanted.items():
        got = tuple(tensors[name].shape)
        if got != shape:
            raise DataFileError(
                f"{where}: tensor {name!r} has shape {got}, the architecture needs {shape}"
            )
    if not (model.norm.x_std > 0).all():
        raise DataFileError(
            f"{where}: tensor 'norm.x_std' holds {int((model.norm.x_std <= 0).sum())} value(s) "
            f"<= 0 (minimum {float(model.norm.x_std.min())!r})"
        )
    y_scale = model.norm.y_scale
    if not (math.isfinite(y_scale) and y_scale > 0):
        raise DataFileError(f"{where}: normalization y_scale = {y_scale!r}, must be finite and > 0")
    extra = sorted(set(tensors) - used)
    if extra:
        raise DataFileError(
            f"{where}: {len(extra)} tensor(s) the header does not describe, e.g. {extra[0]!r}"
        )


def _build(arch: Mapping[str, Any], network: NetworkOptions) -> DDCA | MLP:
    dtype = network.torch_dtype
    d, P = int(arch["n_inputs"]), int(arch["n_outputs"])
    hidden = [int(h) for h in arch["hidden_sizes"]]
    if arch["kind"] == "ddca":
        net = DDCA(d, P, network.hidden)
        linear = arch.get("linear_cascade")
        if linear is not None:
            net.append(LinearCascade(d, int(linear["n_geo"]), P).to(dtype))
        for h in hidden:
            c = Cascade(net.cascade_input_width(net.n_cascades), h, P).to(dtype)
            net.append(c)
        return net.to(dtype)
    if arch["kind"] == "mlp":
        if len(set(hidden)) != 1:
            raise ValueError(f"MLP hidden sizes must be equal, got {hidden}")
        return MLP(d, P, len(hidden), hidden[0]).to(dtype)
    raise ValueError(f"unknown architecture kind {arch['kind']!r}")
