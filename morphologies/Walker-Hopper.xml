<!-- Walker-Hopper: a planar one-legged hopper (torso, thigh, leg, foot), 3 actuated hinges, gear 200. -->
<mujoco model="Walker-Hopper">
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
    <joint type="hinge" axis="0 1 0" limited="true" armature="1" damping="1"/>
    <geom type="capsule" density="1000" contype="1" conaffinity="0" condim="3"
          friction="0.9 0.1 0.1" rgba="0.75 0.55 0.35 1"/>
    <motor ctrllimited="true" ctrlrange="-1 1" gear="200"/>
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
      <geom name="torso_geom" fromto="0 0 0.2 0 0 -0.2" size="0.05"/>

      <body name="thigh_body" pos="0 0 -0.2">
        <joint name="thigh" range="-150 0"/>
        <geom name="thigh_geom" fromto="0 0 0 0 0 -0.45" size="0.05"/>

        <body name="leg_body" pos="0 0 -0.45">
          <joint name="leg" range="-150 0"/>
          <geom name="leg_geom" fromto="0 0 0 0 0 -0.5" size="0.04"/>

          <body name="foot_body" pos="0 0 -0.5">
            <joint name="foot" range="-45 45"/>
            <geom name="foot_geom" class="foot" fromto="-0.13 0 0 0.26 0 0" size="0.06"/>
            <site name="foot_tip" pos="0.26 0 -0.06" size="0.01"/>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <actuator>
    <motor name="thigh" joint="thigh"/>
    <motor name="leg" joint="leg"/>
    <motor name="foot" joint="foot"/>
  </actuator>
</mujoco>
