"""The one exception type users see: a message that says what is wrong and what to do."""

from __future__ import annotations


class CrowdlensError(Exception):
    """A user-facing error: the message is one line saying what is wrong and what to do.

    The CLI prints it as ``crowdlens: error: <message>`` and exits with code 2, without a
    traceback; library callers catch it like any exception.
    """
