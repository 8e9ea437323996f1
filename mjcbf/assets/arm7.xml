<!--
  A 7-DoF arm (the layout of a typical cobot: hinges about z, y, z, y, z, y, z) with a box obstacle.

  Geometry (zero pose: the arm points straight up): a pedestal 0.1 m tall, the shoulder (joint2)
  0.43 m above the floor, upper arm 0.40 m (joint2 to joint4), forearm 0.40 m (joint4 to joint6),
  wrist 0.08 m and a 0.10 m tool: 0.98 m from the shoulder to the end_effector site. Each link has
  ONE collision capsule link{i}_geom (radius 0.06 m at the shoulder down to 0.04 m at the tool),
  mass from a density of 500 kg/m^3 (hollow links: 6.2 kg for link1 .. link7).

  Joints: damping 1 N m s each (Euler treats joint damping implicitly) and armature (reflected
  rotor inertia) 0.2 kg m^2 at joint1-2, 0.15 at joint3-4, 0.1 at joint5-7. Actuators: position
  servos (kp [N m/rad], kv [N m s/rad]) with ctrlrange = the joint range and forcerange +-80 N m at
  the shoulder, +-60 N m at joint3-4, +-30 / +-20 N m at the wrist. The largest gravity torque over
  the reset poses is about 19 N m (joint2; kp 400: < 0.05 rad sag). kv dt / armature <= 0.4
  at dt = 2 ms, a bound on kv dt / M_ii in every pose (the servos' velocity feedback is explicit
  in Euler, stable below 2).

  The obstacle is a mocap box that the env moves at each reset; it has contype = conaffinity = 0,
  so it never makes contact forces: it is a keep-out region for a safety filter. The floor and the
  goal marker are visual only.
