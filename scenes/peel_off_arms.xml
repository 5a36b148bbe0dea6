<!-- The paper's scene (AzizZadeh, Menhaj & Talebi 2019, Sec. 5): a 10 kg milling head holder
     grasped by three arms, peeling a 1 cm layer off a metal block whose face is the plane y = 2.
     Geometry (grasp sites, tool, surface frame) is read from here by coopctl; the geoms are
     visual only (no contacts). Angles in degrees, MJCF's default euler sequence. -->
<!-- The same scene held by three 6-joint arms of our own (coopctl's backend "arms"): bases fixed in
     the world, each end-effector site welded to its grasp site, joint ranges and motor torque
     limits (N m) below. Light links (2.1 kg an arm) keep each end-effector's inertia under the
     paper's M_i. One Newton iteration solves the equality-only welds exactly and keeps MJX's
     solver reverse-differentiable. -->
<mujoco model="peel_off_arms">
  <compiler angle="degree"/>
  <option timestep="0.001" gravity="0 0 -9.81" integrator="Euler" solver="Newton" iterations="1" ls_iterations="8">
    <flag contact="disable"/>
  </option>
  <visual>
    <global offwidth="1280" offheight="720"/>
  </visual>
  <default>
    <geom contype="0" conaffinity="0"/>
    <site size="0.08" rgba="0.9 0.2 0.2 1"/>
    <default class="arm">
      <joint type="hinge" limited="true" armature="0.01"/>
      <geom rgba="0.85 0.45 0.15 1"/>
      <motor ctrllimited="true" gear="1"/>
    </default>
    <equality solref="0.002 1" solimp="0.95 0.99 0.001"/>
  </default>
  <worldbody>
    <light pos="0 -6 6" dir="0 1 -1" directional="true"/>
    <!-- {C}: y axis is the surface normal, material fills y_C > 0 -->
    <site name="surface" pos="0 2 0" size="0.05" rgba="0.2 0.9 0.2 1"/>
    <geom name="block" type="box" pos="-1 2.5 -1" size="1.3 0.5 1.3" rgba="0.6 0.6 0.65 1"/>
    <!-- The object: COM at p_o = (2, -2, -2), so the tool starts at the origin of {C}. -->
    <body name="object" pos="2 -2 -2">
      <freejoint name="object"/>
      <inertial pos="0 0 0" mass="10" diaginertia="8 8 8"/>
      <geom name="holder" type="box" pos="-0.5 0.75 1" size="1.6 1.85 0.3" rgba="0.3 0.4 0.7 0.6"/>  <!-- reaches every grasp site: the arms hold it -->
      <geom name="arm_link" type="capsule" fromto="-2 1 1.3 -2 4 2" size="0.1" rgba="0.3 0.4 0.7 1"/>
      <geom name="tool_disk" type="cylinder" pos="-2 3.95 2" euler="90 0 0" size="0.1 0.05" rgba="0.8 0.6 0.2 1"/>
      <site name="grasp1" pos="1 -1 1" euler="30 -30 20"/>
      <site name="grasp2" pos="1 2 1" euler="0 0 40"/>
      <site name="grasp3" pos="-2 -1 1" euler="-30 30 -20"/>
      <site name="tool" pos="-2 4 2" rgba="0.9 0.8 0.1 1"/>
    </body>

    <body name="arm1_base" pos="2.87 -4.42 -2.4" euler="0 0 108" childclass="arm">
      <geom type="cylinder" pos="0 0 0.2" size="0.18 0.2"/>
      <body name="arm1_link1" pos="0 0 0.4">
        <joint name="arm1_j1" axis="0 0 1" range="-170 170"/>
        <inertial pos="0 0 0.1" mass="0.8" diaginertia="0.008 0.008 0.006"/>
        <geom type="cylinder" pos="0 0 0.1" size="0.12 0.1"/>
        <body name="arm1_link2" pos="0 0 0.2">
          <joint name="arm1_j2" axis="0 1 0" range="-120 120"/>
          <inertial pos="0.55 0 0" mass="0.6" diaginertia="0.002 0.061 0.061"/>
          <geom type="capsule" fromto="0 0 0 1.1 0 0" size="0.07"/>
          <body name="arm1_link3" pos="1.1 0 0">
            <joint name="arm1_j3" axis="0 1 0" range="-160 160"/>
            <inertial pos="0.5 0 0" mass="0.4" diaginertia="0.001 0.034 0.034"/>
            <geom type="capsule" fromto="0 0 0 1.0 0 0" size="0.06"/>
            <body name="arm1_link4" pos="1.0 0 0">
              <joint name="arm1_j4" axis="1 0 0" range="-270 270"/>
              <inertial pos="0.05 0 0" mass="0.15" diaginertia="0.0005 0.0005 0.0005"/>
              <geom type="cylinder" fromto="0 0 0 0.1 0 0" size="0.05"/>
              <body name="arm1_link5" pos="0.1 0 0">
                <joint name="arm1_j5" axis="0 1 0" range="-120 120"/>
                <inertial pos="0.05 0 0" mass="0.1" diaginertia="0.0003 0.0003 0.0003"/>
                <geom type="cylinder" fromto="0 0 0 0.1 0 0" size="0.045"/>
                <body name="arm1_link6" pos="0.1 0 0">
                  <joint name="arm1_j6" axis="1 0 0" range="-270 270"/>
                  <inertial pos="0.03 0 0" mass="0.05" diaginertia="0.0001 0.0001 0.0001"/>
                  <geom type="cylinder" fromto="0 0 0 0.06 0 0" size="0.06" rgba="0.2 0.2 0.2 1"/>
                  <site name="arm1_ee" pos="0.06 0 0" euler="0 0 -90" size="0.05" rgba="0.2 0.9 0.9 1"/>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
    <body name="arm2_base" pos="3.36 -1.15 -2.4" euler="0 0 130" childclass="arm">
      <geom type="cylinder" pos="0 0 0.2" size="0.18 0.2"/>
      <body name="arm2_link1" pos="0 0 0.4">
        <joint name="arm2_j1" axis="0 0 1" range="-170 170"/>
        <inertial pos="0 0 0.1" mass="0.8" diaginertia="0.008 0.008 0.006"/>
        <geom type="cylinder" pos="0 0 0.1" size="0.12 0.1"/>
        <body name="arm2_link2" pos="0 0 0.2">
          <joint name="arm2_j2" axis="0 1 0" range="-120 120"/>
          <inertial pos="0.55 0 0" mass="0.6" diaginertia="0.002 0.061 0.061"/>
          <geom type="capsule" fromto="0 0 0 1.1 0 0" size="0.07"/>
          <body name="arm2_link3" pos="1.1 0 0">
            <joint name="arm2_j3" axis="0 1 0" range="-160 160"/>
            <inertial pos="0.5 0 0" mass="0.4" diaginertia="0.001 0.034 0.034"/>
            <geom type="capsule" fromto="0 0 0 1.0 0 0" size="0.06"/>
            <body name="arm2_link4" pos="1.0 0 0">
              <joint name="arm2_j4" axis="1 0 0" range="-270 270"/>
              <inertial pos="0.05 0 0" mass="0.15" diaginertia="0.0005 0.0005 0.0005"/>
              <geom type="cylinder" fromto="0 0 0 0.1 0 0" size="0.05"/>
              <body name="arm2_link5" pos="0.1 0 0">
                <joint name="arm2_j5" axis="0 1 0" range="-120 120"/>
                <inertial pos="0.05 0 0" mass="0.1" diaginertia="0.0003 0.0003 0.0003"/>
                <geom type="cylinder" fromto="0 0 0 0.1 0 0" size="0.045"/>
                <body name="arm2_link6" pos="0.1 0 0">
                  <joint name="arm2_j6" axis="1 0 0" range="-270 270"/>
                  <inertial pos="0.03 0 0" mass="0.05" diaginertia="0.0001 0.0001 0.0001"/>
                  <geom type="cylinder" fromto="0 0 0 0.06 0 0" size="0.06" rgba="0.2 0.2 0.2 1"/>
                  <site name="arm2_ee" pos="0.06 0 0" euler="0 0 -90" size="0.05" rgba="0.2 0.9 0.9 1"/>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
    <body name="arm3_base" pos="-1.16 -4.39 -2.4" euler="0 0 68" childclass="arm">
      <geom type="cylinder" pos="0 0 0.2" size="0.18 0.2"/>
      <body name="arm3_link1" pos="0 0 0.4">
        <joint name="arm3_j1" axis="0 0 1" range="-170 170"/>
        <inertial pos="0 0 0.1" mass="0.8" diaginertia="0.008 0.008 0.006"/>
        <geom type="cylinder" pos="0 0 0.1" size="0.12 0.1"/>
        <body name="arm3_link2" pos="0 0 0.2">
          <joint name="arm3_j2" axis="0 1 0" range="-120 120"/>
          <inertial pos="0.55 0 0" mass="0.6" diaginertia="0.002 0.061 0.061"/>
          <geom type="capsule" fromto="0 0 0 1.1 0 0" size="0.07"/>
          <body name="arm3_link3" pos="1.1 0 0">
            <joint name="arm3_j3" axis="0 1 0" range="-160 160"/>
            <inertial pos="0.5 0 0" mass="0.4" diaginertia="0.001 0.034 0.034"/>
            <geom type="capsule" fromto="0 0 0 1.0 0 0" size="0.06"/>
            <body name="arm3_link4" pos="1.0 0 0">
              <joint name="arm3_j4" axis="1 0 0" range="-270 270"/>
              <inertial pos="0.05 0 0" mass="0.15" diaginertia="0.0005 0.0005 0.0005"/>
              <geom type="cylinder" fromto="0 0 0 0.1 0 0" size="0.05"/>
              <body name="arm3_link5" pos="0.1 0 0">
                <joint name="arm3_j5" axis="0 1 0" range="-120 120"/>
                <inertial pos="0.05 0 0" mass="0.1" diaginertia="0.0003 0.0003 0.0003"/>
                <geom type="cylinder" fromto="0 0 0 0.1 0 0" size="0.045"/>
                <body name="arm3_link6" pos="0.1 0 0">
                  <joint name="arm3_j6" axis="1 0 0" range="-270 270"/>
                  <inertial pos="0.03 0 0" mass="0.05" diaginertia="0.0001 0.0001 0.0001"/>
                  <geom type="cylinder" fromto="0 0 0 0.06 0 0" size="0.06" rgba="0.2 0.2 0.2 1"/>
                  <site name="arm3_ee" pos="0.06 0 0" euler="0 0 -90" size="0.05" rgba="0.2 0.9 0.9 1"/>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <keyframe>
    <!-- the arms on their grasps (elbow up): where inverse kinematics starts -->
    <key name="grasp" qpos="2 -2 -2 1 0 0 0 -0.45228367 -1.35303842 1.65344767 -0.641277126 -0.771763307 -0.00861227018 -0.452882126 -1.57004656 1.8462729 -1.05995957 -0.525441098 0.995933228 -0.334109577 -1.00314709 1.02916153 0.404409896 0.708777979 -0.219217932"/>
  </keyframe>
  <equality>
    <weld name="arm1_hold" site1="arm1_ee" site2="grasp1"/>
    <weld name="arm2_hold" site1="arm2_ee" site2="grasp2"/>
    <weld name="arm3_hold" site1="arm3_ee" site2="grasp3"/>
  </equality>
  <actuator>
    <motor name="arm1_j1" joint="arm1_j1" ctrlrange="-400 400"/>
    <motor name="arm1_j2" joint="arm1_j2" ctrlrange="-400 400"/>
    <motor name="arm1_j3" joint="arm1_j3" ctrlrange="-300 300"/>
    <motor name="arm1_j4" joint="arm1_j4" ctrlrange="-80 80"/>
    <motor name="arm1_j5" joint="arm1_j5" ctrlrange="-80 80"/>
    <motor name="arm1_j6" joint="arm1_j6" ctrlrange="-80 80"/>
    <motor name="arm2_j1" joint="arm2_j1" ctrlrange="-400 400"/>
    <motor name="arm2_j2" joint="arm2_j2" ctrlrange="-400 400"/>
    <motor name="arm2_j3" joint="arm2_j3" ctrlrange="-300 300"/>
    <motor name="arm2_j4" joint="arm2_j4" ctrlrange="-80 80"/>
    <motor name="arm2_j5" joint="arm2_j5" ctrlrange="-80 80"/>
    <motor name="arm2_j6" joint="arm2_j6" ctrlrange="-80 80"/>
    <motor name="arm3_j1" joint="arm3_j1" ctrlrange="-400 400"/>
    <motor name="arm3_j2" joint="arm3_j2" ctrlrange="-400 400"/>
    <motor name="arm3_j3" joint="arm3_j3" ctrlrange="-300 300"/>
    <motor name="arm3_j4" joint="arm3_j4" ctrlrange="-80 80"/>
    <motor name="arm3_j5" joint="arm3_j5" ctrlrange="-80 80"/>
    <motor name="arm3_j6" joint="arm3_j6" ctrlrange="-80 80"/>
  </actuator>
</mujoco>
