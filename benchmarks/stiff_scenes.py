"""The stiff nonlinear scenes of issue 22, shared by ``work_precision.py`` and ``stability_map.py``.

* :func:`hanging_chain`: 20 particles (1 kg in all) on springs of rest length
  0.1 m, k = 1e6 N/m, damping along the springs 1 N s/m, pinned at the top and
  hanging at rest in static equilibrium (spring ``i`` from the top carries the
  weight of the ``n - 1 - i`` particles below it, so its length is
  ``L + m g (n - 1 - i) / k``), to be dragged sideways at its free end;
* :func:`stiff_cloth`: ``cloth:8`` with k = 1e5 and damping along the springs,
  falling from flat and dragged at its handle corner;
* :func:`falling_cloth`: ``cloth:10`` with k = 1e4, falling from flat (no
  damping: the built-in cloth's);
* :func:`large_cloth` (issue 25): ``cloth:100``, 10^4 particles, at the
  MassSpring FMU's defaults (k = 1e3, undamped), falling from flat.

Each returns an :class:`integrator.SceneSetup` (scene, positions, velocities,
name); the drag is the caller's (:data:`DRAG`).
"""

from __future__ import annotations

import numpy as np

import integrator as lib
from integrator.model import builders
from integrator.model.builders import cloth, with_spring_stiffness

DRAG = (1.0, 0.0, 0.0)  # the dragging force on every scene's handle, N

CHAIN_PARTICLES = 20
CHAIN_STIFFNESS = 1e6  # N/m
CHAIN_DAMPING = 1.0  # along the springs, N s/m: light (a damping ratio of about 1e-4 on the stiffest mode)
CHAIN_REST_LENGTH = 0.1  # m
CHAIN_MASS = 1.0  # kg, all particles together

STIFF_CLOTH_WIDTH = 8
STIFF_CLOTH_STIFFNESS = 1e5  # N/m (bend springs a tenth of it, as the built-in cloth)
STIFF_CLOTH_DAMPING = 1.0  # along the springs, N s/m

FALLING_CLOTH_WIDTH = 10
FALLING_CLOTH_STIFFNESS = 1e4  # N/m

#: 10^4 particles of 1e-4 kg: the FMU's default springs (k = 1e3 N/m) already put the fastest mode near
#: w = 1e4 rad/s, an explicit step of at most about 2e-4 s, 250 of them per 0.05 s communication step
LARGE_CLOTH_WIDTH = 100


def hanging_chain(n: int = CHAIN_PARTICLES, *, stiffness: float = CHAIN_STIFFNESS, damping: float = CHAIN_DAMPING,
                  rest_length: float = CHAIN_REST_LENGTH, total_mass: float = CHAIN_MASS) -> lib.SceneSetup:
    """The library's :func:`integrator.model.builders.hanging_chain` with this benchmark's defaults."""
    return builders.hanging_chain(n, stiffness=stiffness, damping=damping, spacing=rest_length, total_mass=total_mass)


def stiff_cloth(width: int = STIFF_CLOTH_WIDTH, *, stiffness: float = STIFF_CLOTH_STIFFNESS,
                damping: float = STIFF_CLOTH_DAMPING) -> lib.SceneSetup:
    """``cloth:W`` (flat, two corners pinned), structural and shear springs at ``stiffness``, all damped along."""
    return _scaled_cloth(width, stiffness, damping, "stiff")


def falling_cloth(width: int = FALLING_CLOTH_WIDTH, *, stiffness: float = FALLING_CLOTH_STIFFNESS) -> lib.SceneSetup:
    """``cloth:W`` (flat, two corners pinned, undamped) with the structural and shear springs at ``stiffness``."""
    return _scaled_cloth(width, stiffness, None, "falling")


def large_cloth(width: int = LARGE_CLOTH_WIDTH) -> lib.SceneSetup:
    """``cloth:W`` (flat, two corners pinned) as the MassSpring FMU runs it by default: k = 1e3, undamped."""
    return cloth(width)._replace(name=f"large cloth:{width}")


def _scaled_cloth(width: int, stiffness: float, damping: float | None, kind: str) -> lib.SceneSetup:
    # cloth() gives the bend springs a tenth of the stiffness; with_spring_stiffness would flatten that
    setup = cloth(width, stiffness=stiffness)
    if damping is not None:
        setup = with_spring_stiffness(setup, 0.0, damping=damping)
    return setup._replace(name=f"{kind} cloth:{width}")


def handle_dofs(scene: lib.Scene) -> np.ndarray:
    """The handle's position dofs in the flat state ``[x, v]``, shape (dim,)."""
    return scene.handle * scene.dim + np.arange(scene.dim)
