<mujoco model="push">
  <include file="../xarm7_hand/xarm7_hand.xml"/>
  <include file="common.xml"/>
  <worldbody>
    <body name="sponge" pos="0.45 0.15 0.003">
      <!-- a flat pad the tripod slides onto (no collision: a 3 mm step would stop the weighted feet) -->
      <geom name="sponge" type="box" size="0.07 0.07 0.003" rgba="0.95 0.85 0.2 1" contype="0" conaffinity="0"/>
    </body>
    <!-- a tripod-like object: a small top disk on three splayed legs with weighted feet (low centre of mass) -->
    <body name="tripod" pos="0.45 -0.1 0.039">
      <freejoint name="tripod"/>
      <geom name="tripod_top" type="cylinder" size="0.035 0.006" pos="0 0 0.015" rgba="0.2 0.6 0.6 1" mass="0.03"/>
      <geom type="capsule" fromto="0 0 0.015 0.045 0 -0.03" size="0.006" rgba="0.2 0.5 0.5 1" mass="0.01"/>
      <geom type="capsule" fromto="0 0 0.015 -0.0225 0.039 -0.03" size="0.006" rgba="0.2 0.5 0.5 1" mass="0.01"/>
      <geom type="capsule" fromto="0 0 0.015 -0.0225 -0.039 -0.03" size="0.006" rgba="0.2 0.5 0.5 1" mass="0.01"/>
      <geom type="sphere" size="0.008" pos="0.045 0 -0.03" rgba="0.1 0.3 0.3 1" mass="0.04" friction="0.3 0.01 0.001"/>
      <geom type="sphere" size="0.008" pos="-0.0225 0.039 -0.03" rgba="0.1 0.3 0.3 1" mass="0.04" friction="0.3 0.01 0.001"/>
      <geom type="sphere" size="0.008" pos="-0.0225 -0.039 -0.03" rgba="0.1 0.3 0.3 1" mass="0.04" friction="0.3 0.01 0.001"/>
    </body>
  </worldbody>
</mujoco>
