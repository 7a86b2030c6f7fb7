"""The serial arm from ArUco markers (SPEC section 4): DH kinematics, ``robot.yaml``, a marker-scene
renderer, detection, per-marker PnP, and joint angles by a kinematic-chain fit.

Public entry points::

    from poseflex_classic.markers import Robot, default_robot, read_robot, write_robot
    from poseflex_classic.markers import ChainEstimator, PerMarkerEstimator, MarkerFrame

Modules: ``dh`` (standard DH forward kinematics), ``robot`` (the model and its file),
``render`` (the simulator's ray caster), ``detect`` (ArUco detection), ``pnp`` (IPPE + LM per
marker), ``permarker`` (the paper's relative-rotation method), ``chain`` (the chain fit),
``estimator`` (the registry's classes), ``dataset`` (folders and CSV files), ``metrics`` and
``bench``.
"""

from .estimator import ChainEstimator, MarkerFrame, MarkerResult, PerMarkerEstimator
from .robot import MarkerSpec, Robot, default_robot, read_robot, write_robot

__all__ = [
    "ChainEstimator",
    "MarkerFrame",
    "MarkerResult",
    "MarkerSpec",
    "PerMarkerEstimator",
    "Robot",
    "default_robot",
    "read_robot",
    "write_robot",
]
