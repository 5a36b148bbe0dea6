<!-- Two arms carrying a 4 kg box through free space (coopctl's `transport` scene). The box is
     grasped at the centres of its two end faces; the "tool" is the box's centre, the point whose
     path the task gives. {C} (site "surface") is only the task's frame here: nothing is touched.
     Geoms are visual only (no contacts). Angles in degrees. -->
<mujoco model="transport">
  <compiler angle="degree"/>
  <option timestep="0.001" gravity="0 0 -9.81"/>
  <visual>
    <global offwidth="1280" offheight="720"/>
  </visual>
  <default>
    <geom contype="0" conaffinity="0"/>
    <site size="0.03" rgba="0.9 0.2 0.2 1"/>
  </default>
  <worldbody>
    <light pos="0 -3 3" dir="0 1 -1" directional="true"/>
    <!-- {C}: x forward, y up (the world z), z toward -y of the world; the box starts at its origin -->
    <site name="surface" pos="0 0 0.8" euler="90 0 0" size="0.03" rgba="0.2 0.9 0.2 1"/>
    <geom name="table" type="box" pos="0.4 0 0.35" size="0.7 0.4 0.02" rgba="0.6 0.6 0.65 1"/>
    <body name="object" pos="0 0 0.8">
      <freejoint name="object"/>
      <inertial pos="0 0 0" mass="4" diaginertia="0.0433 0.0667 0.0833"/>
      <geom name="box" type="box" size="0.2 0.15 0.1" rgba="0.7 0.5 0.3 1"/>
      <site name="grasp1" pos="0 0.15 0" euler="-90 0 0"/>
      <site name="grasp2" pos="0 -0.15 0" euler="90 0 0"/>
      <site name="tool" pos="0 0 0" euler="90 0 0" rgba="0.9 0.8 0.1 1"/>
    </body>
  </worldbody>
</mujoco>
