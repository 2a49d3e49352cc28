"""Per-sample uncertainty of a learned force profile: a variance head.

A trained :class:`~learn.models.ForceModel` predicts the mean profile. Many inputs carry little
information (a retracted, stiff robot; a narrow load of under 1 N/m that moves the markers by
less than their noise), so the estimate must also say how sure it is, per sample and per
profile point. The :class:`UncertaintyHead` is a one-hidden-layer ReLU network on the same
standardised inputs as the mean network, followed by the mean network's own (standardised)
profile, that outputs ``log sigma`` for every entry of the flat profile ``[f_1(s_0), f_2(s_0),
f_1(s_1), ...]`` (N/m): the predicted load tells the head how large the error is likely to be
(more and larger loads, larger errors), which the markers alone show only indirectly. It is fitted by
:func:`fit_uncertainty` with the Gaussian likelihood of the mean model's residuals (the mean
network is frozen), then **calibrated**: one factor ``scale`` multiplies every sigma so that
68.3 % of the residuals on calibration data (held out from the head's fit) lie within
``+-1 sigma``; the ``+-2 sigma`` coverage is then a check, not a fit.

The head costs one small matrix product per sample (about 20k multiply-adds for 56 inputs,
128 hidden units and 100 outputs), so the estimate and its band come at learned speed.
"""

from __future__ import annotations

import logging
import math
from typing import Any

import numpy as np
import torch
from torch import nn

from ctcr_est.errors import ConfigurationError

__all__ = ["UncertaintyHead", "coverage", "fit_uncertainty", "head_inputs"]

log = logging.getLogger(__name__)

ONE_SIGMA = math.erf(1.0 / math.sqrt(2.0))
"""Probability mass of a Gaussian within +-1 sigma (0.6827)."""


class UncertaintyHead(nn.Module):
    """``log sigma`` (N/m) of every profile entry from the standardised network inputs.

    Parameters
    ----------
    n_inputs : int
        Width of the head's input: the mean network's standardised input followed by its
        standardised output (``d + P``).
    n_outputs : int
        Flat profile width ``P`` (100 for the body profile).
    hidden : int
        Hidden ReLU units.

    Attributes
    ----------
    scale : torch.Tensor, shape ()
        Calibration factor applied to every sigma (buffer, saved with the weights).
    """

    scale: torch.Tensor  # a buffer (registered in __init__): the calibration factor

    def __init__(self, n_inputs: int, n_outputs: int, hidden: int = 128) -> None:
        super().__init__()
        self.hidden = nn.Linear(int(n_inputs), int(hidden))
        self.out = nn.Linear(int(hidden), int(n_outputs))
        self.register_buffer("scale", torch.ones((), dtype=torch.float64))

    @property
    def n_inputs(self) -> int:
        """Input width."""
        return self.hidden.in_features

    @property
    def n_hidden(self) -> int:
        """Hidden units."""
        return self.hidden.out_features

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Uncalibrated ``log sigma``, shape (n, P)."""
        return self.out(torch.relu(self.hidden(x)))

    def sigma(self, x: torch.Tensor) -> torch.Tensor:
        """Calibrated sigma (N/m), shape (n, P)."""
        return torch.exp(self.forward(x).clamp(-30.0, 30.0)) * self.scale.to(x.dtype)


def coverage(residual: np.ndarray, sigma: np.ndarray, k: float) -> float:
    """Fraction of entries with ``|residual| <= k sigma``."""
    return float(np.mean(np.abs(residual) <= k * sigma))


def head_inputs(model: Any, x: np.ndarray) -> np.ndarray:
    """The head's input for standardised network inputs ``x (n, d)``: ``[x, z]`` with ``z``
    the deepest output in standardised units, shape (n, d + P)."""
    return np.concatenate([x, _deepest(model, x)], axis=1)


def _deepest(model: Any, x: np.ndarray) -> np.ndarray:
    """The mean network's deepest output (standardised units), shape (n, P), in batches."""
    out = []
    with torch.inference_mode():
        for start in range(0, x.shape[0], 65536):
            xb = torch.from_numpy(x[start : start + 65536]).to(
                model.device, model.network.torch_dtype
            )
            z = model.net(xb)
            out.append((z[-1] if z.ndim == 3 else z).cpu().numpy().astype(x.dtype))
    return np.concatenate(out)


