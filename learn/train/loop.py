"""The optimisation of one network or cascade, and what the validation split says about it.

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
shuffling, and on CPU deterministic algorithms are switched on for the duration of the call
(:func:`torch_context`), so two runs with the same options give bit-identical weights.
"""

from __future__ import annotations

import contextlib
import copy
import math
import sys
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from ctcr_est.errors import ConfigurationError, CtcrError

from ..models.networks import DDCA, MLP, weight_matrices
from ..models.normalization import Normalization
from ..options import TrainingOptions
from .metrics import mean_profile_error, mean_profile_rms
from .splits import Split

__all__ = [
    "TrainingDivergedError",
    "fit_module",
    "residual_stats",
    "torch_context",
    "validation_errors",
]


class TrainingDivergedError(CtcrError):
    """The training loss became non-finite (lower ``training.learning_rate``)."""


@contextlib.contextmanager
def torch_context(opts: TrainingOptions) -> Iterator[torch.device]:
    """The training device for ``opts.device``, with ``opts.num_threads`` torch threads and, on
    the CPU, deterministic algorithms for the duration of the block (both restored after)."""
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


def fit_module(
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


def validation_errors(
    net: DDCA | MLP, split: Split, norm: Normalization, n_s: int
) -> tuple[float, float]:
    """Profile error and RMS (N/m) of the last output on the split's validation part."""
    assert split.tx_va is not None  # set by to_tensors (internal invariant)
    pred = _outputs_nm(net, split.tx_va, norm)[-1].reshape(split.y_va.shape[0], n_s, -1)
    target = split.y_va.reshape(pred.shape)
    return mean_profile_error(pred, target), mean_profile_rms(pred, target)


def residual_stats(
    net: DDCA | MLP, split: Split, norm: Normalization
) -> tuple[np.ndarray, np.ndarray]:
    """Mean ``(n_out, P)`` and covariance ``(n_out, P, P)`` (ddof 1) of every output's residual
    ``prediction - target`` (N/m) on the split's validation part."""
    assert split.tx_va is not None
    r = _outputs_nm(net, split.tx_va, norm) - split.y_va[None]  # (n_out, n_va, P)
    mean = r.mean(axis=1)
    if r.shape[1] > 1:
        cov = np.stack([np.cov(ri, rowvar=False, ddof=1) for ri in r])
    else:
        cov = np.zeros((r.shape[0], r.shape[2], r.shape[2]))
    return mean, cov
