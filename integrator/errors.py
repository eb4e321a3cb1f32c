"""Exceptions raised by the integrator.

Every failure that would otherwise leave a silently wrong state is raised as a
:class:`StepFailure`, which carries a human-readable message and the counters
gathered up to the failure. Callers (the FMU layer, scripts) catch it and keep
the state from before the step, which the library never modifies in place.

A scene or initial state that cannot be used -- from a builder, a scene file
or a caller -- is refused as a :class:`SceneError` naming the field and the
value (the checks are :mod:`integrator.model.scene`'s).
"""

from __future__ import annotations


class IntegratorError(Exception):
    """Base class of the integrator's own errors."""


class StepFailure(IntegratorError):
    """A step could not be completed; the input state is still valid.

    Parameters
    ----------
    message : str
        What went wrong, naming the quantity and its value.
    linear_iterations, newton_iterations : int
        Work done before the failure (for diagnostics).
    not_physical : bool
        The guard refused the step: it created energy or left its linearization
        (:mod:`integrator.stepping.guard`), rather than failing to be computed.
    refused : object, optional
        The state such a refused step ended in (the executor corrects it, where the method can).
    """

    def __init__(self, message: str, *, linear_iterations: int = 0, newton_iterations: int = 0,
                 not_physical: bool = False, refused=None):
        super().__init__(message)
        self.message = message
        self.linear_iterations = linear_iterations
        self.newton_iterations = newton_iterations
        self.not_physical = not_physical
        self.refused = refused


class SceneError(ValueError):
    """A scene spec, scene file or scene value that cannot be used; the message names the field."""
