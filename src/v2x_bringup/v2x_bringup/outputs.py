"""What every file the bring-up tools write shares: JSON with plain values.

:func:`jsonable` turns numpy scalars and arrays into plain Python and non-finite floats into
``None`` (JSON has no NaN), for the summaries of ``v2x-score``, ``v2x-study``, ``v2x-sweep``
and ``v2x-map``.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np


def jsonable(value: Any) -> Any:
    """``value`` with numpy scalars and arrays as plain Python and non-finite floats as None
    (JSON has no NaN); used for every JSON the bring-up tools write."""
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return jsonable(value.tolist())
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(float(value)) else None
    if isinstance(value, (np.integer, np.bool_)):
        return value.item()
    return value
