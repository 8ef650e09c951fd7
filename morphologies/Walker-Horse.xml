<!-- Walker-Horse: a tall half-cheetah-like body with a head on a neck joint;
     7 actuated hinges (back and front thigh/leg/foot, neck), gear 100.
     Leg joints carry springs (stiffness, springref 0) so the default pose is a passive stance. -->
<mujoco model="Walker-Horse">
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
    <joint type="hinge" axis="0 1 0" limited="true" armature="0.1" damping="3" stiffness="0"/>
    <geom type="capsule" density="1000" contype="1" conaffinity="0" condim="3"
          friction="0.9 0.1 0.1" size="0.046" rgba="0.6 0.45 0.3 1"/>
    <motor ctrllimited="true" ctrlrange="-1 1" gear="100"/>
    <default class="foot">
      <geom friction="2.0 0.1 0.1" rgba="0.35 0.25 0.2 1"/>
    </default>
  </default>

  <worldbody>
    <light name="sun" pos="0 0 3" dir="0 0.5 -1" directional="true" diffuse="0.5 0.5 0.5" castshadow="false"/>
    <geom name="floor" type="plane" size="50 50 0.1" contype="1" conaffinity="1"
          friction="1.0 0.1 0.1" rgba="1 1 1 1" material="floor"/>

    <body name="torso" pos="0 0 1.25">
      <light name="spot" mode="trackcom" pos="0 -2 4" dir="0 0.45 -0.9" diffuse="0.6 0.6 0.6" cutoff="60"/>
      <joint name="rootx" type="slide" axis="1 0 0" limited="false" armature="0" damping="0" stiffness="0"/>
      <joint name="rootz" type="slide" axis="0 0 1" limited="false" armature="0" damping="0" stiffness="0"/>
      <joint name="rooty" type="hinge" axis="0 1 0" limited="false" armature="0" damping="0" stiffness="0"/>
      <geom name="torso_geom" fromto="-0.5 0 0 0.5 0 0" size="0.066" density="500"/>
      <site name="torso_front" pos="0.5 0 0" size="0.02"/>
      <site name="torso_back" pos="-0.5 0 0" size="0.02"/>

      <body name="back_thigh_body" pos="-0.5 0 0">
        <joint name="back_thigh" range="-60 45" stiffness="460" damping="11.5"/>
        <geom name="back_thigh_geom" fromto="0 0 0 0.1 0 -0.45"/>
        <body name="back_leg_body" pos="0.1 0 -0.45">
          <joint name="back_leg" range="-45 60" stiffness="350" damping="8.75"/>
          <geom name="back_leg_geom" fromto="0 0 0 -0.15 0 -0.45"/>
          <body name="back_foot_body" pos="-0.15 0 -0.45">
            <joint name="back_foot" range="-45 45" stiffness="230" damping="5.75"/>
            <geom name="back_foot_geom" class="foot" fromto="0 0 0 0.05 0 -0.3"/>
            <site name="back_foot_tip" pos="0.05 0 -0.346" size="0.01"/>
          </body>
        </body>
      </body>

      <body name="front_thigh_body" pos="0.5 0 0">
        <joint name="front_thigh" range="-60 45" stiffness="290" damping="7.25"/>
        <geom name="front_thigh_geom" fromto="0 0 0 -0.05 0 -0.45"/>
        <body name="front_leg_body" pos="-0.05 0 -0.45">
          <joint name="front_leg" range="-60 45" stiffness="190" damping="4.75"/>
          <geom name="front_leg_geom" fromto="0 0 0 0.05 0 -0.45"/>
          <body name="front_foot_body" pos="0.05 0 -0.45">
            <joint name="front_foot" range="-45 45" stiffness="100" damping="2.5"/>
            <geom name="front_foot_geom" class="foot" fromto="0 0 0 0.05 0 -0.3"/>
            <site name="front_foot_tip" pos="0.05 0 -0.346" size="0.01"/>
          </body>
        </body>
      </body>

      <body name="neck_body" pos="0.5 0 0">
        <joint name="neck" range="-30 30" stiffness="120" damping="3"/>
        <geom name="neck_geom" fromto="0 0 0 0.1 0 0.45" size="0.04"/>
        <geom name="head_geom" fromto="0.1 0 0.45 0.35 0 0.4" size="0.05"/>
        <site name="head_tip" pos="0.399 0 0.390" size="0.02"/>
      </body>
    </body>
  </worldbody>

  <actuator>
    <motor name="back_thigh" joint="back_thigh"/>
    <motor name="back_leg" joint="back_leg"/>
    <motor name="back_foot" joint="back_foot"/>
    <motor name="front_thigh" joint="front_thigh"/>
    <motor name="front_leg" joint="front_leg"/>
    <motor name="front_foot" joint="front_foot"/>
    <motor name="neck" joint="neck"/>
  </actuator>
</mujoco>
