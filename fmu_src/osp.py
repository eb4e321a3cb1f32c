"""OSP Interface Specification: an FMU's ports as the variable groups of ``<Model>_OspModelDescription.xml``.

A slave class lists ``OSP_PORTS``, pairs of a port name ``P`` and its kind, over variables named
``P.x .. P.z``, ``P.vx .. P.vz`` and ``P.fx .. P.fz``:

* :data:`MECHANICAL`: a ``LinearMechanicalPort`` ``P`` of a ``Force`` group (``P_force``) and a
  ``LinearVelocity`` group (``P_velocity``), and the position as a ``LinearDisplacement``
  ``P_position``;
* :data:`OBSERVED`: a probe, the two groups ``P_position`` and ``P_velocity``.

The direction of each variable is its causality in the model description; libcosim's
``VariableGroupConnection`` pairs nested groups in order and variables by index, and finds a
nested group by its name anywhere in the file (so every name carries its port's).
"""

from __future__ import annotations

from xml.etree.ElementTree import Element, SubElement, tostring

MECHANICAL, OBSERVED = "mechanical", "observed"
#: The OSP-IS namespace libcosim reads.
OSP_NAMESPACE = "https://open-simulation-platform.com/OspModelDescription/1.0.1"
#: The units of the description, by the FMUs' unit names.
OSP_UNITS = {"N": {"kg": "1", "m": "1", "s": "-2"}, "m": {"m": "1"}, "m/s": {"m": "1", "s": "-1"}}
AXES = ("x", "y", "z")


def osp_model_description(slave_class: type) -> bytes:
    """The OSP-IS description of ``slave_class.OSP_PORTS`` (libcosim's VariableGroupConnections pair them)."""
    root = Element("OspModelDescription", xmlns=OSP_NAMESPACE, version="1.0")
    units = SubElement(root, "UnitDefinitions")
    for unit, base in OSP_UNITS.items():
        SubElement(SubElement(units, "Unit", name=unit), "BaseUnit", base)
    groups = SubElement(root, "VariableGroups")

    def group(parent, kind: str, name: str, variables, unit: str):
        element = SubElement(parent, kind, name=name)
        for variable in variables:
            SubElement(element, "Variable", ref=variable, unit=unit)

    for port, kind in slave_class.OSP_PORTS:
        position = [f"{port}.{axis}" for axis in AXES]
        velocity = [f"{port}.v{axis}" for axis in AXES]
        if kind == OBSERVED:
            group(groups, "LinearDisplacement", f"{port}_position", position, "m")
            group(groups, "LinearVelocity", f"{port}_velocity", velocity, "m/s")
            continue
        mechanical = SubElement(groups, "LinearMechanicalPort", name=port)
        group(mechanical, "Force", f"{port}_force", [f"{port}.f{axis}" for axis in AXES], "N")
        group(mechanical, "LinearVelocity", f"{port}_velocity", velocity, "m/s")
        group(groups, "LinearDisplacement", f"{port}_position", position, "m")
    return b'<?xml version="1.0" encoding="utf-8"?>\n' + tostring(root)
