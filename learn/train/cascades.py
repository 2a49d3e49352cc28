"""Growing a DDCA: ReLU cascades trained one after another and kept while they lower the
validation error (:func:`grow_cascades`), and the closed-form linear first cascade
(:func:`fit_linear_cascade`)."""

from __future__ import annotations

import logging
from typing import Any, Literal

import numpy as np
import torch

from ..features import NEEDS_REFERENCE
from ..models.networks import DDCA, LinearCascade
from ..models.normalization import Normalization
from ..options import NetworkOptions, TrainingOptions
from .loop import fit_module, validation_errors
from .metrics import mean_profile_error, mean_profile_rms
from .splits import Split

__all__ = ["LINEAR_PENALTIES", "Mode", "fit_linear_cascade", "grow_cascades", "n_geometry_features"]

log = logging.getLogger(__name__)

Mode = Literal["single", "transfer", "transfer_opt"]


def grow_cascades(
    net: DDCA,
    splits: list[Split],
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
        prev = validation_errors(net, split, norm, n_s)[0] if net.n_cascades else None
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

                def fresh(split: Split = split, rng: np.random.Generator = rng) -> torch.Tensor:
                    xa = split.augmented(norm, rng)
                    assert xa is not None
                    with torch.no_grad():
                        return net.cascade_inputs(xa)

            h = fit_module(
                cascade, in_tr, split.ty_tr, in_va, split.ty_va, training, gen, desc, fresh
            )
            net.append(cascade)
            err, rms = validation_errors(net, split, norm, n_s)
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
    splits: list[Split], norm: Normalization, n_geo: int, n_s: int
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
        err = mean_profile_error(pred, target)
        if best is None or err < best[0]:
            best = (err, mean_profile_rms(pred, target), t, W)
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
