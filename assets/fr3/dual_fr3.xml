<!--
  Two FR3 arms of the "Give me scissors" setup (FACTS 6), written by gms_jax.
  World frame = base of the left arm (arm 1). The right arm (arm 2) base is the homogeneous
  transform of the reference code, orthonormalised: pos = its translation, quat = its rotation
  (max entry change 4.3e-7). gms_jax.robot.load_dual_arm_spec() can override it.
  A table plane at the base height and two mocap obstacle spheres (radius 0.03 m).
-->
<mujoco model="dual_fr3">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.002" integrator="implicitfast"/>

  <asset>
    <model name="fr3" file="fr3.xml"/>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.35 0.4 0.45" rgb2="0.3 0.35 0.4"
             width="256" height="256"/>
    <material name="table" texture="grid" texrepeat="6 6" reflectance="0.05"/>
  </asset>

  <visual>
    <global offwidth="1280" offheight="720"/>
  </visual>

  <worldbody>
    <light name="top" pos="0 -0.3 2.5" dir="0 0 -1" directional="true"/>
    <geom name="table" type="plane" size="1.5 1.5 0.05" pos="0.2 -0.3 0" material="table"
          contype="0" conaffinity="0"/>
    <frame name="left_base">
      <attach model="fr3" body="link0" prefix="left/"/>
    </frame>
    <frame name="right_base" pos="-0.292139 -0.632678 -0.000218"
           quat="0.99970119 -0.01047113 -0.00828498 -0.02047537">
      <attach model="fr3" body="link0" prefix="right/"/>
    </frame>
    <body name="obstacle_1" mocap="true" pos="0.386 0.2 0.2">
      <geom name="obstacle_1" type="sphere" size="0.03" rgba="0.9 0.2 0.2 1" contype="0" conaffinity="0"/>
    </body>
    <body name="obstacle_2" mocap="true" pos="0.2 -0.9 0.0">
      <geom name="obstacle_2" type="sphere" size="0.03" rgba="0.2 0.4 0.9 1" contype="0" conaffinity="0"/>
    </body>
    <camera name="overview" pos="1.8 -0.3 1.2" xyaxes="0 1 0 -0.5 0 0.87"/>
  </worldbody>

  <keyframe>
    <!-- The paper's start: q = (0, -pi/4, 0, -3pi/4, 0, pi/2, pi/4) on both arms, fingers open. -->
    <key name="home"
         qpos="0 -0.7853981633974483 0 -2.356194490192345 0 1.5707963267948966 0.7853981633974483 0.04 0.04
               0 -0.7853981633974483 0 -2.356194490192345 0 1.5707963267948966 0.7853981633974483 0.04 0.04"
         ctrl="0 -0.7853981633974483 0 -2.356194490192345 0 1.5707963267948966 0.7853981633974483 0.04
               0 -0.7853981633974483 0 -2.356194490192345 0 1.5707963267948966 0.7853981633974483 0.04"
         mpos="0.386 0.2 0.2 0.2 -0.9 0.0"/>
  </keyframe>
</mujoco>
