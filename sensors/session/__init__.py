"""Read, validate and write the session folder of the architecture's contract.

A session folder holds ``session.json``, ``imu.csv``, ``camera.csv`` and/or a video, and optionally
``truth.csv``. Readers reject malformed input with a :class:`SessionError` whose one-line message
names the file, the line or field, and what was expected; they never guess. Unknown extra columns and
JSON fields are kept verbatim and written back unchanged. Writers replace each file atomically
(write to a temporary file in the same folder, then rename), so a failed write never leaves a
half-written file behind and never destroys the previous one.
"""

from sensors.session.errors import BAD_ROW_POLICIES as BAD_ROW_POLICIES
from sensors.session.errors import BadRowError as BadRowError
from sensors.session.errors import SessionError as SessionError
from sensors.session.folder import Session as Session
from sensors.session.folder import SessionClock as SessionClock
from sensors.session.folder import read_session as read_session
from sensors.session.folder import update_session_json as update_session_json
from sensors.session.folder import write_session as write_session
from sensors.session.meta import FORMAT as FORMAT
from sensors.session.meta import SETUP_FIELDS as SETUP_FIELDS
from sensors.session.meta import read_json as read_json
from sensors.session.meta import validate_meta as validate_meta
from sensors.session.tables import CAMERA_SCHEMA as CAMERA_SCHEMA
from sensors.session.tables import IMU_SCHEMA as IMU_SCHEMA
from sensors.session.tables import RAW_IMU_SCHEMA as RAW_IMU_SCHEMA
from sensors.session.tables import TRUTH_SCHEMA as TRUTH_SCHEMA
from sensors.session.tables import Schema as Schema
from sensors.session.tables import Table as Table
from sensors.session.tables import atomic_write_text as atomic_write_text
from sensors.session.tables import camera_table as camera_table
from sensors.session.tables import describe_dropped as describe_dropped
from sensors.session.tables import read_table as read_table
from sensors.session.tables import write_table as write_table

__all__ = [
    "FORMAT",
    "SessionError",
    "BadRowError",
    "BAD_ROW_POLICIES",
    "Table",
    "Session",
    "IMU_SCHEMA",
    "CAMERA_SCHEMA",
    "TRUTH_SCHEMA",
    "read_session",
    "read_json",
    "write_session",
    "read_table",
    "write_table",
    "atomic_write_text",
    "validate_meta",
    "camera_table",
    "SETUP_FIELDS",
    "update_session_json",
    "describe_dropped",
    "SessionClock",
]
