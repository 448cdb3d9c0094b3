"""slamcore: the pure math of zslam (no I/O, no clocks, no Zenoh, no global state).

Frames and units: a planar world frame, SI units (metres, seconds), angles in radians wrapped
to (-pi, pi]. The robot pose is [x, y, theta]; landmarks are points [mx, my] in the world frame.
"""

from slamcore.angles import wrap_angle
from slamcore.ekf import EkfSlam, FilterConfig, Observation, UpdateResult
from slamcore.models import (
    inverse_observation,
    motion,
    motion_jacobians,
    observe,
    observe_jacobians,
    process_noise,
)

__all__ = [
    "EkfSlam",
    "FilterConfig",
    "Observation",
    "UpdateResult",
    "inverse_observation",
    "motion",
    "motion_jacobians",
    "observe",
    "observe_jacobians",
    "process_noise",
    "wrap_angle",
]
