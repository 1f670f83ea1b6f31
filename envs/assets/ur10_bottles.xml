<!--
  rcnmp/BottlePassingUR10-v0: a UR10 arm passing a held bottle between two standing bottles
  (RC-NMP paper IV.C; docs/environments.md). The project's own model; nothing here is downloaded.

  Kinematics and inertia: Universal Robots, "DH parameters for calculations of kinematics and
  dynamics" (UR support article, universal-robots.com/articles/ur/application-installation/
  dh-parameters-for-calculations-of-kinematics-and-dynamics/), UR10 column:
      d1 = 0.1273, a2 = -0.612, a3 = -0.5723, d4 = 0.163941, d5 = 0.1157, d6 = 0.0922 (m)
      alpha = pi/2, 0, 0, pi/2, -pi/2, 0
      link masses 7.1, 12.7, 4.27, 2.0, 2.0, 0.365 (kg)
      centres of mass in the DH link frames
      [0.021, 0, 0.027], [0.38, 0, 0.158], [0.24, 0, 0.068], [0, 0.007, 0.018],
      [0, 0.007, 0.018], [0, 0, -0.026] (m)
  Body i below carries link i: its frame is DH frame i-1 turned by theta_i about its z axis (the
  joint axis), and its child sits at Tz(d_i) Tx(a_i) Rx(alpha_i). The inertial positions are the
  article's centres of mass mapped through that transform. The article gives no inertia tensors:
  diaginertia are those of solid cylinders of each link's size and mass (an approximation).
  The offsets of the link tubes along the joint axes (0.220941 at the shoulder, -0.1719 at the
  elbow, 0.1149 at the wrist; they sum to d4), as in ROS-Industrial's ur_description model of the
  UR10, only place the collision geometry: the kinematics is the DH table's alone.

  Joints: armature is an estimate of the reflected rotor inertia (UR does not publish it);
  actuatorfrcrange is the UR10's rated joint torque (330, 330, 150, 56, 56, 56 N m).

  Actuators: each joint has a position servo (kp, ctrl = target angle) and a velocity servo
  (kv, ctrl = target velocity), together tau = kp (q* - q) + kv (qdot* - qdot), clamped to the
  joint torque. Gravity is compensated exactly (gravcomp="1" on the robot bodies and the held
  bottle), as the UR controller compensates it with its dynamic model, so the servos track with
  no steady-state sag. The integrator is implicitfast: the kv damping is implicit, which keeps
  the loops stable at the 10 ms physics step (the environment sets the step it uses).

  Sleeping is enabled and the standing bottles start asleep (sleep="init"): at rest they cost
  no contacts; the first contact with the awake arm wakes them, after which they move exactly as
  if they had been awake all along. The environment moves their default pose (qpos0, which for
  free joints is only the initial pose) to where it places them.

  Frames: the world frame is the table frame, its origin on the table top; the task points lie
  at x in [0.3, 0.7], y in [-0.45, 0.45]. The base sits at (-0.15, 0), its axes the world's, so
  the arm at all-zero joint angles stretches along -x, away from the bottles (the sleep="init"
  bottles must not be touched in that default configuration); over the task area the shoulder
  pan is about 120 to 210 degrees. From there every task point is reached with the tool down at
  a Jacobian condition number of at most about 8.

  Collision (contype / conaffinity bits): 1 standing bottles' cylinders, 2 table top, 4 robot and
  held bottle, 8 standing bottles' sides. A bottle stands on the table with its cylinder; its
  sides (and the held bottle) are capsules of the same radius spanning the same height: MuJoCo's
  capsule pair gives a contact at each end of the overlap, so a push acts over the bottle's
  height, where its convex cylinder pair gives a single contact that jumps between the rims.
  The robot touches only the bottles' sides, the table only their cylinders, and the bottles
  touch each other: there are no self-contacts or robot-table contacts to compute.
