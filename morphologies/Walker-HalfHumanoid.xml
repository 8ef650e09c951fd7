<!-- Walker-HalfHumanoid: a planar biped (torso + two legs of thigh/leg/foot), 6 actuated hinges, gear 100. -->
<mujoco model="Walker-HalfHumanoid">
  <compiler angle="degree" inertiafromgeom="true"/>
  <option timestep="0.002" integrator="RK4"/>

  <!-- The look of the scene, for renders alone (no physics; tests/test_render_scene.py checks that):
       a gradient sky, a checkered floor of 0.5 m squares that shows the body move, and lights. -->
  <visual>
    <global offwidth="1280" offheight="960"/>
    <headlight ambient="0.3 0.3 0.3" diffuse="0.4 0.4 0.4" specular="0.1 0.1 0.1"/>
    <map haze="0.3"/>
    <rgba haze="0.15 0.25 0.35 1"/>
  </visual>
  <asset>
    <texture name="sky" type="skybox" builtin="gradient" rgb1="0.4 0.6 0.8" rgb2="0 0 0" width="64" height="384"/>
    <texture name="checker" type="2d" builtin="checker" rgb1="0.1 0.2 0.3" rgb2="0.2 0.3 0.4"
             width="128" height="128" mark="edge" markrgb="0.8 0.8 0.8"/>
    <material name="floor" texture="checker" texrepeat="1 1" texuniform="true" reflectance="0.2"/>
  </asset>

  <default>
    <joint type="hinge" axis="0 1 0" limited="true" armature="0.1" damping="1"/>
    <geom type="capsule" density="1000" contype="1" conaffinity="0" condim="3"
          friction="0.9 0.1 0.1" rgba="0.75 0.55 0.35 1"/>
    <motor ctrllimited="true" ctrlrange="-1 1" gear="100"/>
    <default class="foot">
      <geom friction="2.0 0.1 0.1" rgba="0.45 0.35 0.25 1"/>
    </default>
  </default>

  <worldbody>
    <light name="sun" pos="0 0 3" dir="0 0.5 -1" directional="true" diffuse="0.5 0.5 0.5" castshadow="false"/>
    <geom name="floor" type="plane" size="50 50 0.1" contype="1" conaffinity="1"
          friction="1.0 0.1 0.1" rgba="1 1 1 1" material="floor"/>

    <body name="torso" pos="0 0 1.215">
      <light name="spot" mode="trackcom" pos="0 -2 4" dir="0 0.45 -0.9" diffuse="0.6 0.6 0.6" cutoff="60"/>
      <joint name="rootx" type="slide" axis="1 0 0" limited="false" armature="0" damping="0" stiffness="0"/>
      <joint name="rootz" type="slide" axis="0 0 1" limited="false" armature="0" damping="0" stiffness="0"/>
      <joint name="rooty" type="hinge" axis="0 1 0" limited="false" armature="0" damping="0" stiffness="0"/>
      <geom name="torso_geom" fromto="0 0 0.2 0 0 -0.2" size="0.07"/>

      <body name="right_thigh_body" pos="0 0 -0.2">
        <joint name="right_thigh" range="-150 0"/>
        <geom name="right_thigh_geom" fromto="0 0 0 0 0 -0.45" size="0.05"/>
        <body name="right_leg_body" pos="0 0 -0.45">
          <joint name="right_leg" range="-150 0"/>
          <geom name="right_leg_geom" fromto="0 0 0 0 0 -0.5" size="0.04"/>
          <body name="right_foot_body" pos="0 0 -0.5">
            <joint name="right_foot" range="-45 45"/>
            <geom name="right_foot_geom" class="foot" fromto="0 0 0 0.2 0 0" size="0.06"/>
            <site name="right_foot_tip" pos="0.2 0 -0.06" size="0.01"/>
          </body>
        </body>
      </body>

      <body name="left_thigh_body" pos="0 0 -0.2">
        <joint name="left_thigh" range="-150 0"/>
        <geom name="left_thigh_geom" fromto="0 0 0 0 0 -0.45" size="0.05" rgba="0.55 0.4 0.3 1"/>
        <body name="left_leg_body" pos="0 0 -0.45">
          <joint name="left_leg" range="-150 0"/>
          <geom name="left_leg_geom" fromto="0 0 0 0 0 -0.5" size="0.04" rgba="0.55 0.4 0.3 1"/>
          <body name="left_foot_body" pos="0 0 -0.5">
            <joint name="left_foot" range="-45 45"/>
            <geom name="left_foot_geom" class="foot" fromto="0 0 0 0.2 0 0" size="0.06"/>
            <site name="left_foot_tip" pos="0.2 0 -0.06" size="0.01"/>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <actuator>
    <motor name="right_thigh" joint="right_thigh"/>
    <motor name="right_leg" joint="right_leg"/>
    <motor name="right_foot" joint="right_foot"/>
    <motor name="left_thigh" joint="left_thigh"/>
    <motor name="left_leg" joint="left_leg"/>
    <motor name="left_foot" joint="left_foot"/>
  </actuator>
</mujoco>
