<!-- Box pushing with obstacle (sb3-diskill, MIT): a Franka Panda with a push rod (panda.xml, panda_rod.xml)
     pushes a box over a table to a goal pose past an obstacle (Di-SkilL appendix, "Box Pushing with
     Obstacle Task"; geometry as in the authors' fancy_gym model).

     Coordinates: robot base at the origin, table top at z = -0.02 (a plane), box and goal centres at
     z = -0.01. Box: an open container, bottom plate 0.1 x 0.1 x 0.02 m of 2 kg (friction 0.3, its contact
     parameters win against the table's) and four 0.09 m high, 0.01 m thick walls of 1 g; the wall at +x
     (blue) marks the orientation. It starts at (0.4, 0.3) turned by pi about z.
     Context-dependent geometry lives in the state so one model serves a batch: the obstacle (the same
     container shape, fixed to the table in the authors' model) sits on two slide joints with a huge
     armature and damping (1e6 kg, 1e7 N s/m: a box hitting it at 2 m/s moves it by well under 0.01 mm)
     and does not touch the table; the goal marker (x, y
     slides and a yaw hinge) has no contacts.
     Collision classes (contype / conaffinity): environment 1/0, objects 2/13, robot 4/9, jointed
     obstacles 8/0: objects touch everything, the robot touches the environment, objects and obstacles.
     Solver settings as the authors': 2 ms steps, semi-implicit Euler, Newton, elliptic friction cones,
     impratio 3 (the PD servos are stable at this step: Kd dt / I < 0.01 for every joint). -->
<mujoco model="box_pushing_obstacle">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.002" solver="Newton" cone="elliptic" impratio="3"/>
  <visual>
    <global offwidth="640" offheight="480"/>
    <quality shadowsize="2048"/>
  </visual>
  <asset>
    <model name="tool" file="panda_rod.xml"/>
    <texture name="sky" type="skybox" builtin="gradient" rgb1="0.55 0.7 0.85" rgb2="0.2 0.3 0.4" width="64" height="64"/>
    <texture name="wood" type="2d" builtin="checker" rgb1="0.8 0.66 0.46" rgb2="0.76 0.62 0.42" width="128" height="128"/>
    <material name="table" texture="wood" texrepeat="8 8"/>
  </asset>
  <default>
    <default class="env">
      <geom contype="1" conaffinity="0" friction="1 0.005 0.0001"/>
    </default>
    <default class="object">
      <geom type="box" contype="2" conaffinity="13" friction="1 0.005 0.0001" rgba="0.85 0.15 0.1 1"/>
    </default>
    <default class="obstacle">
      <geom type="box" contype="8" conaffinity="0" friction="1 0.005 0.0001" rgba="0.2 0.2 0.45 1"/>
      <joint type="slide" armature="1e6" damping="1e7"/>
    </default>
    <default class="marker">
      <geom type="box" contype="0" conaffinity="0" rgba="0.1 0.8 0.2 0.35"/>
      <joint damping="0" armature="0"/>
    </default>
  </default>

  <include file="panda.xml"/>

  <worldbody>
    <light name="top" pos="0.4 0 2.0" dir="0 0 -1" directional="true" diffuse="0.8 0.8 0.8" castshadow="true"/>
    <camera name="overview" pos="1.55 -0.15 1.25" xyaxes="0 1 0 -0.8 0 1" fovy="50"/>
    <camera name="top" pos="0.45 -0.1 1.9" xyaxes="0 -1 0 1 0 0" fovy="45"/>
    <geom name="table" class="env" type="plane" pos="0.2 0 -0.02" size="1 0.98 0.01" material="table"
          solref="0.002 1" solimp="0.999 0.999 0.001"/>

    <body name="box" pos="0.4 0.3 -0.01" quat="0 0 0 1">
      <freejoint name="box_joint"/>
      <geom name="box_bottom" class="object" size="0.05 0.05 0.01" mass="2" friction="0.3 0.001 0.0001" priority="1"/>
      <geom name="box_wall_px" class="object" pos="0.05 0 0.0485" size="0.005 0.05 0.045" mass="0.001" rgba="0.1 0.2 0.9 1"/>
      <geom name="box_wall_py" class="object" pos="0 0.05 0.0485" size="0.05 0.005 0.045" mass="0.001"/>
      <geom name="box_wall_nx" class="object" pos="-0.05 0 0.0485" size="0.005 0.05 0.045" mass="0.001"/>
      <geom name="box_wall_ny" class="object" pos="0 -0.05 0.0485" size="0.05 0.005 0.045" mass="0.001"/>
    </body>

    <!-- joint value = world coordinate minus the body position given here -->
    <body name="obstacle" pos="0.45 -0.075 -0.01" childclass="obstacle">
      <joint name="obstacle_x" axis="1 0 0"/>
      <joint name="obstacle_y" axis="0 1 0"/>
      <geom name="obstacle_bottom" size="0.05 0.05 0.01" mass="2" friction="0.3 0.001 0.0001"/>
      <geom name="obstacle_wall_px" pos="0.05 0 0.0485" size="0.005 0.05 0.045" mass="0.001"/>
      <geom name="obstacle_wall_py" pos="0 0.05 0.0485" size="0.05 0.005 0.045" mass="0.001"/>
      <geom name="obstacle_wall_nx" pos="-0.05 0 0.0485" size="0.005 0.05 0.045" mass="0.001"/>
      <geom name="obstacle_wall_ny" pos="0 -0.05 0.0485" size="0.05 0.005 0.045" mass="0.001"/>
    </body>

    <body name="goal" pos="0.45 -0.125 -0.01" childclass="marker">
      <joint name="goal_x" type="slide" axis="1 0 0"/>
      <joint name="goal_y" type="slide" axis="0 1 0"/>
      <joint name="goal_yaw" type="hinge" axis="0 0 1"/>
      <inertial pos="0 0 0" mass="0.01" diaginertia="1e-4 1e-4 1e-4"/>
      <geom name="goal_plate" size="0.05 0.05 0.0102"/>
      <geom name="goal_wall_px" pos="0.05 0 0.0485" size="0.005 0.05 0.045" rgba="0.1 0.2 0.9 0.45"/>
      <geom name="goal_wall_py" pos="0 0.05 0.0485" size="0.05 0.005 0.045"/>
      <geom name="goal_wall_nx" pos="-0.05 0 0.0485" size="0.005 0.05 0.045"/>
      <geom name="goal_wall_ny" pos="0 -0.05 0.0485" size="0.05 0.005 0.045"/>
      <site name="goal_centre" pos="0 0 0.011" size="0.008" rgba="0.1 0.9 0.1 1"/>
    </body>
  </worldbody>

  <!-- Contacts that cannot happen, skipped (they never produced a contact, so no trajectory changes; tests/
       test_contact_exclusions.py checks returns and sensors bit for bit against the model without them).
       The world's only geom is the table plane (z = -0.02): every point of link 1 lies at z >= 0.143 and every
       point of link 2 within 0.26 m of the shoulder joint (0, 0, 0.333), i.e. at z >= 0.073, whatever the joint
       angles. (The base link is welded to the world: MuJoCo never pairs it with the table.) Every margin is 0. -->
  <contact>
    <exclude name="nocontact_world_link1" body1="world" body2="panda_link1"/>
    <exclude name="nocontact_world_link2" body1="world" body2="panda_link2"/>
  </contact>

  <sensor>
    <framepos name="box_pos" objtype="xbody" objname="box"/>
    <framequat name="box_quat" objtype="xbody" objname="box"/>
    <framepos name="tip_pos" objtype="site" objname="tool_tip"/>
    <framequat name="rod_quat" objtype="xbody" objname="tool_ee"/>
    <jointpos name="q1" joint="panda_joint1"/>
    <jointpos name="q2" joint="panda_joint2"/>
    <jointpos name="q3" joint="panda_joint3"/>
    <jointpos name="q4" joint="panda_joint4"/>
    <jointpos name="q5" joint="panda_joint5"/>
    <jointpos name="q6" joint="panda_joint6"/>
    <jointpos name="q7" joint="panda_joint7"/>
    <jointvel name="qd1" joint="panda_joint1"/>
    <jointvel name="qd2" joint="panda_joint2"/>
    <jointvel name="qd3" joint="panda_joint3"/>
    <jointvel name="qd4" joint="panda_joint4"/>
    <jointvel name="qd5" joint="panda_joint5"/>
    <jointvel name="qd6" joint="panda_joint6"/>
    <jointvel name="qd7" joint="panda_joint7"/>
  </sensor>
</mujoco>