-->
<mujoco model="ur10_bottles">
  <compiler angle="degree" autolimits="true"/>
  <option timestep="0.01" integrator="implicitfast" iterations="20" ls_iterations="10">
    <flag energy="disable" sleep="enable"/>
  </option>

  <visual>
    <global offwidth="1280" offheight="960"/>
    <quality shadowsize="2048"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.5 0.5 0.5" specular="0.1 0.1 0.1"/>
  </visual>

  <asset>
    <texture name="sky" type="skybox" builtin="gradient" rgb1="0.75 0.82 0.9" rgb2="0.35 0.4 0.5"
             width="256" height="256"/>
    <texture name="floor" type="2d" builtin="checker" rgb1="0.55 0.55 0.55" rgb2="0.45 0.45 0.45"
             width="256" height="256"/>
    <material name="floor" texture="floor" texrepeat="8 8" reflectance="0.05"/>
    <material name="table" rgba="0.72 0.55 0.38 1"/>
    <material name="leg" rgba="0.3 0.3 0.3 1"/>
    <material name="ur_blue" rgba="0.45 0.62 0.8 1"/>
    <material name="ur_grey" rgba="0.78 0.78 0.8 1"/>
    <material name="ur_dark" rgba="0.2 0.2 0.22 1"/>
    <material name="bottle" rgba="0.15 0.55 0.25 0.9"/>
    <material name="held" rgba="0.85 0.3 0.15 0.95"/>
    <material name="cap" rgba="0.95 0.95 0.95 1"/>
  </asset>

  <default>
    <default class="robot">
      <joint armature="0.1" damping="1" range="-360 360"/>
      <geom contype="4" conaffinity="0" friction="0.5 0.005 0.0001" material="ur_grey"/>
      <default class="shell">
        <geom material="ur_blue"/>
      </default>
    </default>
    <default class="bottle">
      <geom type="cylinder" size="0.03 0.1" contype="1" conaffinity="2" mass="0.4"
            friction="0.5 0.005 0.0001" material="bottle"/>
      <!-- side contacts: a capsule the bottle's height (0 to 0.2 m), hidden (group 3) -->
      <default class="bottle_side">
        <geom type="capsule" size="0.03 0.07" contype="8" conaffinity="12" mass="0" group="3"
              rgba="0.15 0.55 0.25 0.3"/>
      </default>
    </default>
  </default>

  <worldbody>
    <light name="key" pos="0.6 -0.8 2.2" dir="-0.2 0.35 -1" diffuse="0.55 0.55 0.55"
           castshadow="true"/>
    <camera name="overview" pos="1.2 -0.95 1.2" xyaxes="0.726 0.6877 0 -0.3897 0.4114 0.8239"
            fovy="50"/>
    <camera name="top" pos="0.4 0 2.2" xyaxes="0 -1 0 1 0 0" fovy="45"/>

    <geom name="floor" type="plane" pos="0 0 -0.75" size="3 3 0.1" material="floor"
          contype="0" conaffinity="0"/>
    <!-- the table: a visual box, and an invisible plane at its top that the bottles stand on -->
    <geom name="table_visual" type="box" pos="0.3 0 -0.02" size="0.7 0.75 0.02" material="table"
          contype="0" conaffinity="0"/>
    <geom name="table_top" type="plane" size="0.7 0.75 0.1" pos="0.3 0 0" rgba="0 0 0 0"
          contype="2" conaffinity="0" friction="0.5 0.005 0.0001"/>
    <geom type="box" pos="-0.35 -0.7 -0.385" size="0.03 0.03 0.345" material="leg"
          contype="0" conaffinity="0"/>
    <geom type="box" pos="-0.35 0.7 -0.385" size="0.03 0.03 0.345" material="leg"
          contype="0" conaffinity="0"/>
    <geom type="box" pos="0.95 -0.7 -0.385" size="0.03 0.03 0.345" material="leg"
          contype="0" conaffinity="0"/>
    <geom type="box" pos="0.95 0.7 -0.385" size="0.03 0.03 0.345" material="leg"
          contype="0" conaffinity="0"/>

    <!-- the UR10 -->
    <body name="base" pos="-0.15 0 0" childclass="robot">
      <geom name="base_mount" type="cylinder" fromto="0 0 0 0 0 0.05" size="0.09"
            material="ur_dark" contype="0"/>
      <body name="shoulder_link" gravcomp="1">
        <joint name="shoulder_pan" axis="0 0 1" armature="0.5" actuatorfrcrange="-330 330"/>
        <inertial pos="0.021 -0.027 0.1273" mass="7.1" diaginertia="0.029 0.029 0.02"/>
        <geom name="shoulder_column" type="cylinder" fromto="0 0 0.05 0 0 0.17" size="0.075"
              class="shell"/>
        <geom name="shoulder_housing" type="cylinder" fromto="0 0.03 0.1273 0 -0.26 0.1273"
              size="0.075" class="shell"/>
        <body name="upper_arm_link" pos="0 0 0.1273" euler="90 0 0" gravcomp="1">
          <joint name="shoulder_lift" axis="0 0 1" armature="0.5" actuatorfrcrange="-330 330"/>
          <inertial pos="-0.232 0 0.158" mass="12.7" diaginertia="0.023 0.408 0.408"/>
          <geom name="upper_arm" type="capsule" fromto="-0.06 0 0.220941 -0.55 0 0.220941"
                size="0.06"/>
          <body name="forearm_link" pos="-0.612 0 0" gravcomp="1">
            <joint name="elbow" axis="0 0 1" armature="0.3" actuatorfrcrange="-150 150"/>
            <inertial pos="-0.3323 0 0.068" mass="4.27" diaginertia="0.0043 0.119 0.119"/>
            <geom name="elbow_housing" type="cylinder" fromto="0 0 0.01 0 0 0.28" size="0.062"
                  class="shell"/>
            <geom name="forearm" type="capsule" fromto="-0.06 0 0.049041 -0.52 0 0.049041"
                  size="0.045"/>
            <body name="wrist_1_link" pos="-0.5723 0 0" gravcomp="1">
              <joint name="wrist_1" axis="0 0 1" actuatorfrcrange="-56 56"/>
              <inertial pos="0 -0.018 0.170941" mass="2" diaginertia="0.0045 0.0045 0.0035"/>
              <geom name="wrist_1_housing" type="cylinder" fromto="0 0 0.0 0 0 0.2" size="0.046"
                    class="shell"/>
              <body name="wrist_2_link" pos="0 0 0.163941" euler="90 0 0" gravcomp="1">
                <joint name="wrist_2" axis="0 0 1" actuatorfrcrange="-56 56"/>
                <inertial pos="0 0.018 0.1087" mass="2" diaginertia="0.0045 0.0045 0.0035"/>
                <geom name="wrist_2_housing" type="cylinder" fromto="0 0 0.04 0 0 -0.05"
                      size="0.046"/>
                <body name="wrist_3_link" pos="0 0 0.1157" euler="-90 0 0" gravcomp="1">
                  <joint name="wrist_3" axis="0 0 1" actuatorfrcrange="-56 56"/>
                  <inertial pos="0 0 0.0662" mass="0.365" diaginertia="0.00023 0.00023 0.00037"/>
                  <geom name="wrist_3_housing" type="cylinder" fromto="0 0 -0.045 0 0 0.0822"
                        size="0.046" class="shell"/>
                  <geom name="flange" type="cylinder" fromto="0 0 0.0822 0 0 0.0922" size="0.032"
                        material="ur_dark"/>
                  <site name="flange" pos="0 0 0.0922" size="0.005"/>
                  <!-- the held bottle (radius 3 cm) on a 1 cm adapter, pointing along the flange
                       axis; with the tool down its body spans the standing bottles' height -->
                  <body name="held_bottle" pos="0 0 0.1022" gravcomp="1">
                    <geom name="held_bottle_visual" type="cylinder" pos="0 0 0.1"
                          size="0.03 0.1" mass="0.4" material="held" contype="0"/>
                    <geom name="held_bottle" type="capsule" pos="0 0 0.1" size="0.03 0.07"
                          mass="0" group="3" rgba="0.85 0.3 0.15 0.3"/>
                    <site name="held_bottle" pos="0 0 0.1" size="0.005" rgba="1 1 1 0"/>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>

    <!-- the standing bottles; the environment places them on the table at reset -->
    <body name="bottle_0" pos="0.5 -0.2 0.1" sleep="init">
      <freejoint name="bottle_0"/>
      <geom name="bottle_0" class="bottle"/>
      <geom name="bottle_0_side" class="bottle_side"/>
      <geom type="cylinder" pos="0 0 0.105" size="0.012 0.005" contype="0" conaffinity="0"
            mass="0" material="cap"/>
    </body>
    <body name="bottle_1" pos="0.5 0 0.1" sleep="init">
      <freejoint name="bottle_1"/>
      <geom name="bottle_1" class="bottle"/>
      <geom name="bottle_1_side" class="bottle_side"/>
      <geom type="cylinder" pos="0 0 0.105" size="0.012 0.005" contype="0" conaffinity="0"
            mass="0" material="cap"/>
    </body>
  </worldbody>

  <actuator>
    <position name="shoulder_pan_pos" joint="shoulder_pan" kp="6000"/>
    <position name="shoulder_lift_pos" joint="shoulder_lift" kp="6000"/>
    <position name="elbow_pos" joint="elbow" kp="3000"/>
    <position name="wrist_1_pos" joint="wrist_1" kp="500"/>
    <position name="wrist_2_pos" joint="wrist_2" kp="500"/>
    <position name="wrist_3_pos" joint="wrist_3" kp="300"/>
    <velocity name="shoulder_pan_vel" joint="shoulder_pan" kv="400"/>
    <velocity name="shoulder_lift_vel" joint="shoulder_lift" kv="400"/>
    <velocity name="elbow_vel" joint="elbow" kv="200"/>
    <velocity name="wrist_1_vel" joint="wrist_1" kv="30"/>
    <velocity name="wrist_2_vel" joint="wrist_2" kv="30"/>
    <velocity name="wrist_3_vel" joint="wrist_3" kv="20"/>
  </actuator>

  <sensor>
    <!-- contacts between the robot (held bottle included) and each standing bottle -->
    <contact name="touch_bottle_0" subtree1="base" body2="bottle_0" data="found"/>
    <contact name="touch_bottle_1" subtree1="base" body2="bottle_1" data="found"/>
  </sensor>
</mujoco>
