<mujoco model="touch">
  <include file="../xarm7_hand/xarm7_hand.xml"/>
  <include file="common.xml"/>
  <worldbody>
    <body name="block" pos="0.45 0 0.03">
      <geom name="block" type="box" size="0.03 0.03 0.03" rgba="0.9 0.5 0.1 1"/>
    </body>
  </worldbody>
</mujoco>
