"""Motion capture in: marker files, segments from markers, truth and virtual sensors for a session.

- :mod:`.readers`: Vicon Nexus CSV, TRC, C3D (optional ``c3d`` package) to :class:`MarkerData` (m).
- :mod:`.segments`: cluster poses (Kabsch), carried landmarks, SCoRE joint centre, SARA hinge axis.
- :mod:`.convert`: a trial's joints in the shoulder frame S (left arms mirrored), the import report.
- :mod:`.virtual`: virtual IMU and camera on the real motion: a complete session, or the motion
  rendered as the camera's video (:func:`virtual_video`).
- :mod:`.importer`: ``armtrack import-mocap``.
"""

from .convert import UE_ADL_MAP, MarkerMap, MocapTrial, arc_distance, flexion_angle, import_trial
from .importer import import_to_session
from .readers import (
    MarkerData,
    MocapError,
    read_c3d,
    read_markers,
    read_trc,
    read_vicon_csv,
    write_c3d,
    write_trc,
)
from .virtual import FLEXION_AXES, VirtualSensors, VirtualVideo, virtual_session, virtual_video

__all__ = [
    "MarkerData",
    "MocapError",
    "read_markers",
    "read_vicon_csv",
    "read_trc",
    "read_c3d",
    "write_trc",
    "write_c3d",
    "MarkerMap",
    "UE_ADL_MAP",
    "MocapTrial",
    "import_trial",
    "arc_distance",
    "flexion_angle",
    "VirtualSensors",
    "FLEXION_AXES",
    "virtual_session",
    "VirtualVideo",
    "virtual_video",
    "import_to_session",
]
