<!--
  UFACTORY xArm7 with a 6-actuator, 5-finger dexterous hand in the style of the Inspire RH56.
  Written for lerobot-policy-orthoskill from published specifications (not copied from another model):
  * arm kinematics: the xArm7 modified-DH table of the UFACTORY user manual / xarm_ros URDF
    (d1 = 0.267, a3 = 0.0525, a4 = 0.0775, d5 = 0.3425, a6 = 0.076, d7 = 0.097, link offset 0.293 m),
    joint limits and link masses from the same URDF; geometry is primitives sized to the links;
  * hand: thumb rotation + thumb bend, one actuator per other finger; each finger's distal joint is
    coupled to its proximal one by an equality constraint (the real hand uses linkages). The thumb
    stands 7 cm out of the palm face so that, bent, it opposes the fingers around a ~7 cm object.
  Frames: world z up; the arm base is at the origin. The tool site "tcp" is the grasp point in front of the palm at mid-finger height, z pointing
  out of the flange (approach direction), y pointing out of the palm face (where the fingers close).
-->
<mujoco model="xarm7_hand">
  <compiler angle="radian" autolimits="true"/>

  <default>
    <default class="xarm7">
      <!-- joints 1, 3, 5, 7 turn through ±2π; joints 2, 4, 6 override the range, their actuators the ctrlrange -->
      <joint axis="0 0 1" range="-6.2832 6.2832" damping="2" armature="0.1" frictionloss="0.1"/>
      <!-- robot geoms: contype 2 / conaffinity 1 collide with the scene but not with each other -->
      <geom type="capsule" rgba="0.92 0.92 0.92 1" contype="2" conaffinity="1" group="2"/>
      <position ctrlrange="-6.2832 6.2832" forcerange="-50 50"/>
      <default class="size1">
        <position kp="1500" kv="150"/>
      </default>
      <default class="size2">
        <position kp="900" kv="90" forcerange="-32 32"/>
      </default>
      <default class="size3">
        <position kp="400" kv="40" forcerange="-20 20"/>
      </default>
    </default>
    <default class="hand">
      <joint damping="0.05" armature="0.001" limited="true"/>
      <geom type="capsule" rgba="0.2 0.2 0.22 1" friction="1.5 0.02 0.002" condim="4" solref="0.004 1" contype="2" conaffinity="1" group="2"/>
      <position kp="8" kv="0.4" forcerange="-6 6"/>
      <!-- index, middle, ring, pinky: flex about -x, closing toward +y (the palm face) -->
      <default class="finger">
        <joint axis="-1 0 0"/>
        <default class="finger_proximal">
          <joint range="0 1.5"/>
          <position ctrlrange="0 1.5"/>
        </default>
        <default class="finger_distal">
          <joint range="0 1.7"/>
        </default>
      </default>
      <!-- thumb bend and its coupled distal joint flex about +x, toward the fingers -->
      <default class="thumb_flexion">
        <joint axis="1 0 0"/>
      </default>
    </default>
  </default>

  <worldbody>
    <body name="link_base" childclass="xarm7" gravcomp="1">
      <geom name="base" type="cylinder" size="0.065 0.07" pos="0 0 0.07" mass="2.7"/>
      <body name="link1" pos="0 0 0.267" gravcomp="1">
        <joint name="joint1"/>
        <geom fromto="0 0 -0.12 0 0 0" size="0.05" mass="2.382"/>
        <body name="link2" quat="0.7071068 -0.7071068 0 0" gravcomp="1">
          <joint name="joint2" range="-2.059 2.0944"/>
          <geom fromto="0 0 0 0 -0.293 0" size="0.045" mass="1.869"/>
          <body name="link3" pos="0 -0.293 0" quat="0.7071068 0.7071068 0 0" gravcomp="1">
            <joint name="joint3"/>
            <geom fromto="0 0 -0.02 0.0525 0 0" size="0.042" mass="1.6383"/>
            <body name="link4" pos="0.0525 0 0" quat="0.7071068 0.7071068 0 0" gravcomp="1">
              <joint name="joint4" range="-0.19198 3.927"/>
              <geom fromto="0 0 0 0.0775 -0.3425 0" size="0.04" mass="1.7269"/>
              <body name="link5" pos="0.0775 -0.3425 0" quat="0.7071068 0.7071068 0 0" gravcomp="1">
                <joint name="joint5"/>
                <geom fromto="0 0 -0.03 0 0 0.03" size="0.038" mass="1.0"/>
                <body name="link6" quat="0.7071068 0.7071068 0 0" gravcomp="1">
                  <joint name="joint6" range="-1.69297 3.14159"/>
                  <geom fromto="0 0 0 0.076 0.097 0" size="0.038" mass="1.3045"/>
                  <body name="link7" pos="0.076 0.097 0" quat="0.7071068 -0.7071068 0 0" gravcomp="1">
                    <joint name="joint7"/>
                    <geom type="cylinder" size="0.04 0.01" pos="0 0 0.005" mass="0.17"/>
                    <camera name="wrist" pos="-0.03 0.075 0.04" xyaxes="1 0 0 0 -0.95 0.3" fovy="80"/>
                    <body name="palm" pos="0 0 0.012" childclass="hand" gravcomp="1">
                      <geom name="palm" type="box" size="0.042 0.016 0.048" pos="0 0 0.048" mass="0.35" rgba="0.25 0.25 0.28 1"/>
                      <site name="tcp" pos="0 0.045 0.13" size="0.006" rgba="1 0 0 0.5" group="3"/>
                      <!-- four fingers on the palm's top edge, closing toward +y -->
                      <body name="index" pos="0.03 0 0.096" gravcomp="1">
                        <joint name="index_proximal" class="finger_proximal"/>
                        <geom fromto="0 0 0 0 0 0.042" size="0.0085" mass="0.012"/>
                        <body name="index_distal" pos="0 0 0.042" gravcomp="1">
                          <joint name="index_distal" class="finger_distal"/>
                          <geom name="index_tip" fromto="0 0 0 0 0 0.036" size="0.008" mass="0.008"/>
                        </body>
                      </body>
                      <body name="middle" pos="0.01 0 0.098" gravcomp="1">
                        <joint name="middle_proximal" class="finger_proximal"/>
                        <geom fromto="0 0 0 0 0 0.046" size="0.0085" mass="0.012"/>
                        <body name="middle_distal" pos="0 0 0.046" gravcomp="1">
                          <joint name="middle_distal" class="finger_distal"/>
                          <geom name="middle_tip" fromto="0 0 0 0 0 0.038" size="0.008" mass="0.008"/>
                        </body>
                      </body>
                      <body name="ring" pos="-0.01 0 0.097" gravcomp="1">
                        <joint name="ring_proximal" class="finger_proximal"/>
                        <geom fromto="0 0 0 0 0 0.043" size="0.0085" mass="0.012"/>
                        <body name="ring_distal" pos="0 0 0.043" gravcomp="1">
                          <joint name="ring_distal" class="finger_distal"/>
                          <geom name="ring_tip" fromto="0 0 0 0 0 0.036" size="0.008" mass="0.008"/>
                        </body>
                      </body>
                      <body name="pinky" pos="-0.03 0 0.094" gravcomp="1">
                        <joint name="pinky_proximal" class="finger_proximal"/>
                        <geom fromto="0 0 0 0 0 0.036" size="0.008" mass="0.01"/>
                        <body name="pinky_distal" pos="0 0 0.036" gravcomp="1">
                          <joint name="pinky_distal" class="finger_distal"/>
                          <geom name="pinky_tip" fromto="0 0 0 0 0 0.03" size="0.0075" mass="0.006"/>
                        </body>
                      </body>
                      <!-- thumb: out of the palm face by 7 cm, then along the fingers; bending closes it toward them -->
                      <body name="thumb" pos="0.02 0.02 0.07" gravcomp="1">
                        <joint name="thumb_rotation" axis="0 0 1" range="0 1.4"/>
                        <geom fromto="0 0 0 0 0.07 0" size="0.01" mass="0.02"/>
                        <body name="thumb_proximal" pos="0 0.07 0" gravcomp="1">
                          <joint name="thumb_bend" class="thumb_flexion" range="0 1.0"/>
                          <geom fromto="0 0 0 0 0 0.065" size="0.0095" mass="0.012"/>
                          <body name="thumb_distal" pos="0 0 0.065" gravcomp="1">
                            <joint name="thumb_distal" class="thumb_flexion" range="0 1.2"/>
                            <geom name="thumb_tip" fromto="0 0 0 0 -0.004 0.045" size="0.009" mass="0.008"/>
                          </body>
                        </body>
                      </body>
                    </body>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <equality>
    <joint joint1="index_distal" joint2="index_proximal" polycoef="0 1.1 0 0 0" solref="0.005 1"/>
    <joint joint1="middle_distal" joint2="middle_proximal" polycoef="0 1.1 0 0 0" solref="0.005 1"/>
    <joint joint1="ring_distal" joint2="ring_proximal" polycoef="0 1.1 0 0 0" solref="0.005 1"/>
    <joint joint1="pinky_distal" joint2="pinky_proximal" polycoef="0 1.1 0 0 0" solref="0.005 1"/>
    <joint joint1="thumb_distal" joint2="thumb_bend" polycoef="0 1.2 0 0 0" solref="0.005 1"/>
  </equality>

  <actuator>
    <position name="joint1" joint="joint1" class="size1"/>
    <position name="joint2" joint="joint2" class="size1" ctrlrange="-2.059 2.0944"/>
    <position name="joint3" joint="joint3" class="size2"/>
    <position name="joint4" joint="joint4" class="size2" ctrlrange="-0.19198 3.927"/>
    <position name="joint5" joint="joint5" class="size2"/>
    <position name="joint6" joint="joint6" class="size3" ctrlrange="-1.69297 3.14159"/>
    <position name="joint7" joint="joint7" class="size3"/>
    <position name="thumb_rotation" joint="thumb_rotation" class="hand" ctrlrange="0 1.4"/>
    <position name="thumb_bend" joint="thumb_bend" class="hand" ctrlrange="0 1.0"/>
    <position name="index" joint="index_proximal" class="finger_proximal"/>
    <position name="middle" joint="middle_proximal" class="finger_proximal"/>
    <position name="ring" joint="ring_proximal" class="finger_proximal"/>
    <position name="pinky" joint="pinky_proximal" class="finger_proximal"/>
  </actuator>

  <!--
    home: the tool point "tcp" at (0.35, 0, 0.25) m pointing straight down, hand open; ArmHand reads its arm posture
    from here. The arm's seven values are what robot.py's ArmHand.solve_ik gives from HOME_GUESS (200 iterations,
    null-space pull toward HOME_GUESS), written with full float64 precision so that every env's initial state and every
    recorded demo stay bit-identical; tests/envs/test_envs.py re-solves it and checks that the two agree.
    qpos holds the robot's own 18 joints (the arm's 7, then the hand's 11); MuJoCo fills in the joints a scene adds
    after the robot (3.3.6 and newer accept a keyframe shorter than nq; older versions refuse to compile such a scene).
    ctrl holds the arm's position targets (the same posture) and the hand's open targets.
  -->
  <keyframe>
    <key name="home" qpos="0.04085805599833277 -0.4079122040506421 0.07683212152661525 0.7477294853603804 0.03337127921554914 1.1549271949811402 0.09786780122753401 0 0 0 0 0 0 0 0 0 0 0" ctrl="0.04085805599833277 -0.4079122040506421 0.07683212152661525 0.7477294853603804 0.03337127921554914 1.1549271949811402 0.09786780122753401 0 0 0 0 0 0"/>
  </keyframe>
</mujoco>
