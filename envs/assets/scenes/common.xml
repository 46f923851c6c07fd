<!-- Shared by every scene: options, fast offscreen rendering (no multisampling or shadows), floor, table, cameras. -->
<mujoco model="common">
  <option timestep="0.002" integrator="implicitfast" cone="elliptic" impratio="10"/>
  <visual>
    <quality offsamples="0" shadowsize="0"/>
    <global offwidth="640" offheight="480"/>
    <headlight diffuse="0.7 0.7 0.7" ambient="0.3 0.3 0.3" specular="0 0 0"/>
  </visual>
  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.3 0.32 0.35" rgb2="0.25 0.27 0.3" width="256" height="256"/>
    <material name="grid" texture="grid" texrepeat="6 6"/>
    <material name="table" rgba="0.55 0.42 0.3 1"/>
  </asset>
  <worldbody>
    <geom name="floor" type="plane" size="2 2 0.05" pos="0 0 -0.75" material="grid"/>
    <geom name="table" type="box" size="0.45 0.6 0.375" pos="0.45 0 -0.375" material="table" friction="1 0.01 0.001"/>
    <camera name="third_person" pos="1.0 0 0.62" xyaxes="0 1 0 -0.707 0 0.707" fovy="55"/>
  </worldbody>
</mujoco>
