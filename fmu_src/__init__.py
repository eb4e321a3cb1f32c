"""pythonfmu slaves of stiffspring: FMI plumbing over the `integrator` library.

`build_fmu.py` bundles this package and `integrator` into each FMU under a
name derived from their content, so FMUs built from different versions never
run each other's code in one process.
"""
