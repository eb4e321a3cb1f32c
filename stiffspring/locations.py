"""Where stiffspring's files are: a checkout, or an installed package (the build and the study use these)."""

from __future__ import annotations

import os
import sysconfig
from pathlib import Path

#: The checkout this package runs from (its parent has ``native/``), or None for an installed package.
CHECKOUT: Path | None = Path(__file__).resolve().parents[1]
if not (CHECKOUT / "native").is_dir():
    CHECKOUT = None

#: The loader source and the SSD: the checkout's, or those pyproject's data-files installed.
DATA = CHECKOUT if CHECKOUT is not None else Path(sysconfig.get_path("data")) / "share" / "stiffspring"


def fmu_folder() -> Path:
    """``stiffspring build``'s default folder, where the study's built-in FMU names are looked up:
    ``$STIFFSPRING_FMU_DIR`` if set, else a checkout's ``dist/``, else ``dist/`` in the current directory."""
    if os.environ.get("STIFFSPRING_FMU_DIR"):
        return Path(os.environ["STIFFSPRING_FMU_DIR"])
    return CHECKOUT / "dist" if CHECKOUT is not None else Path("dist").resolve()
