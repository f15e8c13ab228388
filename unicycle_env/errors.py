"""The package's own exception classes that several modules raise."""

from __future__ import annotations

__all__ = ["OptionError"]


class OptionError(TypeError, ValueError):
    """An unknown keyword option (a scenario's, or an env's passed on to its scenario).

    Both a ``TypeError`` — what Python raises for an unexpected keyword argument, and what
    clients such as TorchRL's ``GymEnv`` catch to drop an option an env does not take (it passes
    ``frameskip``) — and a ``ValueError``, like every other invalid argument of the package, so
    ``except TypeError`` and ``except ValueError`` both catch it. The message names the option
    and the allowed ones.
    """
