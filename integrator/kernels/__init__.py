"""Compiled kernels: a whole communication step of a mass-spring scene in one call.

The compiled twin of the numpy path (:mod:`integrator.model.forces`, :mod:`integrator.methods.core`,
:mod:`integrator.methods`), written as plain loops for numba and tested against it. These modules
import only numpy, math and each other, and no other module of the project:
:mod:`integrator.compiled` copies this package into a stable per-user folder so that numba's
on-disk cache survives an FMU's temporary folder, and gives every function there
``numba.njit(cache=True)``; here every function is undecorated.

By role, each importing only modules listed before it:

* :mod:`.data`: status codes, storage kinds, the named tuples of a scene, its matrix layout and
  the methods' coefficients;
* :mod:`.forces`: forces, spring Jacobian blocks, ``df/dx`` products, assembly into storage (and
  the CSR assembly of large scenes for the numpy path);
* :mod:`.cg`, :mod:`.factorizations`: Jacobi-CG; dense, band and block-tridiagonal LU, and the
  dispatch on the layout;
* :mod:`.control`: the scaled error and the PI controller's verdict;
* :mod:`.guard`: the checks a step must pass (energy, linearization), and what a state shows
  (energies, the largest strain);
* :mod:`.linear_implicit`: a linearization and its stage solves;
* :mod:`.rosenbrock`, :mod:`.extrapolation`, :mod:`.esdirk`, :mod:`.explicit`: one step of each method family
  (and explicit Euler's and Runge-Kutta's fixed intervals);
* :mod:`.drivers`: the fixed-step halving loop and the one adaptive loop;
* :mod:`.bdf2`: BDF2's interval;
* :mod:`.multigrid`: block Gauss-Seidel, the smoother of the numpy path's multigrid, and the product of its
  block matrices, on all the process's threads (called from Python for each sweep and product, not an
  interval's kernel).

Nothing allocates per substep but small work arrays made once per call. The Python side
(:mod:`integrator.stepping.compiled`) names what it calls below.
"""

from .bdf2 import bdf2_fixed
from .data import (BANDED, BLOCK_TRIDIAGONAL, CG_FAILED, CG_FAILURES, CG_ITERATION_BUDGET, CG_ITERATIONS, CG_LOCAL_ERROR,
                   CG_NEWEST_TAU, CG_OLDER_TAU, CG_REMEMBERED, CG_SOLUTIONS, CSR, DENSE,
                   DIVERGED, NOT_FINITE, NOT_PHYSICAL, OK, SINGULAR, STEP_TOO_SMALL, TOO_MANY_STEPS, WORK_EXCEEDED,
                   AdaptiveControl,
                   ButcherCoefficients, CGSettings, EsdirkCoefficients, ExtrapolationSettings, GuardLimits, KernelScene,
                   MatrixLayout, RosenbrockCoefficients)
from .drivers import adaptive_interval, halving_interval
from .explicit import explicit_fixed, explicit_rk_fixed, first_same_as_last
from .factorizations import factor, substitute
from .forces import (add_forces, assemble, assemble_springs, free_block_values, free_system_values,
                     linearization_misses, scatter_spring_blocks, spring_blocks, spring_dfdx_times, spring_energies,
                     spring_terms)
from .guard import interval_growth, observables
from .multigrid import (block_gauss_seidel, block_matrix_product, block_product, cholesky_solve, csr_product,
                        inverse_diagonal_blocks, multigrid_cg, v_cycle)
