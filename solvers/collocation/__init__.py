"""CasADi direct-collocation forward model of a concentric tube robot.

The model is exactly the one of :mod:`solvers.shooting` (Rucker, Jones & Webster 2010 with
torsion, transmission-length base twist, free torsion at every tube's distal end, a body-frame
Gaussian-mixture force density ``f(s) = R(s) [fx, fy, 0]`` and a world-frame tip force and
moment). Here the boundary value problem is discretised by direct collocation and solved as one
sparse nonlinear system with Newton's method (CasADi ``rootfinder``).

Discretisation
--------------
* ``[0, S]`` is split into the robot's segments (:meth:`ctcr_est.Robot.segments`, cut at every
  transition point), each segment into ``intervals`` equal mesh intervals, so no discontinuity of
  the right-hand side lies inside an interval. Segments are meshed in normalised arc length; their
  lengths are parameters, so one built model serves every ``q`` of the same *topology* (which
  tubes are present and curved per segment).
* Each interval carries a collocation polynomial of degree ``d`` through its start point and ``d``
  collocation points (``"radau"``: the last one is the interval end, which is then the next
  interval's start; ``"legendre"``: interior points plus an explicit end node).
* The state at each point is dimensionless (length ``Ls = L_1``, stiffness ``K = sum_i E_i I_i``,
  force ``K / Ls^2``, moment ``K / Ls``)::

      x = [p (3), quaternion (4, w first), n (3), m (3), theta_2..theta_m (m-1), uz_1..uz_m (m)]

  ``R`` is obtained from the quaternion normalised by its squared norm, so it is orthonormal by
  construction; the quaternion's unit-norm defect is reported in ``SolveInfo.extra``.
* The base state is an expression of the ``5 + m`` base unknowns ``z = (n(0), (R(0)^T m(0))_xy,
  uz_1(0)..uz_m(0))``; the tip conditions ``n(S) = F_tip``, ``m(S) = M_tip``, ``uz_i(S) = 0``
  (i >= 2; theta_i and uz_i are frozen once tube i ended, so this is free torsion at its end)
  close the system. After a tube ends its ``theta`` and ``uz`` stay constant.

Unknown vector ``w`` (see :class:`CollocationLayout`)::

    w = [z, Y_{0,1..d}, (Y_1), Y_{1,1..d}, (Y_2), ...]     (Y_k only for "legendre")

where ``Y`` is the state without ``p``: the position does not feed back into the other
equations, so it is not an unknown but the collocation quadrature of the tangent ``R e3``
(exactly the value the collocation equation ``p' = R e3`` would give).

and the residual ``g(w, params)`` is ordered the same way (the collocation equations of interval
k next to its states, the tip conditions last, next to the last node), which keeps the Jacobian
banded. Parameters (SI units, see :class:`ParamLayout`)::

    params = [alpha (m), beta (m), segment lengths (n_seg), ax (N), ay (N), mu (N), c (N),
              F_tip (3), M_tip (3)]                      (the tip block only with tip_load=True)

Low-level use (the dataset generator, the inverse problem)::

    model = get_model(robot, q, n_loads=2)          # built once per key, then cached
    sol = model.solve(q, loads, tip_force, tip_moment, warm=None)
    markers = model.positions(sol, s_query)         # (k, 3) in m
    eqs = build_equations(robot, robot.topology(q), n_loads=2)   # SX residual + layout

Modules: ``options`` (:class:`CollocationOptions`), ``basis`` (nodes, derivative matrix,
quadrature, Lagrange weights), ``quaternion`` (quaternion <-> rotation matrix), ``equations``
(:func:`build_equations`, the layouts, the scales), ``model`` (:class:`CollocationModel`: guesses,
Newton, continuation, shooting fallback, outputs), ``build`` (the CasADi functions of a model),
``cache`` (:func:`get_model`, :data:`MODEL_CACHE`, :func:`solve_collocation`).
"""

from __future__ import annotations

from .basis import lagrange_weights
from .cache import MODEL_CACHE, MODEL_CACHE_SIZE, clear_cache, get_model, solve_collocation
from .equations import (
    CollocationEquations,
    CollocationLayout,
    ParamLayout,
    Topology,
    build_equations,
)
from .model import CollocationModel, CollocationSolution
from .options import CollocationOptions

__all__ = [
    "CollocationOptions",
    "CollocationLayout",
    "ParamLayout",
    "CollocationEquations",
    "CollocationSolution",
    "CollocationModel",
    "MODEL_CACHE",
    "MODEL_CACHE_SIZE",
    "Topology",
    "build_equations",
    "get_model",
    "lagrange_weights",
    "solve_collocation",
    "clear_cache",
]
