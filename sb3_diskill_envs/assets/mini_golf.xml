<!-- Robot mini golf (sb3-diskill, MIT): a Franka Panda with a golf club (panda.xml, panda_club.xml) has to
     hit a ball through a tight goal past two obstacles (Di-SkilL appendix, "Robot Mini Golf Task";
     geometry as in the authors' fancy_gym model, version with one varying and one static obstacle).

     Coordinates: robot base at the origin, table top at z = -0.02 (a plane). The lane: two side walls at
     x = 0.15 and x = 0.7 (y from -0.7 to 0.6, 0.16 m high); the goal line at y = -0.7 is a pair of walls
     leaving a 0.056 m gap centred at the goal x (the ball has a 0.05 m diameter); a transparent wall above
     the goal line keeps the ball from flying over it. The ball (radius 0.025 m, 50 g, soft bouncy contacts
     that win against the other geoms') starts at (x, 0.5). Obstacles: a static 0.04 m square post at
     (0.425, -0.0625) and a 0.06 m square post whose x, y are part of the context.
     Context-dependent geometry lives in the state so one model serves a batch: the varying post and the
     goal (walls and target marker) sit on slide joints with a huge armature and damping (1e6 kg,
     1e7 N s/m: contacts cannot move them measurably) and do not touch the table.
     Collision classes (contype / conaffinity): environment 1/0, objects 2/13, robot 4/9, jointed
     obstacles 8/0: the ball touches everything, the robot the environment, the ball and the obstacles.
     Solver settings as the authors': 2 ms steps, semi-implicit Euler, Newton, elliptic friction cones,
     impratio 3 (the PD servos are stable at this step: Kd dt / I < 0.01 for every joint). -->
<mujoco model="mini_golf">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.002" solver="Newton" cone="elliptic" impratio="3"/>
  <visual>
    <global offwidth="640" offheight="480"/>
    <quality shadowsize="2048"/>
  </visual>
  <asset>
    <model name="tool" file="panda_club.xml"/>
    <texture name="sky" type="skybox" builtin="gradient" rgb1="0.55 0.7 0.85" rgb2="0.2 0.3 0.4" width="64" height="64"/>
    <texture name="felt" type="2d" builtin="checker" rgb1="0.3 0.6 0.35" rgb2="0.28 0.56 0.33" width="128" height="128"/>
    <material name="table" texture="felt" texrepeat="8 8"/>
  </asset>
  <default>
    <default class="env">
      <geom type="box" contype="1" conaffinity="0" friction="0.3 0.001 0.0001" solref="0.1 0.03"/>
    </default>
    <default class="obstacle">
      <geom type="box" contype="8" conaffinity="0" friction="0.3 0.001 0.0001" solref="0.1 0.03"/>
      <joint type="slide" armature="1e6" damping="1e7"/>
    </default>
  </default>

  <include file="panda.xml"/>

  <worldbody>
    <light name="top" pos="0.4 -0.1 2.0" dir="0 0 -1" directional="true" diffuse="0.8 0.8 0.8" castshadow="true"/>
    <camera name="overview" pos="1.5 0.75 1.2" xyaxes="-0.6 0.8 0 -0.45 -0.34 0.83" fovy="50"/>
    <camera name="top" pos="0.42 -0.1 2.1" xyaxes="1 0 0 0 1 0" fovy="45"/>
    <geom name="table" class="env" type="plane" pos="0.2 0 -0.02" size="1 0.98 0.01" material="table"
          friction="1 0.005 0.0001" solref="0.002 1" solimp="0.999 0.999 0.001"/>
    <geom name="wall_left" class="env" pos="0.15 -0.05 0.025" size="0.005 0.65 0.08" rgba="0.8 0.2 0.2 1"/>
    <geom name="wall_right" class="env" pos="0.7 -0.05 0.025" size="0.005 0.65 0.08" rgba="0.2 0.75 0.8 1"/>
    <geom name="static_obstacle" class="env" pos="0.425 -0.0625 0" size="0.02 0.02 0.1" rgba="0.1 0.2 0.9 1"/>
    <geom name="goal_wall_top" class="env" pos="0.175 -0.7 0.95" size="1.25 0.005 0.85" rgba="0 0 1 0.05"/>

    <!-- joint value = world coordinate minus the body position given here -->
    <body name="obstacle" pos="0.45 -0.3 0" childclass="obstacle">
      <joint name="obstacle_x" axis="1 0 0"/>
      <joint name="obstacle_y" axis="0 1 0"/>
      <geom name="obstacle" size="0.03 0.03 0.1" mass="2" rgba="0.1 0.8 0.1 1"/>
    </body>
    <body name="goal" pos="0.425 -0.7 0" childclass="obstacle">
      <joint name="goal_x" axis="1 0 0"/>
      <inertial pos="0 0 0" mass="2" diaginertia="1 1 1"/>
      <geom name="goal_wall_left" pos="-0.428 0 0.025" size="0.4 0.005 0.08" rgba="0.1 0.2 0.9 1"/>
      <geom name="goal_wall_right" pos="0.428 0 0.025" size="0.4 0.005 0.08" rgba="0.1 0.2 0.9 1"/>
      <site name="target" pos="0 0 0.005" size="0.025" rgba="1 0 0 0.5"/>
    </body>

    <body name="ball" pos="0.425 0.5 0.005">
      <freejoint name="ball_joint"/>
      <geom name="ball" type="sphere" size="0.025" mass="0.05" condim="4" friction="0.1 0.1 0.1"
            solimp="0.9 0.95 0.001 0.5 2" solref="0.1 0.03" priority="1" contype="2" conaffinity="13"
            rgba="1 0.9 0.1 1"/>
    </body>
  </worldbody>

  <!-- Contacts that cannot happen, skipped (they never produced a contact, so no trajectory changes; tests/
       test_contact_exclusions.py checks returns and sensors bit for bit against the model without them).
       Every point of link 1 lies within 0.06 m of the base's z axis at z >= 0.143, and every point of link 2
       within 0.26 m of the shoulder joint (0, 0, 0.333), whatever the joint angles: the nearest world geom
       (the left wall's top inner edge, x = 0.145, z = 0.105) is 0.270 m from the shoulder, the table plane
       0.353 m below it, the other walls and the static post farther. (The base link is welded to the world:
       MuJoCo never pairs it with world geoms.) Every margin is 0: a contact needs the geoms to overlap. -->
  <contact>
    <exclude name="nocontact_world_link1" body1="world" body2="panda_link1"/>
    <exclude name="nocontact_world_link2" body1="world" body2="panda_link2"/>
  </contact>

  <sensor>
    <framepos name="ball_pos" objtype="xbody" objname="ball"/>
    <framepos name="tip_pos" objtype="site" objname="tool_tip"/>
    <!-- number of contacts between the ball and the club (shaft or head): the authors' hit test -->
    <contact name="club_ball" geom1="ball" body2="tool_ee" data="found" num="1"/>
  </sensor>
</mujoco>
