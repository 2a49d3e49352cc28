"""The linear response of the unloaded robot to a dictionary of Gaussians
(:func:`unloaded_response`, one implicit-function solve of the collocation Jacobian, its CasADi
function kept in :data:`RESPONSE_CACHE`) and the cold-start guess built on it
(:func:`linear_response_guess`)."""

from __future__ import annotations

from typing import Any

import casadi as ca
import numpy as np

from ctcr_est.configuration import Configuration
from ctcr_est.loads import GaussianLoads
from ctcr_est.robot import Robot
from solvers import LRUCache

from ..collocation import CollocationModel, CollocationOptions, get_model
from .nlp import remove_common_shift
from .options import InverseOptions, inverse_mesh

__all__ = [
    "RESPONSE_CACHE",
    "RESPONSE_CACHE_SIZE",
    "linear_response_guess",
    "unloaded_response",
]

RESPONSE_CACHE_SIZE = 256
"""Most response functions kept (one CasADi function per N = 1 model and grid size, smaller
than a model); the learned encodings ask for one per configuration topology."""

RESPONSE_CACHE: LRUCache[Any] = LRUCache(RESPONSE_CACHE_SIZE, "linear-response functions")
"""Response functions by (model key, grid size), least recently used evicted first."""


def unloaded_response(
    robot: Robot,
    q: Configuration,
    s_markers: np.ndarray,
    mus: np.ndarray,
    c: float,
    collocation: CollocationOptions | None = None,
) -> tuple[np.ndarray, np.ndarray, Any]:
    """Unloaded markers and their linear response to a dictionary of body-frame Gaussians.

    One unloaded collocation solve (the N = 1 model with a tip load, at zero load) and one
    implicit-function solve of its Jacobian inside CasADi.

    Parameters
    ----------
    robot : Robot
    q : Configuration
    s_markers : np.ndarray, shape (K,)
        Marker arc lengths (m), in ``(0, S]``.
    mus : np.ndarray, shape (G,)
        Dictionary centres (m), in ``(0, S)``.
    c : float
        Concentration of every dictionary Gaussian (1/m^2).
    collocation : CollocationOptions, optional
        The mesh (default :func:`inverse_mesh`).

    Returns
    -------
    p0 : np.ndarray, shape (K, 3)
        Unloaded marker positions (m).
    D : np.ndarray, shape (K, 3, 2, G)
        ``D[k, :, d, j]``: displacement of marker ``k`` (m, base frame) per unit amplitude
        (N/m) of the Gaussian at ``mus[j]`` along body direction ``d`` (0: d1, 1: d2).
    w : the unloaded collocation unknowns (a warm start for the N = 1 model).
    """
    mesh = collocation if collocation is not None else inverse_mesh()
    mus = np.asarray(mus, dtype=float)
    model = get_model(robot, q, 1, mesh, tip_load=True)
    S = robot.length(q)
    zero = GaussianLoads((0.0,), (0.0,), (0.5 * S,), (float(c),))
    sol0 = model.solve(q, zero)
    p0 = model.positions(sol0, s_markers)
    lay = model.layout
    pl = model.param_layout
    n_grid = mus.shape[0]
    response_fn = _response_fn(model, n_grid)
    A = model.interpolation_matrix(s_markers, sol0.params)  # (K, n_points)
    params = np.repeat(sol0.params[:, None], n_grid, axis=1)
    params[pl.mu, :] = mus
    params[pl.c, :] = float(c)
    dP = np.asarray(response_fn(sol0.w, sol0.params, params)).reshape(lay.n_points, 3, n_grid, 2)
    D = np.einsum("kp,pcjd->kcdj", A, dP) * model.equations.scales["length"]  # (K, 3, 2, grid)
    return p0, D, sol0.w


