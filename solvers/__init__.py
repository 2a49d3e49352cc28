"""Numerical solvers for ctcr-est: the forward models (shooting reference, collocation) and the
inverse problems. They depend only on the domain types of :mod:`ctcr_est`."""

__all__ = ["baseline", "collocation", "inverse", "shooting"]
