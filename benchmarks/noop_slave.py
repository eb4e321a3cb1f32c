"""A no-op pythonfmu slave with ParticleOnLine's variables: the baseline of the FMU-overhead benchmark."""

from pythonfmu import Fmi2Causality, Fmi2Slave, Fmi2Variability, Integer, Real, String

P, I, O = Fmi2Causality.parameter, Fmi2Causality.input, Fmi2Causality.output
FIXED, TUNABLE = Fmi2Variability.fixed, Fmi2Variability.tunable
CONTINUOUS, DISCRETE = Fmi2Variability.continuous, Fmi2Variability.discrete


class NoOpParticle(Fmi2Slave):
    """Same variable names, types, causalities and variabilities as ParticleOnLine; do_step does nothing."""

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.k, self.h, self.method, self.order, self.m, self.c = 1000.0, 1e-3, "implicit_euler", 1, 1.0, 0.0
        self.tolerance = 0.0
        self.x0 = self.y0 = self.vx0 = self.vy0 = self.fx = self.fy = 0.0
        self.x = self.y = self.vx = self.vy = self.constraint_error = 0.0
        self.substeps = 0
        self.max_work = 1e7
        for name in ("k", "h", "tolerance", "m", "c"):
            self.register_variable(Real(name, causality=P, variability=TUNABLE))
        self.register_variable(String("method", causality=P, variability=TUNABLE))
        self.register_variable(Integer("order", causality=P, variability=FIXED))
        for name in ("x0", "y0", "vx0", "vy0"):
            self.register_variable(Real(name, causality=P, variability=FIXED))
        for name in ("fx", "fy"):
            self.register_variable(Real(name, causality=I, variability=CONTINUOUS))
        for name in ("x", "y", "vx", "vy", "constraint_error"):
            self.register_variable(Real(name, causality=O, variability=CONTINUOUS))
        self.register_variable(Integer("substeps", causality=O, variability=DISCRETE))
        self.register_variable(Real("max_work", causality=P, variability=TUNABLE))

    def do_step(self, current_time, step_size):
        return True
