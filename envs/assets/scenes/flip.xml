<mujoco model="flip">
  <include file="../xarm7_hand/xarm7_hand.xml"/>
  <include file="common.xml"/>
  <!-- grasps: the noslip solver stops the slow slip creep of soft contacts under a sustained squeeze -->
  <option noslip_iterations="5"/>
  <worldbody>
    <!-- a cup lying on its side; its local z axis is the cup's axis (bottom at -z) -->
    <body name="cup" pos="0.45 0 0.035" quat="0.7071068 0.7071068 0 0">
      <freejoint name="cup"/>
      <geom name="cup_wall" type="cylinder" size="0.034 0.045" rgba="0.2 0.45 0.85 1" mass="0.1" friction="1.5 0.02 0.002" condim="4"/>
      <geom name="cup_bottom" type="cylinder" size="0.036 0.004" pos="0 0 -0.045" rgba="0.1 0.2 0.5 1" mass="0.03"/>
      <geom name="cup_rim" type="cylinder" size="0.036 0.003" pos="0 0 0.045" rgba="0.9 0.9 0.95 1" mass="0.01"/>
    </body>
  </worldbody>
</mujoco>
