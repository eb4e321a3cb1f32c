"""A thin test driver over fmpy's FMU2Slave: name-based get/set, a recorded FMI log."""

from __future__ import annotations

from ctypes import byref

from fmpy import read_model_description
from fmpy.fmi1 import FMICallException
from fmpy.fmi2 import FMU2Slave, fmi2CallbackFunctions, fmi2CallbackLoggerTYPE
from fmpy.fmi2 import fmi2CallbackAllocateMemoryTYPE, fmi2CallbackFreeMemoryTYPE
from fmpy.logging import addLoggerProxy
from fmpy import calloc, free


class Driven:
    """One FMU instance driven by hand through FMU2Slave, with its log messages recorded.

    ``messages`` collects ``(status, text)`` of every message the FMU logged.
    """

    def __init__(self, unzipdir, *, instance_name="instance", start_values=None, start_time=0.0):
        self.description = read_model_description(str(unzipdir))
        self.variables = {v.name: v for v in self.description.modelVariables}
        self.messages: list[tuple[int, str]] = []
        self.last_status = 0
        self.fmu = FMU2Slave(
            guid=self.description.guid,
            unzipDirectory=str(unzipdir),
            modelIdentifier=self.description.coSimulation.modelIdentifier,
            instanceName=instance_name,
        )
        self._callbacks = fmi2CallbackFunctions()
        self._callbacks.logger = fmi2CallbackLoggerTYPE(self._record)
        self._callbacks.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
        self._callbacks.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
        addLoggerProxy(byref(self._callbacks))
        self.fmu.instantiate(callbacks=self._callbacks, loggingOn=True)
        self.fmu.setupExperiment(startTime=start_time)
        self.fmu.enterInitializationMode()
        for name, value in (start_values or {}).items():
            self.set(name, value)
        self.fmu.exitInitializationMode()
        self.time = start_time

    def _record(self, environment, instance_name, status, category, message):
        self.messages.append((status, message.decode()))

    @property
    def errors(self) -> list[str]:
        return [text for status, text in self.messages if status >= 3]

    @property
    def warnings(self) -> list[str]:
        return [text for status, text in self.messages if status == 1]

    def set(self, name, value):
        variable = self.variables[name]
        setter = {"Real": self.fmu.setReal, "Integer": self.fmu.setInteger, "String": self.fmu.setString,
                  "Boolean": self.fmu.setBoolean}[variable.type]
        setter([variable.valueReference], [value])

    def get(self, name):
        variable = self.variables[name]
        getter = {"Real": self.fmu.getReal, "Integer": self.fmu.getInteger, "String": self.fmu.getString,
                  "Boolean": self.fmu.getBoolean}[variable.type]
        value = getter([variable.valueReference])[0]
        return value.decode() if isinstance(value, bytes) else value

    def step(self, size) -> bool:
        """``fmi2DoStep`` from the current time; True on OK, False (status kept) otherwise."""
        try:
            self.fmu.doStep(currentCommunicationPoint=self.time, communicationStepSize=size)
        except FMICallException as error:
            self.last_status = error.status
            return False
        self.time += size
        return True

    def close(self):
        self.fmu.terminate()
        self.fmu.freeInstance()
