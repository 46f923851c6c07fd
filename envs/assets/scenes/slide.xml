<mujoco model="slide">
  <include file="../xarm7_hand/xarm7_hand.xml"/>
  <include file="common.xml"/>
  <worldbody>
    <!-- a loose block to slide along the table (teal: not touch's fixed orange one) -->
    <body name="block" pos="0.45 0 0.03">
      <freejoint name="block"/>
      <geom name="block" type="box" size="0.03 0.03 0.03" rgba="0.1 0.6 0.6 1" mass="0.1"/>
    </body>
  </worldbody>
</mujoco>
