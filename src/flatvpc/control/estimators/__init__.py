"""Estimators that correct the internal model from the measurement (offset-free IMC).

The paper's IMC drives its internal model by the commands alone: every kinematic error of
the robot (slip, radius, heading bias, a wrong initial heading) piles up in the model's
posture, and a disturbance ``d`` held constant over the horizon cannot absorb a posture
error that grows. An estimator closes that loop: each period it corrects the posture from
the image measurement and estimates the slow kinematic errors as states, and the
controller plans from the corrected posture (``EstimatingController``).

One interface (``base.Estimator``), one file per variant:

* ``ekf.py``: an extended Kalman filter on (x, y, theta, s_v, s_w, b_w), its arithmetic
  in ``ekf_kernels.py`` (compiled with the control step; the same code is the
  pure-Python path); the image point and, optionally, the floor heading are measured;
* none: the paper's IMC (``IMCOptions(estimator=EstimatorKind.NONE)``).

The choice is ``VPCConfig.imc.estimator`` (``[controller] estimator`` in a scenario).
"""

from flatvpc.control.estimators.base import EstimatingController, Estimator, build_estimator
from flatvpc.control.options import EstimatorKind, EstimatorNoise

__all__ = ["EstimatingController", "Estimator", "EstimatorKind", "EstimatorNoise",
           "build_estimator"]
