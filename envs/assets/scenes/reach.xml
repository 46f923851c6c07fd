<mujoco model="reach">
  <include file="../xarm7_hand/xarm7_hand.xml"/>
  <include file="common.xml"/>
  <worldbody>
    <site name="target" pos="0.45 0 0.2" size="0.02" rgba="0.1 0.8 0.2 0.6"/>
  </worldbody>
</mujoco>
