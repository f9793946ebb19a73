"""Warp kernels and @wp.func helpers of warpfdem, generic over the float type.

`kernels_for(wp.float32)` and `kernels_for(wp.float64)` build the same source for each
precision (one code path, compiled twice).
"""

import functools
import types

import warp as wp

from .cst import make_cst
from .fields import make_fields
from .joints import make_joints
from .step import make_step


@functools.lru_cache(maxsize=None)
def kernels_for(scalar) -> types.SimpleNamespace:
    """All kernels for wp.float32 or wp.float64 (created once per type)."""
    if scalar not in (wp.float32, wp.float64):
        raise ValueError(f"unsupported scalar type {scalar}")
    return types.SimpleNamespace(
        cst=make_cst(scalar), joints=make_joints(scalar), step=make_step(scalar), fields=make_fields(scalar)
    )