def linear_response_guess(
    robot: Robot, q: Configuration, y: np.ndarray, s: np.ndarray, mask: np.ndarray,
    n_loads: int, options: InverseOptions, n_grid: int = 24,
) -> tuple[GaussianLoads, np.ndarray]:  # fmt: skip
    """Peaks of the regularised linear-response profile: the cold-start guess.

    Returns the N-component guess and the unloaded collocation unknowns ``w`` of the N = 1 model.
    """
    S = robot.length(q)
    mus = np.linspace(options.mu_bounds[0], options.mu_bounds[1], n_grid) * S
    p0, D, w0 = unloaded_response(robot, q, s, mus, options.c, options.collocation)
    used = mask > 0
    Dm = D[used].reshape(-1, 2 * n_grid)
    r = y[used] - p0[used]
    if options.directions == "d1":
        Dm = D[used][:, :, 0, :].reshape(-1, n_grid)
    r = r.reshape(-1)
    if options.estimate_offset:  # profile the marker offset out
        ones = np.ones(int(used.sum()))
        r, Dm = remove_common_shift(r, ones), remove_common_shift(Dm, ones)
    # regularisation: noise-level ridge relative to the dictionary's scale
    scale = np.linalg.norm(Dm, ord=2)
    lam = (1e-3 * scale) ** 2
    coef = np.linalg.solve(Dm.T @ Dm + lam * np.eye(Dm.shape[1]), Dm.T @ r)
    if options.directions == "d1":
        amp = np.stack([coef, np.zeros(n_grid)], axis=1)
    else:
        amp = coef.reshape(2, n_grid).T
    # profile on a fine grid, then the N largest local maxima of |f|
    s_f = np.linspace(0.0, S, 400)
    G = np.exp(-options.c * (s_f[:, None] - mus[None, :]) ** 2)
    prof = G @ amp  # (400, 2)
    mag = np.linalg.norm(prof, axis=1)
    peaks = [i for i in range(1, len(mag) - 1) if mag[i] >= mag[i - 1] and mag[i] > mag[i + 1]]
    peaks.sort(key=lambda i: -mag[i])
    lo, hi = options.mu_bounds[0] * S, options.mu_bounds[1] * S
    chosen = [i for i in peaks if lo <= s_f[i] <= hi][:n_loads]
    centres = [float(s_f[i]) for i in chosen]
    while len(centres) < n_loads:  # fill with the largest gaps
        grid = np.sort(np.array(centres + [lo, hi]))
        gap = int(np.argmax(np.diff(grid)))
        centres.append(float(0.5 * (grid[gap] + grid[gap + 1])))
    centres_arr = np.sort(np.array(centres))
    # amplitudes: least-squares fit of the N-Gaussian mixture to the linear profile
    B = np.exp(-options.c * (s_f[:, None] - centres_arr[None, :]) ** 2)
    amps = np.linalg.lstsq(B, prof, rcond=None)[0]
    amps = np.clip(amps, -0.9 * options.amplitude_max, 0.9 * options.amplitude_max)
    guess = GaussianLoads(tuple(amps[:, 0]), tuple(amps[:, 1]), tuple(centres_arr),
                          (options.c,) * n_loads)  # fmt: skip
    return guess, w0


def _response_fn(model: CollocationModel, n_grid: int) -> Any:
    """Linear response of the unloaded robot (an N = 1 model) to unit loads on a grid.

    ``response(w, params, params_grid (P, n_grid)) -> dP/d(ax_j, ay_j)``, dense
    ``(3 n_points, 2 n_grid)``: the dimensionless position of every point (index ``3 j + coord``)
    per unit amplitude of a Gaussian at each grid column's ``mu``. The implicit-function solve
    ``dw = -(dg/dw)^-1 dg/da`` runs inside CasADi (sparse QR, symbolic analysis at build).
    """
    key = (model.key, n_grid)
    fn = RESPONSE_CACHE.get(key)
    if fn is None:
        eqs = model.equations
        pl = eqs.param_layout
        P_expr = ca.reshape(eqs.states[0:3, :], -1, 1)  # column-major: index 3 j + coord
        amps = ca.vertcat(eqs.params[pl.ax], eqs.params[pl.ay])
        state = ca.Function(
            "response_state",
            [eqs.w, eqs.params],
            [ca.jacobian(eqs.g, eqs.w), ca.jacobian(P_expr, eqs.w)],
        )
        load = ca.Function("response_load", [eqs.w, eqs.params], [ca.jacobian(eqs.g, amps)])
        w = ca.MX.sym("w", eqs.w.sparsity())
        prm = ca.MX.sym("params", eqs.params.sparsity())
        grid = ca.MX.sym("params_grid", eqs.params.numel(), n_grid)
        Gw, Pw = state(w, prm)
        Ga = load.map(n_grid)(w, grid)  # (nw, 2 n_grid): [ax_j, ay_j] per grid column
        dw = -ca.solve(Gw, ca.densify(Ga), "qr")
        fn = ca.Function("response", [w, prm, grid], [ca.densify(ca.mtimes(Pw, dw))])
        RESPONSE_CACHE.put(key, fn)
    return fn
