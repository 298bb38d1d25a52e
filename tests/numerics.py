"""Independent numerical checks shared by the tests."""

from __future__ import annotations

import numpy as np


def fd_jacobian(f, x, eps=1e-6):
    """Central finite differences of ``f`` at ``x``: shape f(x).shape + (x.size,)."""
    x = np.asarray(x, float)
    cols = []
    for i in range(x.size):
        d = np.zeros_like(x)
        d[i] = eps
        cols.append((np.asarray(f(x + d)) - np.asarray(f(x - d))) / (2 * eps))
    return np.stack(cols, axis=-1)
