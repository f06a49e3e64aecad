<!--
  stack: a 6-DoF arm with a parallel-jaw gripper picks a 4 cm red cube and stacks it on a 4 cm blue base cube.

  The arm, gripper, cube, table, lights and cameras are those of scenes/cube/cube.xml (same bodies, classes,
  contact parameters and actuators); only the target differs: a static base cube (a body welded to the world,
  moved and turned per episode through body_pos and body_quat) instead of the plate. Its MJCF orientation is
  the identity (the episode's yaw replaces it).

  Frames: world = robot base frame, table top at z = 0, x points away from the robot.
  Arm: yaw (joint1), shoulder pitch (joint2), elbow pitch (joint3), forearm roll (joint4), wrist pitch
  (joint5), hand roll (joint6); joints 4-6 intersect (spherical wrist). All links are primitives and
  only the gripper (palm, fingers) collides. The hand's +z points out of the palm toward the
  fingertips; the fingers slide along the hand's y. At all-zero joints the arm points straight up.
  Gripper: one position actuator on the tendon `gripper_opening` = finger_left + finger_right [m]
  (the opening between the pads), with the fingers kept symmetric by an equality constraint.
  Collision bits: 1 = environment (table, base cube, floor), 2 = object (cube), 4 = gripper (palm,
  fingers). contype/conaffinity: env 1/6, cube 2/5, gripper 4/3, arm 0/0, so fingers never touch
  each other and static geoms never touch each other.
-->
<mujoco model="stack">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.002" integrator="implicitfast" cone="elliptic" impratio="10"/>
  <size memory="2M"/>

  <visual>
    <global offwidth="640" offheight="480"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.35 0.35 0.35" specular="0 0 0"/>
    <quality shadowsize="0"/>
  </visual>

  <default>
    <default class="arm">
      <joint type="hinge" damping="40" armature="0.1"/>
      <geom contype="0" conaffinity="0" rgba="0.62 0.63 0.66 1"/>
      <position kp="900" inheritrange="1"/>
      <default class="wrist">
        <joint damping="8" armature="0.05"/>
        <position kp="300" inheritrange="1"/>
      </default>
      <default class="dark">
        <geom rgba="0.25 0.26 0.28 1"/>
      </default>
      <default class="gripper">
        <geom contype="4" conaffinity="3" condim="4" friction="1.5 0.02 0.0001" rgba="0.2 0.2 0.22 1"/>
        <joint type="slide" damping="40" armature="0.01" range="0 0.041"/>
      </default>
    </default>
    <default class="env">
      <geom contype="1" conaffinity="6" condim="3" friction="1 0.005 0.0001"/>
    </default>
  </default>

  <asset>
    <texture name="floor_tex" type="2d" builtin="checker" width="64" height="64" rgb1="0.32 0.34 0.38"
             rgb2="0.26 0.28 0.32"/>
    <material name="floor_mat" texture="floor_tex" texrepeat="8 8"/>
  </asset>

  <worldbody>
    <light name="key" directional="true" pos="0.4 -0.6 1.8" dir="-0.1 0.35 -1" diffuse="0.55 0.55 0.55"
           specular="0.1 0.1 0.1" castshadow="false"/>
    <light name="fill" directional="true" pos="1.2 0.8 1.2" dir="-0.6 -0.4 -1" diffuse="0.25 0.25 0.25"
           specular="0 0 0" castshadow="false"/>

    <geom name="floor" class="env" type="plane" pos="0 0 -0.75" size="0 0 0.05" material="floor_mat"/>
    <geom name="table" class="env" type="box" pos="0.30 0 -0.025" size="0.55 0.55 0.025" rgba="0.5 0.47 0.43 1"/>

    <!-- Target: the base cube; its body position and yaw are set per episode (model.body_pos, body_quat). -->
    <body name="base_cube" pos="0.35 0 0">
      <geom name="base_cube_geom" class="env" type="box" pos="0 0 0.02" size="0.02 0.02 0.02" condim="4"
            friction="1.5 0.02 0.0001" rgba="0.15 0.35 0.85 1"/>
    </body>

    <body name="cube" pos="0.5 0 0.02">
      <freejoint name="cube_free"/>
      <geom name="cube_geom" type="box" size="0.02 0.02 0.02" mass="0.08" contype="2" conaffinity="5" condim="4"
            friction="1.5 0.02 0.0001" rgba="0.86 0.12 0.1 1"/>
    </body>

    <!-- Scene camera: its pose and fovy are set per episode (cam_pos, cam_quat, cam_fovy). -->
    <camera name="scene" mode="fixed" pos="1.0364 0 0.7364" xyaxes="0 1 0 -0.707 0 0.707" fovy="45"/>

    <body name="base" childclass="arm">
      <geom name="base_geom" class="dark" type="cylinder" pos="0 0 0.03" size="0.075 0.03"/>
      <body name="link1" pos="0 0 0.06" gravcomp="1">
        <joint name="joint1" axis="0 0 1" range="-2.9 2.9"/>
        <geom type="cylinder" fromto="0 0 0 0 0 0.12" size="0.05" mass="1.5"/>
        <body name="link2" pos="0 0 0.14" gravcomp="1">
          <joint name="joint2" axis="0 1 0" range="-1.7 2.0"/>
          <geom class="dark" type="cylinder" fromto="0 -0.06 0 0 0.06 0" size="0.05" mass="0.5"/>
          <geom type="capsule" fromto="0 0 0 0 0 0.4" size="0.04" mass="1.5"/>
          <body name="link3" pos="0 0 0.4" gravcomp="1">
            <joint name="joint3" axis="0 1 0" range="-0.3 2.8" damping="30"/>
            <geom class="dark" type="cylinder" fromto="0 -0.05 0 0 0.05 0" size="0.045" mass="0.4"/>
            <geom type="capsule" fromto="0 0 0 0 0 0.1" size="0.035" mass="0.6"/>
            <body name="link4" pos="0 0 0.1" gravcomp="1">
              <joint name="joint4" class="wrist" axis="0 0 1" range="-2.9 2.9"/>
              <geom type="capsule" fromto="0 0 0 0 0 0.25" size="0.03" mass="0.8"/>
              <body name="link5" pos="0 0 0.25" gravcomp="1">
                <joint name="joint5" class="wrist" axis="0 1 0" range="-2.3 2.3"/>
                <geom class="dark" type="cylinder" fromto="0 -0.04 0 0 0.04 0" size="0.035" mass="0.3"/>
                <body name="hand" gravcomp="1">
                  <joint name="joint6" class="wrist" axis="0 0 1" range="-2.9 2.9"/>
                  <geom name="flange" type="cylinder" fromto="0 0 0 0 0 0.06" size="0.03" mass="0.2"/>
                  <geom name="palm" class="gripper" type="box" pos="0 0 0.07" size="0.025 0.056 0.01" mass="0.2"/>
                  <site name="tcp" pos="0 0 0.115" size="0.005" rgba="1 1 0 0"/>
                  <!-- Looks from the palm's side (hand -x) past the fingertips (hand +z). -->
                  <camera name="wrist" mode="fixed" pos="-0.06 0 0.085" xyaxes="0 1 0 0.886 0 -0.463" fovy="75"/>
                  <body name="finger_left" pos="0 0 0.08" gravcomp="1">
                    <joint name="finger_left" class="gripper" axis="0 1 0"/>
                    <geom name="finger_left_geom" class="gripper" type="box" pos="0 0.005 0.025" size="0.01 0.005 0.025"
                          mass="0.03"/>
                  </body>
                  <body name="finger_right" pos="0 0 0.08" gravcomp="1">
                    <joint name="finger_right" class="gripper" axis="0 -1 0"/>
                    <geom name="finger_right_geom" class="gripper" type="box" pos="0 -0.005 0.025"
                          size="0.01 0.005 0.025" mass="0.03"/>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <tendon>
    <fixed name="gripper_opening">
      <joint joint="finger_left" coef="1"/>
      <joint joint="finger_right" coef="1"/>
    </fixed>
  </tendon>

  <equality>
    <joint name="finger_sync" joint1="finger_left" joint2="finger_right" polycoef="0 1 0 0 0" solref="0.005 1"
           solimp="0.95 0.99 0.001"/>
  </equality>

  <actuator>
    <position name="act1" class="arm" joint="joint1"/>
    <position name="act2" class="arm" joint="joint2"/>
    <position name="act3" class="arm" joint="joint3"/>
    <position name="act4" class="wrist" joint="joint4"/>
    <position name="act5" class="wrist" joint="joint5"/>
    <position name="act6" class="wrist" joint="joint6"/>
    <!-- ctrl = commanded opening [m]; closed (0) on a 4 cm cube squeezes with 200 * 0.04 = 8 N. -->
    <position name="gripper" tendon="gripper_opening" kp="200" ctrlrange="0 0.08" forcerange="-20 20"/>
  </actuator>
</mujoco>
