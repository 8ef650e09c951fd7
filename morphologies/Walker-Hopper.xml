<!-- Walker-Hopper: a planar one-legged hopper (torso, thigh, leg, foot), 3 actuated hinges, gear 200. -->
<mujoco model="Walker-Hopper">
  <compiler angle="degree" inertiafromgeom="true"/>
  <option timestep="0.002" integrator="RK4"/>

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
    <light name="sun" pos="0 0 3" dir="0 0 -1" directional="true" diffuse="0.8 0.8 0.8"/>
    <geom name="floor" type="plane" size="50 50 0.1" contype="1" conaffinity="1"
          friction="1.0 0.1 0.1" rgba="0.7 0.75 0.8 1"/>

    <body name="torso" pos="0 0 1.215">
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
