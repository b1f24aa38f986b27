<!-- Robot table tennis (sb3-diskill, MIT): TableTennisEnv's default model, with the authors' ball.

     The scene (arm, racket, table, goal, actuators, sensors) is table_tennis_scene.xml. The ball and its
     contacts reproduce the authors' release (its fancy_gym, table_tennis/assets/xml/include_target_ball.xml
     and shared.xml): a 50 mm (radius 25 mm), 100 g sphere on three slide joints, so it never spins, and no
     air drag. Its joints' ref is the body's position, so qpos is the ball's world position.

     Contacts: in the release the ball's geom has priority 1, so its contact settings win against every
     partner (table, net, floor, racket, arm): condim 4, friction 0.1 (sliding, torsional and rolling),
     solref 0.1 0.03, solimp 0.9 0.95 0.001 0.5 2, no margin. Every ball pair below has exactly those
     settings (class "release_ball"). -->
<mujoco model="table_tennis">
  <include file="table_tennis_scene.xml"/>

  <default>
    <default class="release_ball">
      <joint type="slide" damping="0" stiffness="0" frictionloss="0"/>
      <pair condim="4" friction="0.1 0.1 0.1 0.1 0.1" solref="0.1 0.03" solimp="0.9 0.95 0.001 0.5 2"
            margin="0" gap="0"/>
    </default>
  </default>

  <worldbody>
    <body name="ball" pos="-0.5 0 1.85" childclass="release_ball">
      <joint name="ball_x" axis="1 0 0" ref="-0.5"/>
      <joint name="ball_y" axis="0 1 0" ref="0"/>
      <joint name="ball_z" axis="0 0 1" ref="1.85"/>
      <inertial pos="0 0 0" mass="0.1" diaginertia="2.5e-5 2.5e-5 2.5e-5"/>
      <geom name="ball" type="sphere" size="0.025" rgba="1 0.55 0.1 1"/>
    </body>
  </worldbody>

  <contact>
    <pair class="release_ball" name="ball_table" geom1="ball" geom2="table_top"/>
    <pair class="release_ball" name="ball_net" geom1="ball" geom2="net"/>
    <pair class="release_ball" name="ball_floor" geom1="ball" geom2="floor"/>
    <pair class="release_ball" name="ball_blade" geom1="ball" geom2="blade"/>
    <pair class="release_ball" name="ball_handle" geom1="ball" geom2="handle"/>
    <pair class="release_ball" name="ball_wrist" geom1="ball" geom2="wrist"/>
    <pair class="release_ball" name="ball_forearm" geom1="ball" geom2="forearm"/>
    <pair class="release_ball" name="ball_upper_arm" geom1="ball" geom2="upper_arm"/>
  </contact>
</mujoco>
