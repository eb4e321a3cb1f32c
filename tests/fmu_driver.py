"""A thin test driver over fmpy's FMU2Slave: name-based get/set, a recorded FMI log."""

from __future__ import annotations

import itertools
from ctypes import byref

from fmpy import read_model_description
from fmpy.fmi1 import FMICallException
from fmpy.fmi2 import FMU2Slave, fmi2CallbackFunctions, fmi2CallbackLoggerTYPE
from fmpy.fmi2 import fmi2CallbackAllocateMemoryTYPE, fmi2CallbackFreeMemoryTYPE
from fmpy.logging import addLoggerProxy
from fmpy import calloc, free


# fmpy's native logger proxy (which formats the variadic message) keeps ONE
# Python logger for the whole process: the last one installed receives every
# instance's messages. So one router is installed and dispatches by instance
# name; every Driven instance gets a unique name.
_RECORDERS: dict[str, list] = {}
_instance_counter = itertools.count()


def _route(environment, instance_name, status, category, message):
    recorder = _RECORDERS.get(instance_name.decode())
    if recorder is not None:
        recorder.append((status, message.decode()))


_CALLBACKS = fmi2CallbackFunctions()
_CALLBACKS.logger = fmi2CallbackLoggerTYPE(_route)
_CALLBACKS.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
_CALLBACKS.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
addLoggerProxy(byref(_CALLBACKS))


class Driven:
    """One FMU instance driven by hand through FMU2Slave, with its log messages recorded.

    ``messages`` collects ``(status, text)`` of every message the FMU logged.
    """

    def __init__(self, unzipdir, *, instance_name="instance", start_values=None, start_time=0.0):
        self.description = read_model_description(str(unzipdir))
        self.variables = {v.name: v for v in self.description.modelVariables}
        self.instance_name = f"{instance_name}#{next(_instance_counter)}"
        self.messages: list[tuple[int, str]] = []
        _RECORDERS[self.instance_name] = self.messages
        self.last_status = 0
        self.fmu = FMU2Slave(
            guid=self.description.guid,
            unzipDirectory=str(unzipdir),
            modelIdentifier=self.description.coSimulation.modelIdentifier,
            instanceName=self.instance_name,
        )
        self.fmu.instantiate(callbacks=_CALLBACKS, loggingOn=True)
        self.initialize(start_values, start_time)

    def initialize(self, start_values=None, start_time=0.0):
        self.fmu.setupExperiment(startTime=start_time)
        self.fmu.enterInitializationMode()
        for name, value in (start_values or {}).items():
            self.set(name, value)
        self.fmu.exitInitializationMode()
        self.time = start_time

    def reset(self, start_values=None, start_time=0.0):
        """``fmi2Reset``, then initialise again."""
        self.fmu.reset()
        self.initialize(start_values, start_time)

    def run(self, sizes) -> list[dict]:
        """Step through ``sizes``; the outputs after each step (stops at a refused step)."""
        outputs = []
        for size in sizes:
            if not self.step(size):
                break
            outputs.append({name: self.get(name) for name, v in self.variables.items() if v.causality == "output"})
        return outputs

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

    def serialized_state(self) -> bytes:
        """``fmi2GetFMUstate`` + ``fmi2SerializeFMUstate`` (the state itself is freed)."""
        state = self.fmu.getFMUstate()
        blob = bytes(self.fmu.serializeFMUstate(state))
        self.fmu.freeFMUstate(state)
        return blob

    def restore_serialized(self, blob: bytes, time: float) -> None:
        """``fmi2DeSerializeFMUstate`` + ``fmi2SetFMUstate``, continuing from ``time``."""
        state = self.fmu.deSerializeFMUstate(blob)
        self.fmu.setFMUstate(state)
        self.fmu.freeFMUstate(state)
        self.time = time

    def step_to(self, time) -> bool:
        """``fmi2DoStep`` from the current time to ``time`` (the step size is their difference)."""
        if not self.step(time - self.time):
            return False
        self.time = time
        return True

    def close(self):
        self.fmu.terminate()
        self.fmu.freeInstance()
        _RECORDERS.pop(self.instance_name, None)
