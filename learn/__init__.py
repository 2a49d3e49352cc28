"""Learned inverse models (torch): the DDCA cascade and the MLP baseline.

Depends only on the domain types of :mod:`ctcr_est`; filled in by the learning work (issue #5).
"""

__all__: list[str] = []
