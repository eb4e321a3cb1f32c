"""Linear solves: the factorizations (:mod:`.factorizations`) and which one a matrix gets (:mod:`.policies`).

Knows nothing of scenes or methods: it solves matrices of a given structure.
"""

from .factorizations import LinearSolveResult, SolveMemory
from .policies import AutoSolver, ConjugateGradient, DirectSolver, LinearSetup, LinearSolve

__all__ = ["AutoSolver", "ConjugateGradient", "DirectSolver", "LinearSetup", "LinearSolve", "LinearSolveResult", "SolveMemory"]
