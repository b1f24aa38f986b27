<!-- Robot table tennis with an ITTF ball (sb3-diskill, MIT): TableTennisEnv(ball="regulation").

     The scene (arm, racket, table, goal, actuators, sensors) is table_tennis_scene.xml. The ball: 40 mm,
     2.7 g, thin shell (I = 2/3 m r^2), on a free joint (it can spin: friction on the racket and the table
     turns it). No air drag or Magnus force (as in the authors' model).

     Contact softness (solref = time constant, damping ratio) sets the restitution, see the pairs below;
     the test suite checks the bounce heights. -->
<mujoco model="table_tennis_regulation">
  <include file="table_tennis_scene.xml"/>

  <worldbody>
    <body name="ball" pos="-0.5 0 1.85">
      <freejoint name="ball"/>
      <inertial pos="0 0 0" mass="0.0027" diaginertia="7.2e-7 7.2e-7 7.2e-7"/>
      <geom name="ball" type="sphere" size="0.02" rgba="1 0.55 0.1 1"/>
    </body>
  </worldbody>

  <contact>
    <!-- Table: coefficient of restitution 0.87 (ITTF: a ball dropped from 30.5 cm bounces to about 23 cm),
         a contact time constant of 0.1 s as the authors' (about 5 physics steps of contact). -->
    <pair name="ball_table" geom1="ball" geom2="table_top" condim="3" friction="0.2 0.2"
          solref="0.1 0.05" solimp="0.9 0.95 0.001"/>
    <!-- Net and floor: dull contacts. -->
    <pair name="ball_net" geom1="ball" geom2="net" condim="3" friction="0.3 0.3" solref="0.02 1"/>
    <pair name="ball_floor" geom1="ball" geom2="floor" condim="3" friction="0.5 0.5" solref="0.05 0.1"/>
    <!-- Racket: restitution 0.75-0.85. The contact starts 2 cm before the blade's surface (margin): at
         dt = 2 ms a soft contact needs a few steps to turn the ball around, and without the margin a ball
         faster than about 8 m/s relative to the racket would pass through the 1.5 cm blade. -->
    <pair name="ball_blade" geom1="ball" geom2="blade" condim="3" friction="0.6 0.6" margin="0.02"
          solref="0.04 0.08" solimp="0.9 0.95 0.001"/>
    <pair name="ball_handle" geom1="ball" geom2="handle" condim="3" solref="0.02 0.3"/>
    <pair name="ball_wrist" geom1="ball" geom2="wrist" condim="3" solref="0.02 0.3"/>
    <pair name="ball_forearm" geom1="ball" geom2="forearm" condim="3" solref="0.02 0.3"/>
    <pair name="ball_upper_arm" geom1="ball" geom2="upper_arm" condim="3" solref="0.02 0.3"/>
  </contact>
</mujoco>
