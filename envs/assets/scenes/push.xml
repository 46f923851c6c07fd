<mujoco model="push">
  <include file="../xarm7_hand/xarm7_hand.xml"/>
  <include file="common.xml"/>
  <worldbody>
    <body name="sponge" pos="0.45 0.15 0.0075">
      <geom name="sponge" type="box" size="0.07 0.07 0.0075" rgba="0.95 0.85 0.2 1" friction="1.2 0.01 0.001"/>
    </body>
    <!-- a tripod-like object: a top disk on three splayed legs -->
    <body name="tripod" pos="0.45 -0.1 0.05">
      <freejoint name="tripod"/>
      <geom name="tripod_top" type="cylinder" size="0.04 0.008" pos="0 0 0.02" rgba="0.2 0.6 0.6 1" mass="0.08"/>
      <geom type="capsule" fromto="0 0 0.02 0.035 0 -0.035" size="0.007" rgba="0.2 0.5 0.5 1" mass="0.02" friction="0.4 0.01 0.001"/>
      <geom type="capsule" fromto="0 0 0.02 -0.0175 0.0303 -0.035" size="0.007" rgba="0.2 0.5 0.5 1" mass="0.02" friction="0.4 0.01 0.001"/>
      <geom type="capsule" fromto="0 0 0.02 -0.0175 -0.0303 -0.035" size="0.007" rgba="0.2 0.5 0.5 1" mass="0.02" friction="0.4 0.01 0.001"/>
    </body>
  </worldbody>
</mujoco>
