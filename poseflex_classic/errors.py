"""The two errors the command line reports as a caller's mistake (exit status 2, SPEC section 6).

Both are ``ValueError`` subclasses, so library callers may catch ``ValueError`` as before; the
command line maps only these (and missing or unreadable files) to exit status 2, and anything
else to an internal error (exit status 1).
"""

from __future__ import annotations

__all__ = ["InputError", "OptionError", "UsageError"]


class UsageError(ValueError):
    """A command-line argument or option that the command cannot take."""


class InputError(ValueError):
    """An input file or folder that cannot be read, or does not fit what it is used with."""


class OptionError(UsageError):
    """An estimator option that the method does not have, or a value it cannot take."""