def _residuals(model: Any, data: Any) -> tuple[np.ndarray, np.ndarray]:
    """Head inputs (n, d + P) and mean-model residuals (n, P) of a TrainingData: one encoding
    and one network pass."""
    x = model.encode(data.markers, data.q, data.unloaded)
    z = _deepest(model, x)
    pred = model.norm.y_inverse(z.astype(float))
    target = data.target(model.network.target_frame)
    r = target.reshape(target.shape[0], -1) - pred
    return np.concatenate([x, z], axis=1), r


def fit_uncertainty(
    model: Any,
    data: Any,
    calibration: Any = None,
    *,
    hidden: int = 128,
    max_epochs: int = 60,
    batch_size: int = 512,
    learning_rate: float = 1e-3,
    validation_fraction: float = 0.1,
    n_iter_no_change: int = 6,
    seed: int = 0,
    progress: bool = False,
) -> dict[str, Any]:
    """Fit and calibrate ``model.uncertainty`` (in place); the mean network is not changed.

    Parameters
    ----------
    model : ForceModel
        A trained model (DDCA or MLP); its deepest output is the mean.
    data : TrainingData or sequence of TrainingData
        Samples for the head's likelihood fit (the training data are fine: the head learns
        where the mean model is unsure, and the calibration corrects the overall level).
    calibration : TrainingData or sequence of TrainingData, optional
        Held-out samples on which the scale is set (68.3 % within +-1 sigma). Default: the
        head's own validation split.
    hidden, max_epochs, batch_size, learning_rate, validation_fraction, n_iter_no_change, seed
        The head and its Adam fit (early stopping on the validation likelihood).
    progress : bool
        Show a progress bar over the epochs.

    Returns
    -------
    dict
        ``{"hidden", "scale", "epochs", "n_fit", "n_calibration", "coverage_1sigma",
        "coverage_2sigma", "mean_sigma"}`` on the calibration samples; also stored in
        ``model.uncertainty_info``.
    """
    from .train import TrainingData

    parts = [data] if isinstance(data, TrainingData) else list(data)
    if not parts:
        raise ConfigurationError("fit_uncertainty needs at least one dataset")
    x, r = _stacked_residuals(model, parts)
    n = x.shape[0]
    gen = torch.Generator().manual_seed(int(seed))
    perm = torch.randperm(n, generator=gen).numpy()
    n_va = min(max(1, int(round(validation_fraction * n))), n - 1)
    va, tr = perm[:n_va], perm[n_va:]
    dtype = model.network.torch_dtype
    head = UncertaintyHead(x.shape[1], r.shape[1], hidden).to(dtype)
    with torch.no_grad():
        head.out.weight.mul_(0.1)
        head.out.bias.copy_(torch.from_numpy(np.log(r[tr].std(axis=0) + 1e-9)).to(dtype))
    train = (torch.from_numpy(x[tr]).to(dtype), torch.from_numpy(r[tr]).to(dtype))
    valid = (torch.from_numpy(x[va]).to(dtype), torch.from_numpy(r[va]).to(dtype))
    n_epochs = _fit_head(head, train, valid, gen, max_epochs=max_epochs, batch_size=batch_size,
                         learning_rate=learning_rate, n_iter_no_change=n_iter_no_change,
                         progress=progress)  # fmt: skip
    # calibration: one factor so that 68.3 % of held-out residuals lie within +-1 sigma
    if calibration is None:
        xc, rc = x[va], r[va]
    else:
        cparts = [calibration] if isinstance(calibration, TrainingData) else list(calibration)
        xc, rc = _stacked_residuals(model, cparts)
    scale, sig = _calibrate(head, xc, rc, dtype)
    info = {
        "hidden": int(hidden),
        "scale": scale,
        "epochs": int(n_epochs),
        "n_fit": int(tr.shape[0]),
        "n_calibration": int(xc.shape[0]),
        "calibration": "held-out data" if calibration is not None else "validation split",
        "coverage_1sigma": coverage(rc, sig, 1.0),
        "coverage_2sigma": coverage(rc, sig, 2.0),
        "mean_sigma": float(sig.mean()),
    }
    log.info(
        "uncertainty head: %d epochs, scale %.3f, calibration coverage 1 sigma %.3f, "
        "2 sigma %.3f", n_epochs, scale, info["coverage_1sigma"], info["coverage_2sigma"],
    )  # fmt: skip
    model.uncertainty = head
    model.uncertainty_info = info
    return info


