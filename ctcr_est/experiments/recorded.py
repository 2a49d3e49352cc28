"""Recorded data and the reality gap (the seed paper's Sec. III-B): reading a recorded set of
markers and point forces as training data (:func:`load_recorded`), simulating one with a
reality gap (:func:`simulate_recorded`), adapting a checkpoint to it with one more cascade
(:func:`adapt_checkpoint`, ``ctcr-est adapt``) and both in one experiment
(:func:`reality_gap_experiment`)."""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from .._io import atomic_savez
from ..dataset import generate_dataset
from ..errors import CheckpointMismatchError, ConfigurationError, DataFileError, MeasurementError
from ..robot import Robot, load_robot
from ..scenario import Scenario, load_scenario
from ..shape import body_to_world
from .evaluation import test_error
from .protocol import CALIBRATION_OFFSET

__all__ = [
    "load_recorded",
    "simulate_recorded",
    "AdaptResult",
    "adapt_checkpoint",
    "reality_gap_experiment",
]


def load_recorded(
    path: str | os.PathLike[str],
    *,
    robot: Robot,
    c: float = 1000.0,
    n_s: int = 50,
) -> Any:
    """Read a recorded set and turn its point forces into profiles (training data).

    The file is an ``.npz`` with ``markers (n, K, 3)`` (m, base frame), ``q (n, 2m)`` and the
    measured point forces ``forces`` at arc lengths ``s_forces (n, J)`` (m): either
    ``(n, J, 2)`` body-frame components (d1, d2) or ``(n, J, 3)`` world-frame vectors (N).
    Entries with a NaN arc length are unused force slots. Each point force ``F`` at ``s_j`` is
    represented by a Gaussian ``a exp(-c (s - s_j)^2)`` with the same resultant,
    ``a = F sqrt(c / pi)``, sampled on ``linspace(0, S, n_s)`` (the resultant is kept up to the
    part of the Gaussian beyond the base or the tip: about 1 % for a force 2.2 sigma = 50 mm
    from either end at c = 1000). World forces are turned into
    body components with the frames of the robot's modelled shape under the body-frame
    estimate (three fixed-point passes; the component along the backbone is dropped).

    Parameters
    ----------
    path : path
    robot : Robot
        Gives ``S`` and the frames for world forces.
    c : float
        Concentration of the Gaussians (1/m^2), the scenario's ``c``.
    n_s : int
        Profile samples.

    Returns
    -------
    learn.TrainingData
        ``f_body (n, n_s, 2)`` N/m.

    Raises
    ------
    DataFileError
        Missing file or keys.
    MeasurementError
        Shapes that do not fit, non-finite values, forces outside ``(0, S]``.
    """
    from learn import TrainingData

    p = Path(path)
    try:
        with np.load(p, allow_pickle=False) as z:
            arrays = {k: np.asarray(z[k], dtype=float) for k in z.files}
    except FileNotFoundError as err:
        raise DataFileError(f"recorded file {str(p)!r} does not exist") from err
    except (OSError, ValueError) as err:
        raise DataFileError(f"recorded file {str(p)!r} is not a readable .npz: {err}") from err
    for key in ("markers", "q", "forces", "s_forces"):
        if key not in arrays:
            raise DataFileError(f"recorded file {str(p)!r} lacks {key!r} (has {sorted(arrays)})")
    mk, q, F, sF = arrays["markers"], arrays["q"], arrays["forces"], arrays["s_forces"]
    if not (isinstance(c, (int, float)) and math.isfinite(c) and c > 0):
        raise ConfigurationError(f"c must be > 0 1/m^2, got {c!r}")
    n = mk.shape[0] if mk.ndim == 3 else -1
    if mk.ndim != 3 or mk.shape[2] != 3:
        raise MeasurementError(f"markers must have shape (n, K, 3), got {mk.shape}")
    if q.shape != (n, 2 * robot.n_tubes):
        raise MeasurementError(f"q must have shape ({n}, {2 * robot.n_tubes}), got {q.shape}")
    if F.ndim != 3 or F.shape[0] != n or F.shape[2] not in (2, 3):
        raise MeasurementError(f"forces must have shape ({n}, J, 2) or ({n}, J, 3), got {F.shape}")
    if sF.shape != F.shape[:2]:
        raise MeasurementError(f"s_forces must have shape {F.shape[:2]}, got {sF.shape}")
    used = np.isfinite(sF)
    if not np.isfinite(F[used]).all():
        raise MeasurementError("forces holds non-finite values where s_forces is given")
    scale = math.sqrt(c / math.pi)
    f_body = np.zeros((n, n_s, 2))
    for i in range(n):
        cfg = _configuration(q[i], robot.n_tubes)
        S = robot.length(cfg)
        s_grid = np.linspace(0.0, S, n_s)
        j = np.flatnonzero(used[i])
        s_j = sF[i, j]
        if np.any(s_j <= 0) or np.any(s_j > S + 1e-9):
            raise MeasurementError(f"s_forces[{i}] = {s_j.tolist()} must lie in (0, S = {S:.6g}] m")
        if F.shape[2] == 2:
            a = F[i, j] * scale
        else:
            a = _world_to_body(robot, cfg, F[i, j] * scale, s_j, c)
        w = np.exp(-c * (s_grid[:, None] - s_j[None, :]) ** 2)
        f_body[i] = w @ a
    return TrainingData(markers=mk, q=q, f_body=f_body, name=f"recorded {p.name}")


