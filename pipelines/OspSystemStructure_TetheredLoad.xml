<?xml version="1.0" encoding="utf-8"?>
<!-- The tethered load for libcosim: CraneTip's port `tip` joined to the tether's motion port
     `top` by VariableGroupConnections over the OSP-IS descriptions that `stiffspring build` writes
     beside the FMUs (force and velocity as one LinearMechanicalPort, the position as a
     LinearDisplacement). FMU paths are relative to this file: build into dist/ first. The same
     system as TetheredLoad.ssd; see docs/ports.md. -->
<OspSystemStructure xmlns="http://opensimulationplatform.com/MSMI/OSPSystemStructure" version="0.1">
  <StartTime>0.0</StartTime>
  <BaseStepSize>0.02</BaseStepSize>
  <Algorithm>fixedStep</Algorithm>
  <Simulators>
    <Simulator name="crane" source="../dist/CraneTip.fmu">
      <InitialValues>
        <InitialValue variable="radius"><Real value="10"/></InitialValue>
        <InitialValue variable="slew_angle"><Real value="0.5"/></InitialValue>
        <InitialValue variable="slew_time"><Real value="4"/></InitialValue>
        <InitialValue variable="heave"><Real value="0.5"/></InitialValue>
        <InitialValue variable="heave_period"><Real value="6"/></InitialValue>
      </InitialValues>
    </Simulator>
    <Simulator name="tether" source="../dist/Tether.fmu">
      <InitialValues>
        <InitialValue variable="h"><Real value="0.001"/></InitialValue>
      </InitialValues>
    </Simulator>
  </Simulators>
  <Connections>
    <VariableGroupConnection>
      <VariableGroup simulator="crane" name="tip"/>
      <VariableGroup simulator="tether" name="top"/>
    </VariableGroupConnection>
    <VariableGroupConnection>
      <VariableGroup simulator="crane" name="tip_position"/>
      <VariableGroup simulator="tether" name="top_position"/>
    </VariableGroupConnection>
  </Connections>
</OspSystemStructure>
