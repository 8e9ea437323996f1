<!--
  The point-mass 2-link arm of Farras & Hatanaka, Sec. 4.1 (Fig. 2).

  The arm moves in the x-y plane (hinges about z). Links are massless; point masses M1 at the elbow
  and M2 at the tip are the bodies' inertials, with a tiny rotational inertia (1e-9 kg m^2) so that
  mj_fullM equals the point-mass M(q) to 1e-6. The numbers here are the defaults of Sec. 5.1; the
  builder in mjcbf/envs/model.py sets M1, M2, L1, L2, gravity, timestep, integrator, the obstacle
  and the torque scale (motor gear) through MjSpec. Gravity, when set, acts along -y (the plane is
  then vertical). Nothing collides: the obstacle is a keep-out region for the CBF, not a body.
-->
<mujoco model="two_link_arm">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.001" integrator="RK4" gravity="0 0 0">
    <flag contact="disable"/>
  </option>

  <visual>
    <global offwidth="1920" offheight="1080"/>
    <quality shadowsize="0"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.5 0.5 0.5" specular="0.1 0.1 0.1"/>
  </visual>

  <asset>
    <texture name="grid_texture" type="2d" builtin="checker" rgb1="0.92 0.92 0.92" rgb2="0.82 0.82 0.82"
             width="512" height="512" mark="edge" markrgb="0.6 0.6 0.6"/>
    <material name="grid_material" texture="grid_texture" texrepeat="6 6" texuniform="false"/>
    <material name="link_material" rgba="0.25 0.35 0.6 1"/>
    <material name="mass_material" rgba="0.1 0.1 0.15 1"/>
    <material name="obstacle_material" rgba="0.9 0.1 0.1 0.45"/>
    <material name="reference_material" rgba="0.1 0.75 0.2 0.35"/>
  </asset>

  <default>
    <geom contype="0" conaffinity="0" density="0"/>
    <joint type="hinge" axis="0 0 1" damping="0" armature="0" limited="false"/>
  </default>

  <worldbody>
    <light name="key_light" pos="0 0 8" dir="0 0 -1" directional="true" diffuse="0.6 0.6 0.6" castshadow="false"/>
    <geom name="grid_floor" type="plane" pos="0 0 -0.2" size="3 3 0.1" material="grid_material"/>
    <geom name="base_geom" type="cylinder" pos="0 0 -0.05" size="0.08 0.05" rgba="0.3 0.3 0.3 1"/>
    <camera name="overview" pos="0 0 6.2" xyaxes="1 0 0 0 1 0" fovy="45"/>

    <body name="link1" pos="0 0 0">
      <inertial pos="1 0 0" mass="1" diaginertia="1e-9 1e-9 1e-9"/>
      <joint name="shoulder"/>
      <geom name="link1_geom" type="capsule" fromto="0 0 0 1 0 0" size="0.035" material="link_material"/>
      <geom name="elbow_marker" type="sphere" pos="1 0 0" size="0.07" material="mass_material"/>
      <body name="link2" pos="1 0 0">
        <inertial pos="1 0 0" mass="1" diaginertia="1e-9 1e-9 1e-9"/>
        <joint name="elbow"/>
        <geom name="link2_geom" type="capsule" fromto="0 0 0 1 0 0" size="0.035" material="link_material"/>
        <geom name="tip_marker" type="sphere" pos="1 0 0" size="0.07" material="mass_material"/>
        <site name="end_effector" pos="1 0 0" size="0.02" rgba="1 0.8 0 1"/>
      </body>
    </body>

    <!-- Keep-out region: translucent red, moved by the env through mocap_pos. -->
    <body name="obstacle" mocap="true" pos="0 -2 0">
      <geom name="obstacle_geom" type="sphere" size="0.2" material="obstacle_material"/>
    </body>

    <!-- The reference pose r as a green ghost arm (mocap bodies: no effect on the dynamics). -->
    <body name="reference_link1" mocap="true" pos="0 0 0">
      <geom name="reference_link1_geom" type="capsule" fromto="0 0 0 1 0 0" size="0.03" material="reference_material"/>
    </body>
    <body name="reference_link2" mocap="true" pos="1 0 0">
      <geom name="reference_link2_geom" type="capsule" fromto="0 0 0 1 0 0" size="0.03" material="reference_material"/>
      <geom name="reference_tip_geom" type="sphere" pos="1 0 0" size="0.05" material="reference_material"/>
    </body>
  </worldbody>

  <actuator>
    <motor name="shoulder_motor" joint="shoulder" gear="100" ctrlrange="-1 1"/>
    <motor name="elbow_motor" joint="elbow" gear="100" ctrlrange="-1 1"/>
  </actuator>
</mujoco>