def _configuration(q: np.ndarray, m: int) -> Any:
    from ..configuration import Configuration

    return Configuration(alpha=tuple(float(v) for v in q[:m]), beta=tuple(float(v) for v in q[m:]))


def _world_to_body(
    robot: Robot, q: Any, a_world: np.ndarray, s_j: np.ndarray, c: float
) -> np.ndarray:
    """Body components (d1, d2) of world amplitude vectors at ``s_j`` (fixed point on the shape)."""
    from ..forward import solve_shape
    from ..loads import GaussianLoads

    S = robot.length(q)
    a = np.zeros((s_j.size, 2))
    for _ in range(3):
        mu = np.clip(s_j, 1e-6 * S, S * (1 - 1e-6))
        loads = GaussianLoads(ax=tuple(a[:, 0]), ay=tuple(a[:, 1]), mu=tuple(mu), c=(c,) * s_j.size)
        R = solve_shape(robot, q, loads).frames(s_j)  # (J, 3, 3), columns d1 d2 d3
        a = np.einsum("jik,ji->jk", R[:, :, :2], a_world)
    return a


def simulate_recorded(
    path: str | os.PathLike[str],
    *,
    robot: Robot | str = "paper_2tube",
    scenario: str = "scenario2",
    n: int = 78,
    n_peaks: int = 1,
    modulus_factor: float = 0.85,
    offset: Sequence[float] = CALIBRATION_OFFSET,
    marker_noise: float = 1e-4,
    seed: int = 78,
    frame: Literal["body", "world"] = "body",
    workers: int = 1,
) -> Path:
    """Write a simulated "recorded" set with a reality gap, in :func:`load_recorded`'s format.

    The "real" robot is ``robot`` with every tube's Young's modulus times ``modulus_factor``;
    every marker is shifted by the constant calibration ``offset`` (m) on top of
    ``marker_noise``; each Gaussian load of the scenario is reported as the point force of the
    same resultant, ``F = a sqrt(pi / c)`` at ``s = mu``.

    Parameters
    ----------
    path : path
        The ``.npz`` to write.
    robot : Robot or str
        The nominal robot.
    scenario : str
    n, n_peaks, seed : int
    modulus_factor : float
        ``E_real / E_nominal`` (> 0).
    offset : sequence of 3 float
        Calibration offset (m).
    marker_noise : float
        Marker noise standard deviation (m).
    frame : {"body", "world"}
        Record forces as body components (J, 2) or world vectors (J, 3).
    workers : int

    Returns
    -------
    Path
        The file written (also holding the clean ``f_body`` for reference).
    """
    nominal = robot if isinstance(robot, Robot) else load_robot(robot)
    if not (isinstance(modulus_factor, (int, float)) and modulus_factor > 0):
        raise ConfigurationError(f"modulus_factor must be > 0, got {modulus_factor!r}")
    off = np.asarray(offset, dtype=float)
    if off.shape != (3,) or not np.isfinite(off).all():
        raise ConfigurationError(f"offset must be 3 finite numbers (m), got {offset!r}")
    real = Robot(
        tubes=tuple(dataclasses.replace(t, E=t.E * modulus_factor) for t in nominal.tubes),
        name=f"{nominal.name}_E{modulus_factor:g}",
        source=f"{nominal.name} with E x {modulus_factor:g} (simulated reality gap)",
    )
    sc: Scenario = load_scenario(scenario)
    ds = generate_dataset(
        real,
        sc,
        n=n,
        seed=seed,
        n_peaks=n_peaks,
        marker_noise=marker_noise,
        workers=workers,
        progress=False,
    )
    loads = ds.loads  # (n, N, 4): ax, ay, mu, c
    F_body = loads[:, :, :2] * np.sqrt(math.pi / loads[:, :, 3:4])
    s_forces = loads[:, :, 2]
    if frame == "world":
        forces = np.zeros((len(ds), loads.shape[1], 3))
        from ..configuration import Configuration
        from ..forward import solve_shape
        from ..loads import GaussianLoads

        m = real.n_tubes
        for i in range(len(ds)):
            cfg = Configuration(alpha=tuple(ds.q[i, :m]), beta=tuple(ds.q[i, m:]))
            L = loads[i]
            shape = solve_shape(
                real,
                cfg,
                GaussianLoads(
                    ax=tuple(L[:, 0]), ay=tuple(L[:, 1]), mu=tuple(L[:, 2]), c=tuple(L[:, 3])
                ),
            )
            R = shape.frames(s_forces[i])
            forces[i] = body_to_world(R, F_body[i])
    elif frame == "body":
        forces = F_body
    else:
        raise ConfigurationError(f"frame must be 'body' or 'world', got {frame!r}")
    return atomic_savez(
        path,
        markers=ds.markers + off,
        q=ds.q,
        forces=forces,
        s_forces=s_forces,
        f_body=ds.f_body,
    )


