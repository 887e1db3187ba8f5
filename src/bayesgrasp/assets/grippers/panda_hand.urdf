<?xml version="1.0"?>
<!-- Franka Panda hand on its own (no arm), for bayesgrasp's lift test.
     Root link = the flange frame.  Mesh paths are relative to pybullet_data;
     bayesgrasp.sim.gripper rewrites them to absolute paths at load time.
     The grasp (TCP) frame is 0.0622 m along +z from the flange: fingertips
     (z = 0.0584 + 0.0538 = 0.1122 in the flange frame) lie at z = +0.05 in it.
     Fingers: prismatic along +y (left) / -y (right), 0 .. 0.04 m each
     (opening 0 .. 0.08 m between the inner pad faces).
     Finger contacts, effort and limits are the clutter benchmark's reference hand
     (VGN's panda/hand.urdf): soft contacts (stiffness 30000, damping 1000),
     spinning friction 0.1, lateral friction 1.0, effort 20 N, velocity 0.2 m/s. -->
<robot name="bayesgrasp_panda_hand">
  <link name="panda_hand">
    <inertial>
      <!-- At the link origin, so the base's inertial frame is the flange frame. -->
      <origin rpy="0 0 0" xyz="0 0 0"/>
      <mass value="0.81"/>
      <inertia ixx="0.003" ixy="0" ixz="0" iyy="0.003" iyz="0" izz="0.003"/>
    </inertial>
    <visual>
      <geometry><mesh filename="franka_panda/meshes/visual/hand.obj"/></geometry>
    </visual>
    <collision>
      <geometry><mesh filename="franka_panda/meshes/collision/hand.obj"/></geometry>
    </collision>
  </link>
  <link name="panda_leftfinger">
    <contact>
      <friction_anchor/>
      <stiffness value="30000.0"/>
      <damping value="1000.0"/>
      <spinning_friction value="0.1"/>
      <lateral_friction value="1.0"/>
    </contact>
    <inertial>
      <origin rpy="0 0 0" xyz="0 0.01 0.03"/>
      <mass value="0.1"/>
      <inertia ixx="0.0001" ixy="0" ixz="0" iyy="0.0001" iyz="0" izz="0.0001"/>
    </inertial>
    <visual>
      <geometry><mesh filename="franka_panda/meshes/visual/finger.obj"/></geometry>
    </visual>
    <collision>
      <geometry><mesh filename="franka_panda/meshes/collision/finger.obj"/></geometry>
    </collision>
  </link>
  <link name="panda_rightfinger">
    <contact>
      <friction_anchor/>
      <stiffness value="30000.0"/>
      <damping value="1000.0"/>
      <spinning_friction value="0.1"/>
      <lateral_friction value="1.0"/>
    </contact>
    <inertial>
      <origin rpy="0 0 0" xyz="0 -0.01 0.03"/>
      <mass value="0.1"/>
      <inertia ixx="0.0001" ixy="0" ixz="0" iyy="0.0001" iyz="0" izz="0.0001"/>
    </inertial>
    <visual>
      <origin rpy="0 0 3.14159265359" xyz="0 0 0"/>
      <geometry><mesh filename="franka_panda/meshes/visual/finger.obj"/></geometry>
    </visual>
    <collision>
      <origin rpy="0 0 3.14159265359" xyz="0 0 0"/>
      <geometry><mesh filename="franka_panda/meshes/collision/finger.obj"/></geometry>
    </collision>
  </link>
  <joint name="panda_finger_joint1" type="prismatic">
    <parent link="panda_hand"/>
    <child link="panda_leftfinger"/>
    <origin rpy="0 0 0" xyz="0 0 0.0584"/>
    <axis xyz="0 1 0"/>
    <limit effort="20" lower="0.0" upper="0.04" velocity="0.2"/>
  </joint>
  <joint name="panda_finger_joint2" type="prismatic">
    <parent link="panda_hand"/>
    <child link="panda_rightfinger"/>
    <origin rpy="0 0 0" xyz="0 0 0.0584"/>
    <axis xyz="0 -1 0"/>
    <limit effort="20" lower="0.0" upper="0.04" velocity="0.2"/>
  </joint>
</robot>
