<mujoco model="press">
  <include file="../xarm7_hand/xarm7_hand.xml"/>
  <include file="common.xml"/>
  <default>
    <default class="button">
      <joint type="slide" axis="0 0 1" range="-0.012 0" stiffness="80" springref="0" damping="1"/>
    </default>
  </default>
  <worldbody>
    <body name="button_a_base" pos="0.45 -0.1 0">
      <geom type="cylinder" size="0.045 0.01" pos="0 0 0.01" rgba="0.3 0.3 0.3 1"/>
      <body name="button_a" pos="0 0 0.032">
        <joint name="button_a" class="button"/>
        <geom name="button_a" type="cylinder" size="0.03 0.012" rgba="0.85 0.1 0.1 1" mass="0.05"/>
      </body>
    </body>
    <body name="button_b_base" pos="0.45 0.1 0">
      <geom type="cylinder" size="0.045 0.01" pos="0 0 0.01" rgba="0.3 0.3 0.3 1"/>
      <body name="button_b" pos="0 0 0.032">
        <joint name="button_b" class="button"/>
        <geom name="button_b" type="cylinder" size="0.03 0.012" rgba="0.1 0.3 0.9 1" mass="0.05"/>
      </body>
    </body>
  </worldbody>
</mujoco>
