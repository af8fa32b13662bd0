"""User-facing errors.

Every error a user can cause by bad input (a missing file, a bad option, an incompatible
store) is a :class:`UvilarError` whose message says what was wrong, with the value, and
what to do. The CLI prints the message on one line and exits with status 1. Any other
exception is a programming error: the CLI reports it on one line as an internal error and
shows its traceback with ``uvilar --debug`` (or ``UVILAR_DEBUG=1``).

Optional features import their dependencies through :func:`require`, so that a missing
extra is reported as the ``pip install 'uvilar[EXTRA]'`` that fixes it.
"""

from __future__ import annotations

from importlib import import_module
from types import ModuleType


class UvilarError(Exception):
    """An error caused by input the user can fix; the message names the problem and the fix."""


class UsageError(UvilarError):
    """A bad combination of command-line options (exit status 2)."""


class UnknownModelError(UvilarError, ValueError):
    """A model name that no installed plugin registers (a ValueError as well, as it was before)."""


class MissingDependencyError(UvilarError):
    """An optional feature's dependency is not installed (or does not import)."""


def require(module: str, extra: str, feature: str, package: str | None = None) -> ModuleType:
    """Import ``module`` for ``feature``, or raise a :class:`MissingDependencyError` naming the
    extra that installs it: ``require("distributed", "dask", "--scheduler")``.

    ``package`` is the distribution's name where it differs from the module's
    (``nuscenes`` → ``nuscenes-devkit``). An installed module that fails to import (a broken
    or incompatible install) is reported with its own error, as the same fix usually applies.
    """
    try:
        return import_module(module)
    except ImportError as e:
        name = package or module.split(".", 1)[0]
        top = module.split(".", 1)[0]
        missing = isinstance(e, ModuleNotFoundError) and (e.name or top).split(".", 1)[0] == top
        cause = "is not installed" if missing else f"does not import ({e})"
        raise MissingDependencyError(
            f"{feature} needs {name}, which {cause}; install it with: pip install 'uvilar[{extra}]'"
        ) from e
