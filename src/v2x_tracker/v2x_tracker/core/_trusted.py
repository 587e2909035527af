"""Construction of already-valid frozen dataclasses without their ``__init__`` (hot path).

The shared types validate every array at construction (copy, shape, finiteness, symmetry),
which is right for external input and costs tens of microseconds per exchange for results the
tracker computed itself. :func:`trusted` sets the fields directly; the caller guarantees what
``__init__``/``__post_init__`` would have checked and gives every field.
"""

from __future__ import annotations

import cmath
from typing import Any, TypeVar

import numpy as np
import numpy.typing as npt

_T = TypeVar("_T")


def trusted(cls: type[_T], **values: Any) -> _T:
    """An instance of the (non-slotted) frozen dataclass ``cls`` with the given field values."""
    obj = object.__new__(cls)
    obj.__dict__.update(values)
    return obj


def frozen(arr: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """A read-only float64 copy (what the shared types store)."""
    out = np.array(arr, dtype=np.float64)
    out.setflags(write=False)
    return out


def all_finite(*arrays: npt.NDArray[Any]) -> bool:
    """Every entry of every array finite: a finite sum implies finite entries (a non-finite or
    overflowing sum returns False and sends the caller to the validating path, which decides)."""
    # (small arrays: the Python sum of the entries is cheaper than any numpy reduction)
    return all(cmath.isfinite(sum(a.ravel().tolist())) for a in arrays)
