<!--
  Franka Research 3, one arm with the Franka Hand, written by gms_jax from published facts
  (shared/docs/FACTS.md sections 1-5). No third-party model files were copied.

  Frames: every joint rotates about its body's local z axis at the body origin (modified DH
  expressed as MJCF offsets, FACTS 1). Collision geometry is the vendor capsule set (FACTS 5a),
  not inflated; these capsules are also the visuals, since the project ships no meshes.
  Contacts are off for the robot geoms (contype = conaffinity = 0): gms_jax measures clearance
  with its exact capsule geometry, and batched MJX physics runs without collision detection.
  Position servos use the stiff simulation gains of FACTS 3. Every moving body has gravcomp="1":
  the FR3 controller compensates gravity itself, so a position command is not fighting it.

  Attach this model twice with prefixes "left/" and "right/" (see dual_fr3.xml).
-->
<mujoco model="fr3">
  <compiler angle="radian" autolimits="true"/>

  <default>
    <default class="fr3">
      <joint type="hinge" axis="0 0 1" damping="0.21" armature="0.195" frictionloss="1.137"/>
      <geom type="capsule" contype="0" conaffinity="0" group="0" density="0" rgba="0.92 0.92 0.95 1"/>
      <site group="4" size="0.005" rgba="1 0.2 0.2 1"/>
      <default class="wrist">
        <joint armature="0.074"/>
      </default>
      <default class="finger">
        <joint type="slide" axis="0 1 0" range="0 0.04" damping="1" armature="0.01" frictionloss="0"/>
        <geom type="box" rgba="0.15 0.15 0.15 1"/>
      </default>
    </default>
  </default>

  <worldbody>
    <body name="link0" childclass="fr3">
      <inertial pos="-0.0172 0.0004 0.0745" mass="2.3966" diaginertia="0.01 0.01 0.01"/>
      <!-- link0 is welded to the world: its inertia never enters the dynamics. -->
      <geom name="capsule_link0" fromto="-0.09 0 0.06 -0.06 0 0.06" size="0.06"/>
      <body name="link1" gravcomp="1" pos="0 0 0.333">
        <inertial pos="4.128e-07 -0.0181251 -0.0386036" quat="0.998098 -0.0605364 0.00380499 0.0110109"
                  mass="2.92747" diaginertia="0.0239286 0.0227246 0.00610634"/>
        <joint name="joint1" range="-2.7437 2.7437" actuatorfrcrange="-87 87"/>
        <geom name="capsule_link1" fromto="0 0 -0.333 0 0 -0.05" size="0.06"/>
        <body name="link2" gravcomp="1" quat="1 -1 0 0">
          <inertial pos="0.00318289 -0.0743222 0.00881461" quat="0.502599 0.584437 -0.465998 0.434366"
                    mass="2.93554" diaginertia="0.0629567 0.0411924 0.0246371"/>
          <joint name="joint2" range="-1.7837 1.7837" actuatorfrcrange="-87 87"/>
          <geom name="capsule_link2" fromto="0 0 -0.06 0 0 0.06" size="0.06"/>
          <body name="link3" gravcomp="1" pos="0 -0.316 0" quat="1 1 0 0">
            <inertial pos="0.0407016 -0.00482006 -0.0289731" quat="0.921025 -0.244161 0.155272 0.260745"
                      mass="2.2449" diaginertia="0.0267409 0.0189869 0.0171587"/>
            <joint name="joint3" range="-2.9007 2.9007" actuatorfrcrange="-87 87"/>
            <geom name="capsule_link3" fromto="0 0 -0.22 0 0 -0.07" size="0.06"/>
            <body name="link4" gravcomp="1" pos="0.0825 0 0" quat="1 1 0 0">
              <inertial pos="-0.0459101 0.0630493 -0.00851879" quat="0.438018 0.803311 0.00937812 0.403414"
                        mass="2.6156" diaginertia="0.05139 0.0372717 0.0160047"/>
              <joint name="joint4" range="-3.0421 -0.1518" actuatorfrcrange="-87 87"/>
              <geom name="capsule_link4" fromto="0 0 -0.06 0 0 0.06" size="0.06"/>
              <body name="link5" gravcomp="1" pos="-0.0825 0.384 0" quat="1 -1 0 0">
                <inertial pos="-0.00160396 0.0292536 -0.0972966" quat="0.919031 0.125604 0.0751531 -0.366003"
                          mass="2.32712" diaginertia="0.0579335 0.0449144 0.0130634"/>
                <joint name="joint5" class="wrist" range="-2.8065 2.8065" frictionloss="0.763"
                       actuatorfrcrange="-12 12"/>
                <geom name="capsule_link5a" fromto="0 0 -0.31 0 0 -0.21" size="0.06"/>
                <geom name="capsule_link5b" fromto="0 0.08 -0.20 0 0.08 -0.06" size="0.025"/>
                <body name="link6" gravcomp="1" quat="1 1 0 0">
                  <inertial pos="0.0597131 -0.0410295 -0.0101693" quat="0.621301 0.552665 0.510011 0.220081"
                            mass="1.81704" diaginertia="0.0175039 0.0161123 0.00193529"/>
                  <joint name="joint6" class="wrist" range="0.5445 4.5169" frictionloss="0.44"
                         actuatorfrcrange="-12 12"/>
                  <geom name="capsule_link6" fromto="0 0 -0.07 0 0 0.01" size="0.05"/>
                  <body name="link7" gravcomp="1" pos="0.088 0 0" quat="1 1 0 0">
                    <inertial pos="0.00452258 0.00862619 -0.0161633" quat="0.727579 0.0978688 -0.24906 0.63168"
                              mass="0.627143" diaginertia="0.000223836 0.000223642 5.64132e-07"/>
                    <joint name="joint7" class="wrist" range="-3.0159 3.0159" frictionloss="0.248"
                           actuatorfrcrange="-12 12"/>
                    <geom name="capsule_link7a" fromto="0 0 -0.06 0 0 0.08" size="0.04"/>
                    <geom name="capsule_link7b" fromto="0.0389 0.0389 0.082 0.0460 0.0460 0.082" size="0.03"/>
                    <!-- Hand frame: the flange (z + 0.107) rotated -pi/4 about z (FACTS 4). -->
                    <body name="hand" gravcomp="1" pos="0 0 0.107" quat="0.9238795325112867 0 0 -0.3826834323650898">
                      <inertial pos="-0.01 0 0.03" mass="0.73" diaginertia="0.001 0.0025 0.0017"/>
                      <geom name="capsule_hand_a" fromto="0 -0.05 0.04 0 0.05 0.04" size="0.04"/>
                      <geom name="capsule_hand_b" fromto="0 -0.05 0.10 0 0.05 0.10" size="0.02"/>
                      <site name="tcp" pos="0 0 0.1034"/>
                      <body name="left_finger" gravcomp="1" pos="0 0 0.0584">
                        <inertial pos="0 0.00758 0.04525" mass="0.015" diaginertia="2.4e-6 2.4e-6 1.0e-6"/>
                        <joint name="finger_joint1" class="finger"/>
                        <geom name="pad_left" class="finger" pos="0 0.00758 0.04525" size="0.00875 0.0076 0.00925"/>
                      </body>
                      <!-- The second finger mirrors the first: rotated pi about z, same local +y stroke. -->
                      <body name="right_finger" gravcomp="1" pos="0 0 0.0584" quat="0 0 0 1">
                        <inertial pos="0 0.00758 0.04525" mass="0.015" diaginertia="2.4e-6 2.4e-6 1.0e-6"/>
                        <joint name="finger_joint2" class="finger"/>
                        <geom name="pad_right" class="finger" pos="0 0.00758 0.04525" size="0.00875 0.0076 0.00925"/>
                      </body>
                    </body>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <equality>
    <joint name="finger_mirror" joint1="finger_joint2" joint2="finger_joint1" polycoef="0 1 0 0 0"
           solref="0.005 1"/>
  </equality>

  <actuator>
    <!-- Position servos, stiff FR3 simulation gains (FACTS 3); ctrl range = joint range. -->
    <position name="actuator1" joint="joint1" kp="4500" kv="450" inheritrange="1" forcerange="-87 87"/>
    <position name="actuator2" joint="joint2" kp="4500" kv="450" inheritrange="1" forcerange="-87 87"/>
    <position name="actuator3" joint="joint3" kp="3500" kv="350" inheritrange="1" forcerange="-87 87"/>
    <position name="actuator4" joint="joint4" kp="3500" kv="350" inheritrange="1" forcerange="-87 87"/>
    <position name="actuator5" joint="joint5" kp="2000" kv="200" inheritrange="1" forcerange="-12 12"/>
    <position name="actuator6" joint="joint6" kp="2000" kv="200" inheritrange="1" forcerange="-12 12"/>
    <position name="actuator7" joint="joint7" kp="2000" kv="200" inheritrange="1" forcerange="-12 12"/>
    <position name="actuator_fingers" joint="finger_joint1" kp="100" kv="10" inheritrange="1" forcerange="-20 20"/>
  </actuator>

  <custom>
    <!-- FR3 joint velocity limits [rad/s] (FACTS 2); MJCF has no native field for them. -->
    <numeric name="qd_max" data="2.62 2.62 2.62 2.62 5.26 4.18 5.26"/>
  </custom>
</mujoco>
