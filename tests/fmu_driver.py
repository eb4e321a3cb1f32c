"""The test driver: :class:`stiffspring.fmu_host.HostedFMU` (FMU2Slave with name-based get/set and the
recorded FMI log) plus what the tests need on top: FMU state, reset, a run over a list of step sizes."""

from __future__ import annotations

from fmpy.fmi1 import FMICallException

from stiffspring.fmu_host import FMI_OK, HostedFMU


class Driven(HostedFMU):
    """One FMU instance driven by hand, initialised at construction.

    ``messages`` collects ``(status, category, text)`` of every message the FMU logged.
    """

    def __init__(self, unzipdir, *, instance_name="instance", start_values=None, start_time=0.0):
        super().__init__(unzipdir, instance_name=instance_name)
        self.initialize(start_values, start_time)

    def reset(self, start_values=None, start_time=0.0):
        """``fmi2Reset``, then initialise again."""
        self.fmu.reset()
        self.initialize(start_values, start_time)

    @staticmethod
    def status(call, *arguments) -> int:
        """The FMI status ``call(*arguments)`` returned: FMI_OK, or the status fmpy raised for (fmi2Error, ...)."""
        try:
            call(*arguments)
        except FMICallException as error:
            return error.status
        return FMI_OK

    def run(self, sizes) -> list[dict]:
        """Step through ``sizes``; the outputs after each step (stops at a refused step)."""
        outputs = []
        for size in sizes:
            if not self.step(size):
                break
            outputs.append({name: self.get(name) for name, v in self.variables.items() if v.causality == "output"})
        return outputs

    def serialized_state(self) -> bytes:
        """``fmi2GetFMUstate`` + ``fmi2SerializeFMUstate`` (the state itself is freed)."""
        state = self.fmu.getFMUstate()
        blob = bytes(self.fmu.serializeFMUstate(state))
        self.fmu.freeFMUstate(state)
        return blob

    def restore_serialized(self, blob: bytes, time: float) -> None:
        """``fmi2DeSerializeFMUstate`` + ``fmi2SetFMUstate``, continuing from ``time``."""
        state = self.fmu.deSerializeFMUstate(blob)
        try:
            self.fmu.setFMUstate(state)  # (a refused state: fmi2Error, raised, the time kept)
            self.time = time
        finally:
            self.fmu.freeFMUstate(state)
