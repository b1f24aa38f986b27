<!-- Robot table tennis (sb3-diskill, MIT): the scene shared by both balls, a 7-DoF Barrett WAM with a
     racket, a table with a net and the goal marker. Not a model on its own: table_tennis.xml (the authors'
     ball, the default) and table_tennis_regulation.xml (an ITTF ball) include it and add the ball, its
     contact pairs and nothing else.

     Frame (the one of the authors' environment, so that the context ranges mean the same thing): the
     table is centred at the origin, its playing surface at z = 0.77 m, the net on the plane x = 0. The
     robot is mounted upside down above the x > 0 end (base at (2.1, 0, 2.0)); its half of the table is
     x > 0, the opponent's half (where the serve starts and where the return must land) is x < 0.

     WAM: Barrett's published kinematics (link frames of the DH table: 0.346 m base to shoulder,
     a3 = 0.045 m, d3 = 0.55 m, a4 = -0.045 m, d5 = 0.3 m, tool plate 0.06 m after the wrist centre),
     link masses / centres of mass / inertias from Barrett's inertial specification; joint limits as in
     the authors' model (Barrett's J1-J4; J5 -4.8..1.3 and J6 +-1.6 rounded from Barrett's values, J7
     narrowed to +-2.2), joint damping as in the authors' model, no rotor inertia, no gravity
     compensation (the PD servos sag a few cm under gravity, as the authors'). Collision geometry is
     primitive (capsules, spheres, a cylinder); the visual geoms only approximate the links' shape.

     Racket: a thin cylinder (blade radius 7.5 cm, 1.5 cm thick incl. rubbers) on a handle, its centre
     0.26 m from the wrist centre along the last joint's axis (as in the authors' model).

     Contacts are explicit pairs (every geom has contype = conaffinity = 0). Here: the distal arm with the
     table top. The ball's pairs (table, net, floor, racket, distal arm links) live in the ball's file; the
     sensors below name its geom "ball".

     Goal: a visual marker (no contact) on two slide joints, so that it is part of the state. -->
