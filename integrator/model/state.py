"""The changing part of a mass-spring system: positions and velocities.

Kept apart from the immutable configuration (:class:`integrator.model.scene.Scene`):
a step takes a state and returns a new one, and never modifies its input.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class SecondOrderState:
    """Positions and velocities, flattened to degrees of freedom (``dof = particle * dim + axis``).

    Attributes
    ----------
    x, v : ndarray, shape (n * dim,)
        Positions (m) and velocities (m/s).
    """

    x: np.ndarray
    v: np.ndarray
    #: The vector ``x`` and ``v`` are the two halves of, where :meth:`from_flat` made them.
    _flat: np.ndarray | None = field(default=None, init=False, repr=False, compare=False)

    def is_finite(self) -> bool:
        return bool(np.all(np.isfinite(self.x)) and np.all(np.isfinite(self.v)))

    def flat(self) -> np.ndarray:
        """``[x, v]`` as one vector (a copy): the first-order form's state."""
        # (one copy of the vector a compiled step made: a few microseconds less than concatenating)
        return self._flat.copy() if self._flat is not None else np.concatenate([self.x, self.v])

    def flat_view(self) -> np.ndarray:
        """``[x, v]`` to read: the vector a state made by :meth:`from_flat` views (a compiled step's
        result), else a copy (:meth:`flat`). Never to be written."""
        # (recorded by from_flat rather than found from the arrays' addresses: numpy's ``ctypes``
        # attribute costs a few microseconds, more than the copy of a mid-size chain)
        return self._flat if self._flat is not None else self.flat()

    @classmethod
    def from_flat(cls, y: np.ndarray) -> "SecondOrderState":
        """The inverse of :meth:`flat` (views of ``y``, first half positions)."""
        half = y.shape[0] // 2
        # (the fields written as the frozen dataclass's __init__ would, without its three guarded
        # setattr calls: this is every compiled interval's result, half a microsecond less)
        state = object.__new__(cls)
        fields = state.__dict__
        fields["x"], fields["v"], fields["_flat"] = y[:half], y[half:], y
        return state
