"""What a user error is: bad input whose message already names the file, the line or the key.

The command line (:mod:`gaft.cli`) ends a command that raised one with that message on one line and a
non-zero exit, not a traceback (``--debug`` shows the traceback). The error classes of the layers derive
from :class:`UserError` (and from ``ValueError``, which their callers may catch); file-system errors
(``OSError``: a missing file, a folder that is a file, no permission) count as user errors too.
"""

from __future__ import annotations


class UserError(Exception):
    """Bad input, described by the message (file, line or key, and what was expected)."""


def user_error_in(error: BaseException) -> BaseException | None:
    """The user error that ``error`` is or wraps (through ``__cause__``/``__context__``), or ``None``.

    Config parsers and Lightning wrap an error raised while building an object; its own message is the
    one that names the problem, so the innermost user error of the chain is returned.
    """
    found, seen = None, set()
    while error is not None and id(error) not in seen:
        seen.add(id(error))
        if isinstance(error, UserError | OSError):
            found = error
        error = error.__cause__ or error.__context__
    return found