<mujoco model="table_tennis_scene">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.002" gravity="0 0 -9.81" integrator="implicitfast" cone="pyramidal">
    <flag warmstart="enable"/>
  </option>
  <size memory="2M"/>
  <visual>
    <global offwidth="640" offheight="480"/>
    <quality shadowsize="2048"/>
  </visual>
  <default>
    <geom contype="0" conaffinity="0"/>
    <default class="wam">
      <joint type="hinge" axis="0 0 1" limited="true"/>
      <geom group="1" rgba="0.78 0.78 0.8 1"/>
    </default>
    <default class="viz">
      <geom group="2"/>
    </default>
  </default>
  <asset>
    <texture name="grid" type="2d" builtin="checker" width="512" height="512" rgb1="0.22 0.24 0.28" rgb2="0.17 0.19 0.22"/>
    <material name="floor" texture="grid" texrepeat="8 8"/>
    <material name="table" rgba="0.05 0.22 0.45 1"/>
    <material name="line" rgba="0.95 0.95 0.95 1"/>
  </asset>
  <worldbody>
    <light pos="0 0 4" dir="0 0 -1" diffuse="0.8 0.8 0.8" castshadow="true"/>
    <light pos="-2 -2 3" dir="1 1 -1" diffuse="0.3 0.3 0.3" castshadow="false"/>
    <camera name="side" pos="0.5 -4.3 2.3" xyaxes="1 0 0 0 0.36 0.93" fovy="45"/>
    <camera name="behind_robot" pos="3.3 -1.6 2.5" xyaxes="0.51 0.86 0 -0.391 0.232 0.891" fovy="50"/>
    <geom name="floor" type="plane" size="6 4 0.1" material="floor"/>

    <!-- Table: 2.74 x 1.525 m, playing surface at z = 0.77 (top board 2 cm thick, centred at 0.76). -->
    <body name="table">
      <geom name="table_top" type="box" pos="0 0 0.76" size="1.37 0.7625 0.01" material="table"/>
      <geom name="net" type="box" pos="0 0 0.84625" size="0.005 0.915 0.07625" rgba="0.9 0.9 0.9 0.6"/>
      <geom class="viz" type="box" pos="0 0 0.7705" size="1.37 0.01 0.0006" material="line"/>
      <geom class="viz" type="box" pos="0 0.7525 0.7705" size="1.37 0.01 0.0006" material="line"/>
      <geom class="viz" type="box" pos="0 -0.7525 0.7705" size="1.37 0.01 0.0006" material="line"/>
      <geom class="viz" type="box" pos="1.36 0 0.7705" size="0.01 0.7625 0.0006" material="line"/>
      <geom class="viz" type="box" pos="-1.36 0 0.7705" size="0.01 0.7625 0.0006" material="line"/>
      <geom class="viz" type="box" pos="1.2 0.65 0.375" size="0.03 0.03 0.375" rgba="0.3 0.3 0.3 1"/>
      <geom class="viz" type="box" pos="1.2 -0.65 0.375" size="0.03 0.03 0.375" rgba="0.3 0.3 0.3 1"/>
      <geom class="viz" type="box" pos="-1.2 0.65 0.375" size="0.03 0.03 0.375" rgba="0.3 0.3 0.3 1"/>
      <geom class="viz" type="box" pos="-1.2 -0.65 0.375" size="0.03 0.03 0.375" rgba="0.3 0.3 0.3 1"/>
    </body>

    <!-- Ceiling mount of the WAM above the x > 0 end of the table. -->
    <geom class="viz" type="box" pos="2.1 0 2.06" size="0.25 0.25 0.02" rgba="0.35 0.35 0.38 1"/>
    <body name="wam_base" pos="2.1 0 2.0" quat="0 0 1 0" childclass="wam">
      <geom name="base_viz" type="cylinder" pos="0 0 0.12" size="0.1 0.12" rgba="0.3 0.3 0.33 1"/>
      <body name="shoulder_yaw_link" pos="0 0 0.346">
        <inertial pos="-0.00443422 -0.00066489 -0.12189039" mass="10.76768767"
                  fullinertia="0.13488033 0.0904633 0.11328369 -0.00012485 0.00213041 -0.00068555"/>
        <joint name="wam_j1" range="-2.6 2.6" damping="1.98"/>
        <geom type="cylinder" pos="0 0 -0.12" size="0.085 0.1" rgba="0.3 0.3 0.33 1"/>
        <body name="shoulder_pitch_link" quat="0.70710678 -0.70710678 0 0">
          <inertial pos="-0.00236983 -0.01542114 0.03105614" mass="3.87493756"
                    fullinertia="0.02140958 0.01558906 0.01377875 -0.00002461 0.00027172 0.0018192"/>
          <joint name="wam_j2" range="-2.0 2.0" damping="0.55"/>
          <geom type="sphere" size="0.09" rgba="0.3 0.3 0.33 1"/>
          <body name="upper_arm_link" quat="0.70710678 0.70710678 0 0">
            <inertial pos="0.00674142 -0.00003309 0.3424923" mass="1.80228141"
                      fullinertia="0.05911077 0.05927043 0.0032455 -0.00000738 0.00249612 -0.00001767"/>
            <joint name="wam_j3" range="-2.8 2.8" damping="1.65"/>
            <geom name="upper_arm" type="capsule" fromto="0 0 0.08 0 0 0.5" size="0.045"/>
            <body name="forearm_link" pos="0.045 0 0.55" quat="0.70710678 -0.70710678 0 0">
              <inertial pos="-0.04001488 -0.1327162 -0.00022942" mass="2.40016804"
                        fullinertia="0.01491672 0.00294463 0.01482922 0.00150604 0.00001741 0.00002109"/>
              <joint name="wam_j4" range="-0.9 3.1" damping="0.88"/>
              <geom type="sphere" size="0.055" rgba="0.3 0.3 0.33 1"/>
              <geom name="forearm" type="capsule" fromto="-0.045 -0.06 0 -0.045 -0.26 0" size="0.04"/>
              <body name="wrist_yaw_link" pos="-0.045 -0.3 0" quat="0.70710678 0.70710678 0 0">
                <inertial pos="0.00008921 0.00435824 -0.00511217" mass="0.12376019"
                          fullinertia="0.00005029 0.0000627 0.00007582 -0.00000005 -0.0000002 0.00000359"/>
                <joint name="wam_j5" range="-4.8 1.3" damping="0.55"/>
                <body name="wrist_pitch_link" quat="0.70710678 -0.70710678 0 0">
                  <inertial pos="-0.00012262 -0.02468336 -0.01703194" mass="0.41797364"
                            fullinertia="0.00055516 0.00045358 0.00024367 0.00000074 0.00000061 0.0000459"/>
                  <joint name="wam_j6" range="-1.6 1.6" damping="0.11"/>
                  <geom name="wrist" type="sphere" size="0.045" rgba="0.3 0.3 0.33 1"/>
                  <body name="wrist_palm_link" quat="0.70710678 0.70710678 0 0">
                    <inertial pos="-0.00007974 0.0001613 0.05176448" mass="0.06864753"
                              fullinertia="0.00003773 0.00003806 0.00007408 -0.00000019 0 0"/>
                    <joint name="wam_j7" range="-2.2 2.2" damping="0.11"/>
                    <geom type="cylinder" pos="0 0 0.045" size="0.04 0.015" rgba="0.3 0.3 0.33 1"/>
                    <!-- Racket: the blade's plane is the body's y-z plane, its normal the body's x axis. -->
                    <body name="racket" pos="0 0 0.26">
                      <inertial pos="0 0 -0.015" mass="0.18" diaginertia="0.00035 0.00025 0.00012"/>
                      <geom name="handle" type="box" pos="0 0 -0.125" size="0.012 0.014 0.05" rgba="0.55 0.35 0.2 1"/>
                      <geom name="blade" type="cylinder" size="0.075 0.0075" quat="0.70710678 0 0.70710678 0"
                            rgba="0.8 0.1 0.1 1"/>
                      <geom class="viz" type="cylinder" pos="-0.0076 0 0" size="0.0745 0.0004"
                            quat="0.70710678 0 0.70710678 0" rgba="0.08 0.08 0.08 1"/>
                      <site name="racket_center" size="0.005" rgba="1 1 1 1"/>
                    </body>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>

    <!-- Goal marker: visual only, on slide joints so that it lives in the state (no mass effect). -->
    <body name="goal" pos="0 0 0.7712">
      <joint name="goal_x" type="slide" axis="1 0 0"/>
      <joint name="goal_y" type="slide" axis="0 1 0"/>
      <geom type="cylinder" size="0.2 0.0004" rgba="0.1 0.8 0.3 0.35" mass="0.01"/>
      <geom type="cylinder" size="0.02 0.0006" rgba="0.1 0.9 0.3 1" mass="0.001"/>
    </body>
  </worldbody>

  <contact>
    <!-- The arm cannot pass through the table. -->
    <pair name="blade_table" geom1="blade" geom2="table_top" condim="3" solref="0.02 1"/>
    <pair name="wrist_table" geom1="wrist" geom2="table_top" condim="3" solref="0.02 1"/>
    <pair name="forearm_table" geom1="forearm" geom2="table_top" condim="3" solref="0.02 1"/>
  </contact>

  <actuator>
    <!-- Joint motors with the torque limits of the authors' WAM model as gear (Nm) and a normalised
         action in [-1, 1] (the authors' controller clips the normalised torque to [-1, 1]), so that their
         gains Kp = 0.5 [1 4 2 4 1 4 1], Kd = 0.5 [0.1 0.4 0.2 0.4 0.1 0.4 0.1] mean the same. The black-box
         env turns them into PD tracking servos (sb3_diskill_envs/execution.py). -->
    <motor name="m1" joint="wam_j1" gear="150" ctrlrange="-1 1" forcerange="-1 1"/>
    <motor name="m2" joint="wam_j2" gear="125" ctrlrange="-1 1" forcerange="-1 1"/>
    <motor name="m3" joint="wam_j3" gear="40" ctrlrange="-1 1" forcerange="-1 1"/>
    <motor name="m4" joint="wam_j4" gear="60" ctrlrange="-1 1" forcerange="-1 1"/>
    <motor name="m5" joint="wam_j5" gear="5" ctrlrange="-1 1" forcerange="-1 1"/>
    <motor name="m6" joint="wam_j6" gear="5" ctrlrange="-1 1" forcerange="-1 1"/>
    <motor name="m7" joint="wam_j7" gear="2" ctrlrange="-1 1" forcerange="-1 1"/>
  </actuator>

  <sensor>
    <framepos name="ball_pos" objtype="body" objname="ball"/>
    <framepos name="racket_pos" objtype="site" objname="racket_center"/>
    <!-- the blade's normal (the racket's x axis: red face +x, black face -x), for the stroke's mode label -->
    <framexaxis name="racket_normal" objtype="site" objname="racket_center"/>
    <contact name="ball_racket_contact" geom1="ball" geom2="blade" data="found" num="1"/>
    <contact name="ball_table_contact" geom1="ball" geom2="table_top" data="found" num="1"/>
    <contact name="ball_floor_contact" geom1="ball" geom2="floor" data="found" num="1"/>
  </sensor>
</mujoco>