def _stacked_residuals(model: Any, parts: list[Any]) -> tuple[np.ndarray, np.ndarray]:
    """Head inputs (n, d + P) and mean-model residuals (n, P) of several TrainingData, stacked."""
    xs, rs = zip(*(_residuals(model, d) for d in parts), strict=True)
    return np.concatenate(xs), np.concatenate(rs)


def _nll(head: UncertaintyHead, xb: torch.Tensor, rb: torch.Tensor) -> torch.Tensor:
    """Mean Gaussian negative log-likelihood of residuals ``rb`` under the head's sigma
    (constant terms left out)."""
    log_s = head(xb)
    return (log_s + 0.5 * (rb * torch.exp(-log_s)) ** 2).mean()


def _fit_head(
    head: UncertaintyHead,
    train: tuple[torch.Tensor, torch.Tensor],
    valid: tuple[torch.Tensor, torch.Tensor],
    gen: torch.Generator,
    *,
    max_epochs: int,
    batch_size: int,
    learning_rate: float,
    n_iter_no_change: int,
    progress: bool,
) -> int:
    """Adam on the likelihood of the ``(inputs, residuals)`` of ``train``, mini-batches drawn
    with ``gen``, early stopping on ``valid``; the head keeps the best validation weights and
    ends in eval mode. Returns the epochs run."""
    xt, rt = train
    xv, rv = valid
    opt = torch.optim.Adam(head.parameters(), lr=learning_rate)
    best, best_state, stale, n_epochs = math.inf, None, 0, 0
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=max_epochs, desc="uncertainty head", unit="epoch")
    for epoch in range(1, max_epochs + 1):
        n_epochs = epoch
        head.train()
        order = torch.randperm(xt.shape[0], generator=gen)
        for start in range(0, xt.shape[0], batch_size):
            idx = order[start : start + batch_size]
            opt.zero_grad()
            loss = _nll(head, xt[idx], rt[idx])
            loss.backward()
            opt.step()
        head.eval()
        with torch.no_grad():
            val = float(_nll(head, xv, rv))
        if bar is not None:
            bar.update(1)
            bar.set_postfix(nll=f"{val:.4f}")
        if val < best - 1e-4:
            best, stale = val, 0
            best_state = {k: v.detach().clone() for k, v in head.state_dict().items()}
        else:
            stale += 1
            if stale >= n_iter_no_change:
                break
    if bar is not None:
        bar.close()
    if best_state is not None:
        head.load_state_dict(best_state)
    head.eval()
    return n_epochs


def _calibrate(
    head: UncertaintyHead, xc: np.ndarray, rc: np.ndarray, dtype: torch.dtype
) -> tuple[float, np.ndarray]:
    """Set ``head.scale`` so that 68.3 % of the residuals ``rc`` lie within +-1 sigma; returns
    the scale and the calibrated sigma (N/m) of the inputs ``xc``."""
    with torch.no_grad():
        sig = torch.exp(head(torch.from_numpy(xc).to(dtype))).double().numpy()
    scale = float(np.quantile(np.abs(rc) / sig, ONE_SIGMA))
    head.scale.fill_(scale)
    return scale, sig * scale


def head_arrays(head: UncertaintyHead, dtype: Any) -> tuple[np.ndarray, ...]:
    """``(W1 (d, h), b1 (h,), W2 (h, P), b2 (P,), scale)`` as numpy arrays for fast paths."""

    def arr(t: torch.Tensor) -> np.ndarray:
        return np.ascontiguousarray(t.detach().cpu().numpy().astype(dtype))

    return (
        arr(head.hidden.weight.T),
        arr(head.hidden.bias),
        arr(head.out.weight.T),
        arr(head.out.bias),
        np.asarray(float(head.scale), dtype=dtype),
    )
