"""Semantic array types, in one place (the units and frames are in the names).

They are all ``NDArray[np.float64]`` to the type checker; the alias says what an array
holds and its shape, the way the paper's symbols do.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

#: Any float array.
FloatArray = NDArray[np.float64]
#: (2,) an image point (u, v) in px.
Px2 = NDArray[np.float64]
#: (N, 2) image points in px, one per row.
PxN2 = NDArray[np.float64]
#: (2,) or (N, 2) floor points (x, y) in m, in the floor frame.
XyM = NDArray[np.float64]
#: (3,) a unicycle posture (x_m, y_m, theta_rad) on the floor.
Posture = NDArray[np.float64]
#: (2,) a command (v_mps, w_radps); (N, 2) a sequence of them.
Command = NDArray[np.float64]
#: (n,) a controller's decision vector (2 Nc entries: the free moves).
Theta = NDArray[np.float64]
#: (..., n) derivatives with respect to the decision vector, ``n`` on the last axis.
Jacobian = NDArray[np.float64]
#: (2, 2) a symmetric positive-definite weight.
Weight2 = NDArray[np.float64]
#: integer codes (e.g. the kinds of the compiled step's forbidden areas)
IntArray = NDArray[np.int64]
Int32Array = NDArray[np.int32]  # C int buffers (DAQP's sense flags)
