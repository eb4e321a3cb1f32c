<?xml version="1.0" encoding="utf-8"?>
<!-- The dragged particle for libcosim / OSP tools: ParticleOnLine (order 2) pulled by
     DragController's cursor, exchanged every 10 ms. FMU paths are relative to this file:
     run `python build_fmu.py` first. Same system and parameters as DraggedParticle.ssd. -->
<OspSystemStructure xmlns="http://opensimulationplatform.com/MSMI/OSPSystemStructure" version="0.1">
  <StartTime>0.0</StartTime>
  <BaseStepSize>0.01</BaseStepSize>
  <Algorithm>fixedStep</Algorithm>
  <Simulators>
    <Simulator name="particle" source="../dist/ParticleOnLine.fmu">
      <InitialValues>
        <InitialValue variable="order"><Integer value="2"/></InitialValue>
        <InitialValue variable="k"><Real value="200"/></InitialValue>
        <InitialValue variable="h"><Real value="0.001"/></InitialValue>
        <InitialValue variable="x0"><Real value="0.3"/></InitialValue>
        <InitialValue variable="y0"><Real value="0.2"/></InitialValue>
      </InitialValues>
    </Simulator>
    <Simulator name="cursor" source="../dist/DragController.fmu">
      <InitialValues>
        <InitialValue variable="kc"><Real value="50"/></InitialValue>
        <InitialValue variable="cc"><Real value="10"/></InitialValue>
        <InitialValue variable="target_x"><Real value="1"/></InitialValue>
        <InitialValue variable="target_y"><Real value="0.5"/></InitialValue>
      </InitialValues>
    </Simulator>
  </Simulators>
  <Connections>
    <VariableConnection><Variable simulator="particle" name="x"/><Variable simulator="cursor" name="x"/></VariableConnection>
    <VariableConnection><Variable simulator="particle" name="y"/><Variable simulator="cursor" name="y"/></VariableConnection>
    <VariableConnection><Variable simulator="particle" name="vx"/><Variable simulator="cursor" name="vx"/></VariableConnection>
    <VariableConnection><Variable simulator="particle" name="vy"/><Variable simulator="cursor" name="vy"/></VariableConnection>
    <VariableConnection><Variable simulator="cursor" name="fx"/><Variable simulator="particle" name="fx"/></VariableConnection>
    <VariableConnection><Variable simulator="cursor" name="fy"/><Variable simulator="particle" name="fy"/></VariableConnection>
  </Connections>
</OspSystemStructure>
