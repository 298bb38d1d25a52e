"""Model layer: the unicycle (eq. 1), the camera (eq. 2-3, 11-12), the global model
(eq. 4-5) and the differential flatness of robot + camera (eq. 10-20)."""

from flatvpc.models.camera import Camera, Intrinsics
from flatvpc.models.flatness import Direction, FlatSingularityError
from flatvpc.models.global_model import GlobalModel, Rollout

__all__ = ["Camera", "Direction", "FlatSingularityError", "GlobalModel", "Intrinsics", "Rollout"]
