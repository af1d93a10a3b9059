"""What a session reader raises, and the bad-row policies."""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:  # the models (JAX) load when a session's geometry or camera model is asked for
    pass


class SessionError(ValueError):
    """Malformed session input. The message is one line: file, line or field, what was expected."""


class BadRowError(SessionError):
    """A defect of one data row (a cell that is empty, not a number or not finite, a wrong cell
    count, a repeated or backward time, a duplicated row): what ``on_bad_rows="drop"`` skips."""


BAD_ROW_POLICIES = ("error", "drop")
