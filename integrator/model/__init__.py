"""The scene model: configuration (:mod:`.scene`), built-in scenes and scene files (:mod:`.builders`), the state,
the forces with their Jacobians, their assembly on a fixed pattern, and the system that derives what a scene
allows (:mod:`.system`); the slides' examples in their direct forms (:mod:`.first_order`, :mod:`.particle`).

Knows nothing of solvers or methods: it evaluates forces and Jacobians the way a plan asks.
"""
