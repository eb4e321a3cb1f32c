"""Build stiffspring's FMUs and the SSP into ``dist/``: ``python build_fmu.py [--out DIR] [FMU ...]``.

The build itself is :mod:`stiffspring.build` (also ``stiffspring build`` once the
package is installed); this script runs it from a checkout.
"""

from __future__ import annotations

import sys

from stiffspring.build import (  # noqa: F401 -- the names the tests and benchmarks use
    FMI2_HEADERS,
    FMUS,
    NATIVE_LOADER,
    PYTHON_CONFIG,
    SCENES,
    SSPS,
    build,
    build_scene,
    build_ssp,
    c_compiler,
    main,
    recorded_python,
    source_digest,
)

if __name__ == "__main__":
    sys.exit(main())