-->
<mujoco model="arm7">
  <compiler angle="radian"/>
  <option timestep="0.002" integrator="Euler" gravity="0 0 -9.81"/>

  <visual>
    <global offwidth="640" offheight="480"/>
    <quality shadowsize="2048"/>
    <headlight ambient="0.3 0.3 0.3" diffuse="0.5 0.5 0.5" specular="0.1 0.1 0.1"/>
  </visual>

  <asset>
    <texture name="grid_texture" type="2d" builtin="checker" rgb1="0.92 0.92 0.92" rgb2="0.82 0.82 0.82"
             width="512" height="512" mark="edge" markrgb="0.6 0.6 0.6"/>
    <material name="grid_material" texture="grid_texture" texrepeat="8 8" texuniform="true"/>
    <material name="pedestal_material" rgba="0.3 0.3 0.3 1"/>
    <material name="link_material" rgba="0.85 0.85 0.88 1"/>
    <material name="joint_material" rgba="0.25 0.35 0.6 1"/>
    <material name="obstacle_material" rgba="0.9 0.1 0.1 0.5"/>
    <material name="goal_material" rgba="0.1 0.75 0.2 0.6"/>
  </asset>

  <default>
    <default class="arm">
      <joint type="hinge" limited="true" damping="1"/>
      <geom type="capsule" contype="1" conaffinity="1" density="500" material="link_material"/>
      <position ctrllimited="true" forcelimited="true"/>
    </default>
  </default>

  <worldbody>
    <light name="key_light" pos="1 -1 3" dir="-0.3 0.3 -1" directional="true" diffuse="0.6 0.6 0.6"/>
    <geom name="floor" type="plane" size="2 2 0.1" material="grid_material"
          contype="0" conaffinity="0"/>
    <camera name="overview" pos="1.56 -1.28 1.13" xyaxes="1.6 1.7 0 -1.445 1.36 5.45" fovy="45"/>

    <body name="base" pos="0 0 0">
      <geom name="base_geom" type="cylinder" pos="0 0 0.05" size="0.1 0.05"
            contype="1" conaffinity="1" material="pedestal_material"/>

      <body name="link1" pos="0 0 0.1" childclass="arm">
        <joint name="joint1" axis="0 0 1" range="-2.9 2.9" armature="0.2"/>
        <geom name="link1_geom" fromto="0 0 0.07 0 0 0.25" size="0.06"/>

        <body name="link2" pos="0 0 0.33">
          <joint name="joint2" axis="0 1 0" range="-1.8 1.8" armature="0.2"/>
          <geom name="link2_geom" fromto="0 0 0 0 0 0.15" size="0.06"/>

          <body name="link3" pos="0 0 0.2">
            <joint name="joint3" axis="0 0 1" range="-2.9 2.9" armature="0.15"/>
            <geom name="link3_geom" fromto="0 0 0.05 0 0 0.2" size="0.055"/>

            <body name="link4" pos="0 0 0.2">
              <joint name="joint4" axis="0 1 0" range="-3.0 -0.1" armature="0.15"/>
              <geom name="link4_geom" fromto="0 0 0 0 0 0.15" size="0.05"/>

              <body name="link5" pos="0 0 0.2">
                <joint name="joint5" axis="0 0 1" range="-2.9 2.9" armature="0.1"/>
                <geom name="link5_geom" fromto="0 0 0.05 0 0 0.15" size="0.05"/>

                <body name="link6" pos="0 0 0.2">
                  <joint name="joint6" axis="0 1 0" range="-1.9 1.9" armature="0.1"/>
                  <geom name="link6_geom" fromto="0 0 0 0 0 0.06" size="0.045"/>

                  <body name="link7" pos="0 0 0.08">
                    <joint name="joint7" axis="0 0 1" range="-2.9 2.9" armature="0.1"/>
                    <geom name="link7_geom" fromto="0 0 0.01 0 0 0.06" size="0.04"/>
                    <geom name="tool_marker" type="box" pos="0 0.02 0.06" size="0.005 0.02 0.005"
                          contype="0" conaffinity="0" group="2" density="0" material="joint_material"/>
                    <site name="end_effector" pos="0 0 0.1" size="0.015" rgba="1 0.8 0 1"/>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>

    <!-- Keep-out box: moved by the env through mocap_pos / mocap_quat; never collides. -->
    <body name="obstacle_body" mocap="true" pos="0.5 0 0.4">
      <geom name="obstacle" type="box" size="0.08 0.08 0.15" contype="0" conaffinity="0" density="0"
            material="obstacle_material"/>
    </body>

    <!-- The goal point of the reward (visual only). -->
    <body name="goal_body" mocap="true" pos="0.5 0.3 0.4">
      <geom name="goal" type="sphere" size="0.025" contype="0" conaffinity="0" group="2" density="0"
            material="goal_material"/>
    </body>
  </worldbody>

  <actuator>
    <position name="actuator1" class="arm" joint="joint1" kp="300" kv="30" ctrlrange="-2.9 2.9" forcerange="-80 80"/>
    <position name="actuator2" class="arm" joint="joint2" kp="400" kv="40" ctrlrange="-1.8 1.8" forcerange="-80 80"/>
    <position name="actuator3" class="arm" joint="joint3" kp="300" kv="25" ctrlrange="-2.9 2.9" forcerange="-60 60"/>
    <position name="actuator4" class="arm" joint="joint4" kp="300" kv="30" ctrlrange="-3.0 -0.1" forcerange="-60 60"/>
    <position name="actuator5" class="arm" joint="joint5" kp="150" kv="15" ctrlrange="-2.9 2.9" forcerange="-30 30"/>
    <position name="actuator6" class="arm" joint="joint6" kp="150" kv="15" ctrlrange="-1.9 1.9" forcerange="-30 30"/>
    <position name="actuator7" class="arm" joint="joint7" kp="100" kv="10" ctrlrange="-2.9 2.9" forcerange="-20 20"/>
  </actuator>
</mujoco>
