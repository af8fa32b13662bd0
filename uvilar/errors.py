"""User-facing errors.

Every error a user can cause by bad input (a missing file, a bad option, an incompatible
store) is a :class:`UvilarError` whose message says what was wrong, with the value, and
what to do. The CLI prints the message on one line and exits with status 1; programming
errors keep their tracebacks.
"""


class UvilarError(Exception):
    """An error caused by input the user can fix; the message names the problem and the fix."""


class UsageError(UvilarError):
    """A bad combination of command-line options (exit status 2)."""
