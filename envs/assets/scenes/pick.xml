<mujoco model="pick">
  <include file="../xarm7_hand/xarm7_hand.xml"/>
  <include file="common.xml"/>
  <!-- grasps: the noslip solver stops the slow slip creep of soft contacts under a sustained squeeze -->
  <option noslip_iterations="5"/>
  <worldbody>
    <body name="plate" pos="0.45 0.15 0.005">
      <geom name="plate" type="cylinder" size="0.09 0.005" rgba="0.95 0.95 0.95 1"/>
      <geom type="cylinder" size="0.095 0.003" pos="0 0 0.004" rgba="0.8 0.8 0.85 1" contype="0" conaffinity="0"/>
    </body>
    <body name="apple" pos="0.45 -0.1 0.036">
      <freejoint name="apple"/>
      <geom name="apple" type="sphere" size="0.034" rgba="0.8 0.1 0.1 1" mass="0.1" friction="1.5 0.02 0.002" condim="6"/>
      <geom type="capsule" fromto="0 0 0.03 0 0 0.045" size="0.003" rgba="0.35 0.2 0.1 1" mass="0.002" contype="0" conaffinity="0"/>
    </body>
  </worldbody>
</mujoco>
