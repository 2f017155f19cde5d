"""The one exception type for bad input.

Every command catches :class:`InputError` at the edge and turns it into a one-line message on
stderr with exit status 2; anything else is a bug and keeps its traceback.
"""

__all__ = ["InputError"]


class InputError(ValueError):
    """Bad user input: a malformed scene, an unreadable file, impossible parameters.

    The message names the offending key or file and fits on one line.
    """
