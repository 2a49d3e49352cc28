"""The torch networks, on standardised flat tensors: the DDCA cascade and the MLP baseline.

DDCA (the seed paper's Sec. II-D): cascade ``n`` (``n = 1..N``, a :class:`Cascade`) is one hidden
layer of ReLU units fed with ``(x, z_1, ..., z_{n-1})``, the standardised input and the
standardised predictions of the earlier cascades; every cascade is trained to the target profile
and frozen afterwards, and :meth:`DDCA.forward` returns every cascade's prediction, shape
``(N, batch, P)``. Optionally (``NetworkOptions(linear_cascade=True)``) the first cascade is a
:class:`LinearCascade`, a closed-form ridge regression on the input and its marker x
configuration products. :class:`MLP` is the baseline of ``depth`` ReLU layers.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from ctcr_est.errors import ConfigurationError

__all__ = ["DDCA", "MLP", "Cascade", "LinearCascade", "glorot_init_", "weight_matrices"]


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
    regression (:func:`learn.train.cascades.fit_linear_cascade`), never by gradient steps.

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
