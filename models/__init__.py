"""Pure, differentiable maths of armtrack in JAX: rotations, the 4-DOF arm, the camera, geometry.

Nothing here reads files, opens devices or prints.
"""

from . import arm as arm
from . import camera as camera
from . import geometry as geometry
from . import so3 as so3
from .arm import ArmGeometry as ArmGeometry
from .camera import PinholeCamera as PinholeCamera
