<!-- 5-link planar reacher (sb3-diskill, MIT). Links of 0.1 m each and the fingertip 0.11 m past the last
     joint (reach 0.51 m), joints 1-4 unlimited and joint 5 limited to [-3, 3] rad, as the authors' 5-link
     reacher (fancy_gym reacher_5links.xml); Gymnasium Reacher's joint damping/armature, RK4 at 0.01 s. The
     arm starts straight along +x (all joint angles 0).
     The goal is a marker on two slide joints (no contact, no mass effect on the arm) so that it is part
     of the simulator state and one model serves a whole batch of contexts. -->
<mujoco model="reacher5l">
  <compiler angle="radian" inertiafromgeom="true"/>
  <!-- No geom collides (every contype and conaffinity is 0, no explicit pairs), so the collision pass is
       skipped: it found nothing, yet cost about 7% of a step computing the broadphase frame at each of RK4's
       four stages. tests/test_contact_exclusions.py checks returns and sensors bit for bit without the flag. -->
  <option gravity="0 0 0" integrator="RK4" timestep="0.01">
    <flag contact="disable"/>
  </option>
  <default>
    <joint armature="1" damping="1"/>
    <geom contype="0" conaffinity="0" friction="1 0.1 0.1" rgba="0.7 0.7 0 1"/>
  </default>
  <visual>
    <global offwidth="480" offheight="480"/>
    <headlight ambient="0.3 0.3 0.3" diffuse="0.3 0.3 0.3" specular="0 0 0"/>
  </visual>
  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.82 0.84 0.86" rgb2="0.74 0.76 0.79" width="256" height="256"/>
    <material name="floor" texture="grid" texrepeat="7 7" reflectance="0"/>
  </asset>
  <worldbody>
    <light pos="0 0 2" dir="0 0 -1" diffuse="0.4 0.4 0.4" specular="0 0 0"/>
    <geom name="ground" type="plane" pos="0 0 0" size="0.7 0.7 10" material="floor" rgba="1 1 1 1"/>
    <!-- the context space: goals on the disk of radius 0.5 (visual only) -->
    <geom name="workspace" type="cylinder" pos="0 0 0.001" size="0.5 0.0005" rgba="0.72 0.78 0.84 1"/>
    <geom name="root" type="cylinder" fromto="0 0 0 0 0 0.02" size=".011" rgba="0.9 0.4 0.6 1"/>
    <camera name="top" pos="0 0 1.3" xyaxes="1 0 0 0 1 0"/>
    <body name="link0" pos="0 0 .01">
      <joint name="joint0" type="hinge" axis="0 0 1" limited="false"/>
      <geom type="capsule" fromto="0 0 0 0.1 0 0" size=".01" rgba="0.0 0.4 0.6 1"/>
      <body name="link1" pos="0.1 0 0">
        <joint name="joint1" type="hinge" axis="0 0 1" limited="false"/>
        <geom type="capsule" fromto="0 0 0 0.1 0 0" size=".01" rgba="0.0 0.4 0.6 1"/>
        <body name="link2" pos="0.1 0 0">
          <joint name="joint2" type="hinge" axis="0 0 1" limited="false"/>
          <geom type="capsule" fromto="0 0 0 0.1 0 0" size=".01" rgba="0.0 0.4 0.6 1"/>
          <body name="link3" pos="0.1 0 0">
            <joint name="joint3" type="hinge" axis="0 0 1" limited="false"/>
            <geom type="capsule" fromto="0 0 0 0.1 0 0" size=".01" rgba="0.0 0.4 0.6 1"/>
            <body name="link4" pos="0.1 0 0">
              <joint name="joint4" type="hinge" axis="0 0 1" limited="true" range="-3.0 3.0"/>
              <geom type="capsule" fromto="0 0 0 0.1 0 0" size=".01" rgba="0.0 0.4 0.6 1"/>
              <site name="fingertip" pos="0.11 0 0" size="0.01" rgba="0.0 0.8 0.6 1"/>
            </body>
          </body>
        </body>
      </body>
    </body>
    <body name="target" pos="0 0 .01">
      <joint name="target_x" type="slide" axis="1 0 0" limited="false" damping="0" armature="0"/>
      <joint name="target_y" type="slide" axis="0 1 0" limited="false" damping="0" armature="0"/>
      <geom type="sphere" size=".009" rgba="0.9 0.2 0.2 1" mass="0.01"/>
    </body>
  </worldbody>
  <actuator>
    <!-- Torque motors as in Gymnasium's Reacher (gear 200, normalised action in [-1, 1]). The black-box
         env turns them into PD tracking servos (see sb3_diskill_envs/execution.py). -->
    <motor name="m0" joint="joint0" gear="200" ctrlrange="-1 1" ctrllimited="true" forcerange="-1 1" forcelimited="true"/>
    <motor name="m1" joint="joint1" gear="200" ctrlrange="-1 1" ctrllimited="true" forcerange="-1 1" forcelimited="true"/>
    <motor name="m2" joint="joint2" gear="200" ctrlrange="-1 1" ctrllimited="true" forcerange="-1 1" forcelimited="true"/>
    <motor name="m3" joint="joint3" gear="200" ctrlrange="-1 1" ctrllimited="true" forcerange="-1 1" forcelimited="true"/>
    <motor name="m4" joint="joint4" gear="200" ctrlrange="-1 1" ctrllimited="true" forcerange="-1 1" forcelimited="true"/>
  </actuator>
  <sensor>
    <framepos name="tip_pos" objtype="site" objname="fingertip"/>
    <jointvel name="qvel0" joint="joint0"/>
    <jointvel name="qvel1" joint="joint1"/>
    <jointvel name="qvel2" joint="joint2"/>
    <jointvel name="qvel3" joint="joint3"/>
    <jointvel name="qvel4" joint="joint4"/>
    <actuatorfrc name="a0" actuator="m0"/>
    <actuatorfrc name="a1" actuator="m1"/>
    <actuatorfrc name="a2" actuator="m2"/>
    <actuatorfrc name="a3" actuator="m3"/>
    <actuatorfrc name="a4" actuator="m4"/>
    <!-- joint angles 2..5 for the solution-mode label (the arm's net bend); sensors do not act on the dynamics -->
    <jointpos name="qpos1" joint="joint1"/>
    <jointpos name="qpos2" joint="joint2"/>
    <jointpos name="qpos3" joint="joint3"/>
    <jointpos name="qpos4" joint="joint4"/>
  </sensor>
</mujoco>
