<!-- coopctl's `wipe` scene (issue 40): the paper's three grasps on a lighter, 6 kg holder whose
     tool presses on a plate tilted by 20 degrees about the world x axis. {C} (site "surface")
     lies on the plate: its y axis is the plate's normal, material (the plate) fills y_C > 0,
     and the tool starts at its origin. Geoms are visual only (no contacts). Angles in degrees. -->
<mujoco model="wipe">
  <compiler angle="degree"/>
  <option timestep="0.001" gravity="0 0 -9.81"/>
  <visual>
    <global offwidth="1280" offheight="720"/>
  </visual>
  <default>
    <geom contype="0" conaffinity="0"/>
    <site size="0.08" rgba="0.9 0.2 0.2 1"/>
  </default>
  <worldbody>
    <light pos="0 -6 6" dir="0 1 -1" directional="true"/>
    <!-- {C} on the plate: y axis its normal, the plate fills y_C > 0 -->
    <site name="surface" pos="0 2 0" euler="20 0 0" size="0.05" rgba="0.2 0.9 0.2 1"/>
    <geom name="plate" type="box" pos="0 2.047 0.017" euler="20 0 0" size="0.6 0.05 0.6" rgba="0.6 0.6 0.65 1"/>
    <!-- The holder: COM at p_o = (2, -2, -2), so the tool starts at the origin of {C}. -->
    <body name="object" pos="2 -2 -2">
      <freejoint name="object"/>
      <inertial pos="0 0 0" mass="6" diaginertia="4.8 4.8 4.8"/>
      <geom name="holder" type="box" pos="-0.5 0.75 1" size="1.6 1.85 0.3" rgba="0.3 0.4 0.7 0.6"/>  <!-- reaches every grasp site: the arms hold it -->
      <geom name="arm_link" type="capsule" fromto="-2 1 1.3 -2 4 2" size="0.1" rgba="0.3 0.4 0.7 1"/>
      <geom name="tool_disk" type="cylinder" pos="-2 3.95 2" euler="90 0 0" size="0.1 0.05" rgba="0.8 0.6 0.2 1"/>
      <site name="grasp1" pos="1 -1 1" euler="30 -30 20"/>
      <site name="grasp2" pos="1 2 1" euler="0 0 40"/>
      <site name="grasp3" pos="-2 -1 1" euler="-30 30 -20"/>
      <site name="tool" pos="-2 4 2" rgba="0.9 0.8 0.1 1"/>
    </body>
  </worldbody>
</mujoco>