@dataclass(frozen=True)
class AdaptResult:
    """What :func:`adapt_checkpoint` and :func:`reality_gap_experiment` produced.

    Attributes
    ----------
    model : learn.ForceModel
        The adapted model (one more cascade).
    checkpoint : Path or None
    n_adapt, n_test : int
        Samples used to adapt and held out.
    error_before, error_after : float or None
        Mean profile error (N/m) on the held-out samples before and after adapting (None when
        nothing was held out).
    sem_before, sem_after : float or None
        Their standard errors.
    """

    model: Any
    checkpoint: Path | None
    n_adapt: int
    n_test: int
    error_before: float | None
    error_after: float | None
    sem_before: float | None
    sem_after: float | None


def adapt_checkpoint(
    checkpoint: str | os.PathLike[str],
    recorded: str | os.PathLike[str],
    *,
    out: str | os.PathLike[str] | None = None,
    fraction: float = 0.4,
    seed: int = 0,
    c: float | None = None,
    training: Any = None,
    mode: Literal["transfer", "transfer_opt"] = "transfer",
) -> AdaptResult:
    """Add one cascade trained on part of a recorded set (the seed paper's Sec. III-B).

    The recorded data are taken to come from the checkpoint's robot (a reality gap is just
    different data); earlier cascades and the normalisation stay frozen (:func:`learn.adapt`).

    Parameters
    ----------
    checkpoint : path
        A DDCA checkpoint.
    recorded : path
        An ``.npz`` as read by :func:`load_recorded`.
    out : path, optional
        Where to write the adapted checkpoint.
    fraction : float
        Share of the recorded samples used to adapt (the seed's 40 %); the rest is held out and
        reported. 1.0 adapts on everything.
    seed : int
        Seeds the split and the training.
    c : float, optional
        Gaussian concentration for the point forces (default: the checkpoint's scenario ``c``,
        else 1000 1/m^2).
    training : learn.TrainingOptions, optional
    mode : {"transfer", "transfer_opt"}

    Returns
    -------
    AdaptResult
    """
    from learn import TrainingData, TrainingOptions, adapt, load_checkpoint, save_checkpoint

    if not (isinstance(fraction, (int, float)) and 0 < fraction <= 1):
        raise ConfigurationError(f"fraction must be in (0, 1], got {fraction!r}")
    model = load_checkpoint(checkpoint)
    if model.kind != "ddca":
        raise CheckpointMismatchError(
            f"checkpoint {str(checkpoint)!r} is an MLP; adapting needs a DDCA"
        )
    if c is None:
        cs = [d.get("c") for d in model.scenario.get("datasets", []) if d.get("c")]
        c = float(cs[0]) if cs else 1000.0
    data = load_recorded(recorded, robot=model.robot, c=c, n_s=model.n_s)
    if data.n_markers != model.n_markers:
        raise CheckpointMismatchError(
            f"recorded markers have K = {data.n_markers}, the checkpoint expects {model.n_markers}"
        )
    order = np.random.default_rng(seed).permutation(data.n)
    k = data.n if fraction == 1 else max(2, int(round(fraction * data.n)))
    if k > data.n - 1 and fraction < 1:
        k = data.n - 1

    def part(rows: np.ndarray, name: str) -> TrainingData:
        rows = np.sort(rows)
        return TrainingData(
            markers=data.markers[rows], q=data.q[rows], f_body=data.f_body[rows], name=name
        )

    fit = part(order[:k], "recorded (adapt)")
    held = part(order[k:], "recorded (held out)") if k < data.n else None
    training = training or TrainingOptions(seed=seed, num_threads=1, progress=False)
    before = test_error(model, held) if held is not None and held.n > 1 else None
    adapted = adapt(model, fit, training=training, mode=mode)
    after = test_error(adapted, held) if before is not None else None
    if before is not None and after is not None:
        adapted.training["adaptation"] = {
            "recorded": str(recorded),
            "n_adapt": fit.n,
            "n_test": held.n if held else 0,
            "error_before": before[0],
            "error_after": after[0],
        }
    path = save_checkpoint(adapted, out) if out is not None else None
    return AdaptResult(
        adapted,
        path,
        fit.n,
        0 if held is None else held.n,
        None if before is None else before[0],
        None if after is None else after[0],
        None if before is None else before[1],
        None if after is None else after[1],
    )


