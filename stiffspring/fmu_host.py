"""Hosting an FMU through fmpy's FMU2Slave: name-based get/set, each instance's FMI log recorded.

fmpy's native logger proxy (which formats the variadic message) keeps ONE
Python logger for the whole process: the last one installed receives every
instance's messages. So one router is installed per process and dispatches
by instance name; every hosted instance gets a unique name.
"""

from __future__ import annotations

import itertools
import os
from ctypes import byref
from typing import NamedTuple

from fmpy import calloc, free, read_model_description
from fmpy.fmi1 import FMICallException
from fmpy.fmi2 import (
    FMU2Slave,
    fmi2CallbackAllocateMemoryTYPE,
    fmi2CallbackFreeMemoryTYPE,
    fmi2CallbackFunctions,
    fmi2CallbackLoggerTYPE,
)
from fmpy.logging import addLoggerProxy

#: FMI 2.0 status codes.
FMI_OK, FMI_WARNING, FMI_DISCARD, FMI_ERROR, FMI_FATAL = 0, 1, 2, 3, 4

class LogMessage(NamedTuple):
    """One message an instance logged: its FMI status, log category and text."""

    status: int
    category: str
    text: str


RECORDERS: dict[str, list] = {}
_instance_counter = itertools.count()


def _route(environment, instance_name, status, category, message):
    recorder = RECORDERS.get(instance_name.decode())
    if recorder is not None:
        # pythonfmu logs its own fatal errors with no category (NULL)
        category = "" if category is None else category.decode(errors="replace")
        recorder.append(LogMessage(status, category, message.decode(errors="replace")))


CALLBACKS = fmi2CallbackFunctions()
CALLBACKS.logger = fmi2CallbackLoggerTYPE(_route)
CALLBACKS.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
CALLBACKS.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
addLoggerProxy(byref(CALLBACKS))


class HostedFMU:
    """One co-simulation instance of an unzipped FMU, its log messages in ``messages``.

    ``time`` is the instance's current communication point: this host owns it
    (:meth:`initialize` sets it, :meth:`step` and :meth:`step_to` advance it);
    a caller that restores an FMU state sets it to the state's time.
    """

    def __init__(self, unzipdir, *, instance_name="instance", description=None):
        self.description = description or read_model_description(str(unzipdir))
        self.variables = {v.name: v for v in self.description.modelVariables}
        self.instance_name = f"{instance_name}#{os.getpid()}.{next(_instance_counter)}"
        self.messages: list[LogMessage] = []
        RECORDERS[self.instance_name] = self.messages
        self.last_status = FMI_OK
        self.time = 0.0
        self.fmu = FMU2Slave(guid=self.description.guid, unzipDirectory=str(unzipdir),
                             modelIdentifier=self.description.coSimulation.modelIdentifier,
                             instanceName=self.instance_name)
        self.fmu.instantiate(callbacks=CALLBACKS, loggingOn=True)

    @property
    def refusals(self) -> list[str]:
        """Every message of a refused call: a discarded step (fmi2Discard) or an error."""
        return [m.text for m in self.messages if m.status >= FMI_DISCARD]

    @property
    def errors(self) -> list[str]:
        return [m.text for m in self.messages if m.status >= FMI_ERROR]

    @property
    def warnings(self) -> list[str]:
        return [m.text for m in self.messages if m.status == FMI_WARNING]

    def initialize(self, start_values=None, start_time=0.0):
        """Set up, set ``start_values`` and initialize, as every host does. A refused call on the way
        (fmi2Error: a start time or a value refused, an initialization refused; the reasons in
        :attr:`errors`) is not raised, and the rest is called: the instance then refuses every step,
        naming the first reason (fmi2Discard)."""
        calls = [lambda: self.fmu.setupExperiment(startTime=start_time), self.fmu.enterInitializationMode]
        calls += [lambda name=name, value=value: self.set(name, value) for name, value in (start_values or {}).items()]
        for call in calls + [self.fmu.exitInitializationMode]:
            try:
                call()
            except FMICallException as error:
                self.last_status = error.status
        self.time = start_time

    def set(self, name, value):
        variable = self.variables[name]
        if variable.type == "Integer" and isinstance(value, float) and value.is_integer():
            value = int(value)  # a study spec may write an Integer as 2.0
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
        """``fmi2DoStep`` of ``size`` from the current time, which then advances by ``size``.

        True on OK, False (status kept in ``last_status``, the time unchanged)
        otherwise. A host that steps over a grid uses :meth:`step_to`, so that
        its times are the grid's and not a running sum of step sizes.
        """
        if not self._do_step(size):
            return False
        self.time += size
        return True

    def step_to(self, time) -> bool:
        """``fmi2DoStep`` from the current time to ``time`` (the step size is their difference), as :meth:`step`.

        On OK the current time is ``time`` itself.
        """
        if not self._do_step(time - self.time):
            return False
        self.time = time
        return True

    def _do_step(self, size) -> bool:
        try:
            self.fmu.doStep(currentCommunicationPoint=self.time, communicationStepSize=size)
        except FMICallException as error:
            self.last_status = error.status
            return False
        return True

    def close(self):
        """Terminate (refused with fmi2Error where the instance was never initialized: nothing to end) and free."""
        try:
            self.fmu.terminate()
        except FMICallException:
            pass
        finally:
            self.fmu.freeInstance()
            RECORDERS.pop(self.instance_name, None)
