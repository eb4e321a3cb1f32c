"""The changing part of a mass-spring system: positions and velocities.

Kept apart from the immutable configuration (:class:`integrator.model.scene.Scene`):
a step takes a state and returns a new one, and never modifies its input.
"""

from __future__ import annotations

from dataclasses import dataclass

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

    def is_finite(self) -> bool:
        return bool(np.all(np.isfinite(self.x)) and np.all(np.isfinite(self.v)))

    def flat(self) -> np.ndarray:
        """``[x, v]`` as one vector (a copy): the first-order form's state."""
        return np.concatenate([self.x, self.v])

    def flat_view(self) -> np.ndarray:
        """``[x, v]`` to read: the vector a state made by :meth:`from_flat` views (a compiled step's
        result), else a copy (:meth:`flat`). Never to be written."""
        base, n = self.x.base, self.x.shape[0]
        if (base is not None and base.ndim == 1 and base.shape[0] == 2 * n and self.x.flags.c_contiguous
                and self.v.flags.c_contiguous and self.x.ctypes.data == base.ctypes.data
                and self.v.ctypes.data == base.ctypes.data + n * base.itemsize):
            return base  # (x and v are exactly its two halves)
        return self.flat()

    @classmethod
    def from_flat(cls, y: np.ndarray) -> "SecondOrderState":
        """The inverse of :meth:`flat` (views of ``y``, first half positions)."""
        half = y.shape[0] // 2
        return cls(y[:half], y[half:])
