"""stiffspring's tools around the FMUs: scripted parameter studies (``stiffspring study ...``).

The numerical library is :mod:`integrator`; the FMUs are built from
``fmu_src`` by ``build_fmu.py``. This package drives the built FMUs.
"""