def reality_gap_experiment(
    checkpoint: str | os.PathLike[str],
    folder: str | os.PathLike[str],
    *,
    n: int = 78,
    fraction: float = 0.4,
    modulus_factor: float = 0.85,
    offset: Sequence[float] = CALIBRATION_OFFSET,
    marker_noise: float = 1e-4,
    seed: int = 78,
    frame: Literal["body", "world"] = "body",
) -> AdaptResult:
    """Simulate a recorded set with a reality gap and adapt ``checkpoint`` to it.

    Writes ``folder/recorded.npz`` (:func:`simulate_recorded`) and ``folder/adapted.safetensors``
    (:func:`adapt_checkpoint`, ``fraction`` of the samples).

    Returns
    -------
    AdaptResult
        Errors on the held-out ``1 - fraction`` before and after adapting.
    """
    from learn import read_checkpoint_metadata

    meta = read_checkpoint_metadata(checkpoint)
    robot = Robot.from_dict(meta["robot"]["config"], origin=str(checkpoint))
    ds_meta = (meta.get("scenario") or {}).get("datasets") or [{}]
    scenario = ds_meta[0].get("scenario") or "scenario2"
    folder = Path(folder)
    rec = simulate_recorded(
        folder / "recorded.npz",
        robot=robot,
        scenario=scenario,
        n=n,
        modulus_factor=modulus_factor,
        offset=offset,
        marker_noise=marker_noise,
        seed=seed,
        frame=frame,
    )
    return adapt_checkpoint(
        checkpoint, rec, out=folder / "adapted.safetensors", fraction=fraction, seed=seed
    )
