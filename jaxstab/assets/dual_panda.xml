<!--
  jaxstab default dual arm: two Franka Emika Panda arms on a common base, facing each other
  across a table. Kinematic and inertial parameters are Franka's published Panda values (the
  ones of franka_description / example-robot-data panda.urdf): joint origins, link masses,
  centres of mass and inertia tensors, joint ranges, and joint torque limits (87 N m for
  joints 1-4, 12 N m for joints 5-7) as motor force ranges. No meshes: capsules and boxes only.

  World frame: z up, table top at z = 0, the arms' bases (link0) at y = -0.6 (left) and
  y = +0.6 (right), each base's x axis pointing at the other arm. The region between the arms,
  around the origin just above the table, is where the held object goes.
  Tools: sites left_tool / right_tool at the hand's TCP (0.1034 m beyond the hand flange), z
  out of the gripper, x and y as the Panda hand frame (fingers close along y). Sites
  left_flange / right_flange mark the arm flanges (panda_link8).
-->
<mujoco model="jaxstab_dual_panda">
  <compiler angle="radian" autolimits="true"/>
  <option gravity="0 0 -9.81"/>
  <default>
    <joint type="hinge" axis="0 0 1" damping="0.003"/>
    <geom contype="0" conaffinity="0" rgba="0.9 0.9 0.9 1" density="0"/>
    <site size="0.01" rgba="1 0 0 1"/>
  </default>
  <worldbody>
    <light pos="0 0 3" dir="0 0 -1"/>
    <geom name="floor" type="plane" pos="0 0 -0.75" size="2 2 0.1" rgba="0.5 0.5 0.5 1"/>
    <geom name="table" type="box" pos="0 0 -0.05" size="0.45 0.8 0.05" rgba="0.6 0.45 0.3 1"
          contype="1" conaffinity="1"/>
    <body name="left_link0" pos="0 -0.6 0" quat="0.7071067811865476 0 0 0.7071067811865475">
      <inertial pos="-0.041018 -0.00014 0.049974" mass="0.629769" fullinertia="0.00315 0.00388 0.004285 8.2904e-07 0.00015 8.2299e-06"/>
      <geom type="capsule" fromto="0 0 0 0 0 0.333" size="0.07"/>
      <body name="left_link1" pos="0 0 0.333">
        <inertial pos="0.003875 0.002081 -0.04762" mass="4.970684" fullinertia="0.70337 0.70661 0.009117 -0.000139 0.006772 0.019169"/>
        <joint name="left_joint1" range="-2.8973 2.8973"/>
        <geom type="sphere" size="0.06"/>
        <body name="left_link2" pos="0 0 0" quat="0.7071067811865476 -0.7071067811865475 0 0">
          <inertial pos="-0.003141 -0.02872 0.003495" mass="0.646926" fullinertia="0.007962 0.02811 0.025995 -0.003925 0.010254 0.000704"/>
          <joint name="left_joint2" range="-1.7628 1.7628"/>
          <geom type="capsule" fromto="0 0 0 0 -0.316 0" size="0.06"/>
          <body name="left_link3" pos="0 -0.316 0" quat="0.7071067811865476 0.7071067811865475 0 0">
            <inertial pos="0.027518 0.039252 -0.066502" mass="3.228604" fullinertia="0.037242 0.036155 0.01083 -0.004761 -0.011396 -0.012805"/>
            <joint name="left_joint3" range="-2.8973 2.8973"/>
            <geom type="capsule" fromto="0 0 0 0.0825 0 0" size="0.055"/>
            <body name="left_link4" pos="0.0825 0 0" quat="0.7071067811865476 0.7071067811865475 0 0">
              <inertial pos="-0.05317 0.104419 0.027454" mass="3.587895" fullinertia="0.025853 0.019552 0.028323 0.007796 -0.001332 0.008641"/>
              <joint name="left_joint4" range="-3.0718 -0.0698"/>
              <geom type="capsule" fromto="0 0 0 -0.0825 0.384 0" size="0.055"/>
              <body name="left_link5" pos="-0.0825 0.384 0" quat="0.7071067811865476 -0.7071067811865475 0 0">
                <inertial pos="-0.011953 0.041065 -0.038437" mass="1.225946" fullinertia="0.035549 0.029474 0.008627 -0.002117 -0.004037 0.000229"/>
                <joint name="left_joint5" range="-2.8973 2.8973"/>
                <geom type="sphere" size="0.05"/>
                <body name="left_link6" pos="0 0 0" quat="0.7071067811865476 0.7071067811865475 0 0">
                  <inertial pos="0.060149 -0.014117 -0.010517" mass="1.666555" fullinertia="0.001964 0.004354 0.005433 0.000109 -0.001158 0.000341"/>
                  <joint name="left_joint6" range="-0.0175 3.7525"/>
                  <geom type="capsule" fromto="0 0 0 0.088 0 0" size="0.045"/>
                  <body name="left_link7" pos="0.088 0 0" quat="0.7071067811865476 0.7071067811865475 0 0">
                    <inertial pos="0.010517 -0.004252 0.061597" mass="0.735522" fullinertia="0.012516 0.010027 0.004815 -0.000428 -0.001196 -0.000741"/>
                    <joint name="left_joint7" range="-2.8973 2.8973"/>
                    <geom type="capsule" fromto="0 0 0 0 0 0.107" size="0.04"/>
                    <site name="left_flange" pos="0 0 0.107"/>
                    <body name="left_hand" pos="0 0 0.107" quat="0.9238795325112867 0 0 -0.3826834323650898">
                      <inertial pos="-0.01 0 0.03" mass="0.73" diaginertia="0.001 0.0025 0.0017"/>
                      <geom type="box" pos="0 0 0.03" size="0.03 0.1 0.03"/>
                      <site name="left_tool" pos="0 0 0.1034"/>
                      <body name="left_leftfinger" pos="0 0 0.0584">
                        <inertial pos="0 0 0" mass="0.015" diaginertia="2.375e-06 2.375e-06 7.5e-07"/>
                        <joint name="left_finger_joint1" type="slide" axis="0 1 0" range="0 0.04"/>
                        <geom type="box" pos="0 0.0076 0.045" size="0.009 0.0076 0.009"/>
                      </body>
                      <body name="left_rightfinger" pos="0 0 0.0584">
                        <inertial pos="0 0 0" mass="0.015" diaginertia="2.375e-06 2.375e-06 7.5e-07"/>
                        <joint name="left_finger_joint2" type="slide" axis="0 -1 0" range="0 0.04"/>
                        <geom type="box" pos="0 -0.0076 0.045" size="0.009 0.0076 0.009"/>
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
    <body name="right_link0" pos="0 0.6 0" quat="0.7071067811865476 0 0 -0.7071067811865475">
      <inertial pos="-0.041018 -0.00014 0.049974" mass="0.629769" fullinertia="0.00315 0.00388 0.004285 8.2904e-07 0.00015 8.2299e-06"/>
      <geom type="capsule" fromto="0 0 0 0 0 0.333" size="0.07"/>
      <body name="right_link1" pos="0 0 0.333">
        <inertial pos="0.003875 0.002081 -0.04762" mass="4.970684" fullinertia="0.70337 0.70661 0.009117 -0.000139 0.006772 0.019169"/>
        <joint name="right_joint1" range="-2.8973 2.8973"/>
        <geom type="sphere" size="0.06"/>
        <body name="right_link2" pos="0 0 0" quat="0.7071067811865476 -0.7071067811865475 0 0">
          <inertial pos="-0.003141 -0.02872 0.003495" mass="0.646926" fullinertia="0.007962 0.02811 0.025995 -0.003925 0.010254 0.000704"/>
          <joint name="right_joint2" range="-1.7628 1.7628"/>
          <geom type="capsule" fromto="0 0 0 0 -0.316 0" size="0.06"/>
          <body name="right_link3" pos="0 -0.316 0" quat="0.7071067811865476 0.7071067811865475 0 0">
            <inertial pos="0.027518 0.039252 -0.066502" mass="3.228604" fullinertia="0.037242 0.036155 0.01083 -0.004761 -0.011396 -0.012805"/>
            <joint name="right_joint3" range="-2.8973 2.8973"/>
            <geom type="capsule" fromto="0 0 0 0.0825 0 0" size="0.055"/>
            <body name="right_link4" pos="0.0825 0 0" quat="0.7071067811865476 0.7071067811865475 0 0">
              <inertial pos="-0.05317 0.104419 0.027454" mass="3.587895" fullinertia="0.025853 0.019552 0.028323 0.007796 -0.001332 0.008641"/>
              <joint name="right_joint4" range="-3.0718 -0.0698"/>
              <geom type="capsule" fromto="0 0 0 -0.0825 0.384 0" size="0.055"/>
              <body name="right_link5" pos="-0.0825 0.384 0" quat="0.7071067811865476 -0.7071067811865475 0 0">
                <inertial pos="-0.011953 0.041065 -0.038437" mass="1.225946" fullinertia="0.035549 0.029474 0.008627 -0.002117 -0.004037 0.000229"/>
                <joint name="right_joint5" range="-2.8973 2.8973"/>
                <geom type="sphere" size="0.05"/>
                <body name="right_link6" pos="0 0 0" quat="0.7071067811865476 0.7071067811865475 0 0">
                  <inertial pos="0.060149 -0.014117 -0.010517" mass="1.666555" fullinertia="0.001964 0.004354 0.005433 0.000109 -0.001158 0.000341"/>
                  <joint name="right_joint6" range="-0.0175 3.7525"/>
                  <geom type="capsule" fromto="0 0 0 0.088 0 0" size="0.045"/>
                  <body name="right_link7" pos="0.088 0 0" quat="0.7071067811865476 0.7071067811865475 0 0">
                    <inertial pos="0.010517 -0.004252 0.061597" mass="0.735522" fullinertia="0.012516 0.010027 0.004815 -0.000428 -0.001196 -0.000741"/>
                    <joint name="right_joint7" range="-2.8973 2.8973"/>
                    <geom type="capsule" fromto="0 0 0 0 0 0.107" size="0.04"/>
                    <site name="right_flange" pos="0 0 0.107"/>
                    <body name="right_hand" pos="0 0 0.107" quat="0.9238795325112867 0 0 -0.3826834323650898">
                      <inertial pos="-0.01 0 0.03" mass="0.73" diaginertia="0.001 0.0025 0.0017"/>
                      <geom type="box" pos="0 0 0.03" size="0.03 0.1 0.03"/>
                      <site name="right_tool" pos="0 0 0.1034"/>
                      <body name="right_leftfinger" pos="0 0 0.0584">
                        <inertial pos="0 0 0" mass="0.015" diaginertia="2.375e-06 2.375e-06 7.5e-07"/>
                        <joint name="right_finger_joint1" type="slide" axis="0 1 0" range="0 0.04"/>
                        <geom type="box" pos="0 0.0076 0.045" size="0.009 0.0076 0.009"/>
                      </body>
                      <body name="right_rightfinger" pos="0 0 0.0584">
                        <inertial pos="0 0 0" mass="0.015" diaginertia="2.375e-06 2.375e-06 7.5e-07"/>
                        <joint name="right_finger_joint2" type="slide" axis="0 -1 0" range="0 0.04"/>
                        <geom type="box" pos="0 -0.0076 0.045" size="0.009 0.0076 0.009"/>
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
  <keyframe>
    <!-- Franka's "ready" pose for both arms, fingers open. -->
    <key name="home" qpos="0 -0.785398 0 -2.356194 0 1.570796 0.785398 0.04 0.04 0 -0.785398 0 -2.356194 0 1.570796 0.785398 0.04 0.04" ctrl="0 0 0 0 0 0 0 0 0 0 0 0 0 0"/>
  </keyframe>
  <actuator>
    <motor name="left_motor1" joint="left_joint1" gear="1" ctrlrange="-87 87" forcerange="-87 87"/>
    <motor name="left_motor2" joint="left_joint2" gear="1" ctrlrange="-87 87" forcerange="-87 87"/>
    <motor name="left_motor3" joint="left_joint3" gear="1" ctrlrange="-87 87" forcerange="-87 87"/>
    <motor name="left_motor4" joint="left_joint4" gear="1" ctrlrange="-87 87" forcerange="-87 87"/>
    <motor name="left_motor5" joint="left_joint5" gear="1" ctrlrange="-12 12" forcerange="-12 12"/>
    <motor name="left_motor6" joint="left_joint6" gear="1" ctrlrange="-12 12" forcerange="-12 12"/>
    <motor name="left_motor7" joint="left_joint7" gear="1" ctrlrange="-12 12" forcerange="-12 12"/>
    <motor name="right_motor1" joint="right_joint1" gear="1" ctrlrange="-87 87" forcerange="-87 87"/>
    <motor name="right_motor2" joint="right_joint2" gear="1" ctrlrange="-87 87" forcerange="-87 87"/>
    <motor name="right_motor3" joint="right_joint3" gear="1" ctrlrange="-87 87" forcerange="-87 87"/>
    <motor name="right_motor4" joint="right_joint4" gear="1" ctrlrange="-87 87" forcerange="-87 87"/>
    <motor name="right_motor5" joint="right_joint5" gear="1" ctrlrange="-12 12" forcerange="-12 12"/>
    <motor name="right_motor6" joint="right_joint6" gear="1" ctrlrange="-12 12" forcerange="-12 12"/>
    <motor name="right_motor7" joint="right_joint7" gear="1" ctrlrange="-12 12" forcerange="-12 12"/>
  </actuator>
</mujoco>
