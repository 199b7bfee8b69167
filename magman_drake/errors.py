"""The one base of every error that is the user's input or situation, not a bug.

The ``magman`` command reports a :class:`MagmanError` as one line, ``magman: error:
FILE: FIELD: message``, with exit status 2 and no traceback; anything else is a bug
and keeps its traceback.  It derives from ``ValueError`` so that callers that
caught the module-specific errors as ``ValueError`` keep working.
"""

from __future__ import annotations


class MagmanError(ValueError):
    """An error to report to the user as one line (file, field, message)."""
