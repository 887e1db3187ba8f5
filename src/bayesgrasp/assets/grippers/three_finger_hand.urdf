<?xml version="1.0"?>
<!-- A three-finger underactuated hand in the spirit of the Robotiq 3-finger
     gripper, built from boxes for bayesgrasp (geometry constants mirrored in
     bayesgrasp/sim/gripper.py and checked by tests/sim/test_gripper.py).
     Root link "palm" = flange frame; palm face (grasp / TCP frame) at z = 0.05.
     Thumb (finger A) at y = -0.05; fingers B (x = +0.035) and C (x = -0.035)
     at y = +0.05.  Joint order: spread_b, proximal_b, distal_b, spread_c,
     proximal_c, distal_c, proximal_a, distal_a.  Positive proximal / distal
     angles close a finger towards the palm axis; positive spread turns B and
     C outwards (away from x = 0). -->
<robot name="bayesgrasp_three_finger_hand">
  <link name="palm">
    <contact>
      <lateral_friction value="1.0"/>
      <spinning_friction value="0.01"/>
    </contact>
    <inertial>
      <!-- At the link origin, so the base's inertial frame is the flange frame. -->
      <origin rpy="0 0 0" xyz="0 0 0"/>
      <mass value="0.6"/>
      <inertia ixx="8.450e-04" ixy="0" ixz="0" iyy="8.450e-04" iyz="0" izz="1.440e-03"/>
    </inertial>
    <visual>
      <origin rpy="0 0 0" xyz="0 0 0.025"/>
      <geometry><box size="0.12 0.12 0.05"/></geometry>
      <material name="palm_mat"><color rgba="0.3 0.3 0.3 1"/></material>
    </visual>
    <collision>
      <origin rpy="0 0 0" xyz="0 0 0.025"/>
      <geometry><box size="0.12 0.12 0.05"/></geometry>
    </collision>
  </link>
  <link name="finger_b_base">
    <inertial>
      <origin rpy="0 0 0" xyz="0 0 -0.002"/>
      <mass value="0.01"/>
      <inertia ixx="3.467e-07" ixy="0" ixz="0" iyy="3.467e-07" iyz="0" izz="6.667e-07"/>
    </inertial>
    <visual>
      <origin rpy="0 0 0" xyz="0 0 -0.002"/>
      <geometry><box size="0.02 0.02 0.004"/></geometry>
      <material name="finger_b_base_mat"><color rgba="0.2 0.2 0.2 1"/></material>
    </visual>
  </link>
  <joint name="spread_b" type="revolute">
    <parent link="palm"/>
    <child link="finger_b_base"/>
    <origin rpy="0 0 0" xyz="0.035 0.05 0.05"/>
    <axis xyz="0 0 1"/>
    <limit effort="20" lower="-0.6" upper="0.6" velocity="5.0"/>
  </joint>
  <link name="finger_b_proximal">
    <contact>
      <lateral_friction value="1.0"/>
      <spinning_friction value="0.01"/>
    </contact>
    <inertial>
      <origin rpy="0 0 0" xyz="0 0 0.025"/>
      <mass value="0.04"/>
      <inertia ixx="9.187e-06" ixy="0" ixz="0" iyy="9.947e-06" iyz="0" izz="2.467e-06"/>
    </inertial>
    <visual>
      <origin rpy="0 0 0" xyz="0 0 0.025"/>
      <geometry><box size="0.022 0.016 0.05"/></geometry>
      <material name="finger_b_proximal_mat"><color rgba="0.15 0.45 0.8 1"/></material>
    </visual>
    <collision>
      <origin rpy="0 0 0" xyz="0 0 0.025"/>
      <geometry><box size="0.022 0.016 0.05"/></geometry>
    </collision>
  </link>
  <joint name="proximal_b" type="revolute">
    <parent link="finger_b_base"/>
    <child link="finger_b_proximal"/>
    <origin rpy="0 0 0" xyz="0 0 0"/>
    <axis xyz="1 0 0"/>
    <limit effort="10" lower="0" upper="1" velocity="5.0"/>
  </joint>
  <link name="finger_b_distal">
    <contact>
      <lateral_friction value="1.0"/>
      <spinning_friction value="0.01"/>
    </contact>
    <inertial>
      <origin rpy="0 0 0" xyz="0 0 0.02"/>
      <mass value="0.03"/>
      <inertia ixx="4.640e-06" ixy="0" ixz="0" iyy="5.210e-06" iyz="0" izz="1.850e-06"/>
    </inertial>
    <visual>
      <origin rpy="0 0 0" xyz="0 0 0.02"/>
      <geometry><box size="0.022 0.016 0.04"/></geometry>
      <material name="finger_b_distal_mat"><color rgba="0.3 0.65 0.95 1"/></material>
    </visual>
    <collision>
      <origin rpy="0 0 0" xyz="0 0 0.02"/>
      <geometry><box size="0.022 0.016 0.04"/></geometry>
    </collision>
  </link>
  <joint name="distal_b" type="revolute">
    <parent link="finger_b_proximal"/>
    <child link="finger_b_distal"/>
    <origin rpy="0 0 0" xyz="0 0 0.05"/>
    <axis xyz="1 0 0"/>
    <limit effort="10" lower="0" upper="1" velocity="5.0"/>
  </joint>
  <link name="finger_c_base">
    <inertial>
      <origin rpy="0 0 0" xyz="0 0 -0.002"/>
      <mass value="0.01"/>
      <inertia ixx="3.467e-07" ixy="0" ixz="0" iyy="3.467e-07" iyz="0" izz="6.667e-07"/>
    </inertial>
    <visual>
      <origin rpy="0 0 0" xyz="0 0 -0.002"/>
      <geometry><box size="0.02 0.02 0.004"/></geometry>
      <material name="finger_c_base_mat"><color rgba="0.2 0.2 0.2 1"/></material>
    </visual>
  </link>
  <joint name="spread_c" type="revolute">
    <parent link="palm"/>
    <child link="finger_c_base"/>
    <origin rpy="0 0 0" xyz="-0.035 0.05 0.05"/>
    <axis xyz="0 0 -1"/>
    <limit effort="20" lower="-0.6" upper="0.6" velocity="5.0"/>
  </joint>
  <link name="finger_c_proximal">
    <contact>
      <lateral_friction value="1.0"/>
      <spinning_friction value="0.01"/>
    </contact>
    <inertial>
      <origin rpy="0 0 0" xyz="0 0 0.025"/>
      <mass value="0.04"/>
      <inertia ixx="9.187e-06" ixy="0" ixz="0" iyy="9.947e-06" iyz="0" izz="2.467e-06"/>
    </inertial>
    <visual>
      <origin rpy="0 0 0" xyz="0 0 0.025"/>
      <geometry><box size="0.022 0.016 0.05"/></geometry>
      <material name="finger_c_proximal_mat"><color rgba="0.15 0.45 0.8 1"/></material>
    </visual>
    <collision>
      <origin rpy="0 0 0" xyz="0 0 0.025"/>
      <geometry><box size="0.022 0.016 0.05"/></geometry>
    </collision>
  </link>
  <joint name="proximal_c" type="revolute">
    <parent link="finger_c_base"/>
    <child link="finger_c_proximal"/>
    <origin rpy="0 0 0" xyz="0 0 0"/>
    <axis xyz="1 0 0"/>
    <limit effort="10" lower="0" upper="1" velocity="5.0"/>
  </joint>
  <link name="finger_c_distal">
    <contact>
      <lateral_friction value="1.0"/>
      <spinning_friction value="0.01"/>
    </contact>
    <inertial>
      <origin rpy="0 0 0" xyz="0 0 0.02"/>
      <mass value="0.03"/>
      <inertia ixx="4.640e-06" ixy="0" ixz="0" iyy="5.210e-06" iyz="0" izz="1.850e-06"/>
    </inertial>
    <visual>
      <origin rpy="0 0 0" xyz="0 0 0.02"/>
      <geometry><box size="0.022 0.016 0.04"/></geometry>
      <material name="finger_c_distal_mat"><color rgba="0.3 0.65 0.95 1"/></material>
    </visual>
    <collision>
      <origin rpy="0 0 0" xyz="0 0 0.02"/>
      <geometry><box size="0.022 0.016 0.04"/></geometry>
    </collision>
  </link>
  <joint name="distal_c" type="revolute">
    <parent link="finger_c_proximal"/>
    <child link="finger_c_distal"/>
    <origin rpy="0 0 0" xyz="0 0 0.05"/>
    <axis xyz="1 0 0"/>
    <limit effort="10" lower="0" upper="1" velocity="5.0"/>
  </joint>
  <link name="finger_a_proximal">
    <contact>
      <lateral_friction value="1.0"/>
      <spinning_friction value="0.01"/>
    </contact>
    <inertial>
      <origin rpy="0 0 0" xyz="0 0 0.025"/>
      <mass value="0.04"/>
      <inertia ixx="9.187e-06" ixy="0" ixz="0" iyy="9.947e-06" iyz="0" izz="2.467e-06"/>
    </inertial>
    <visual>
      <origin rpy="0 0 0" xyz="0 0 0.025"/>
      <geometry><box size="0.022 0.016 0.05"/></geometry>
      <material name="finger_a_proximal_mat"><color rgba="0.8 0.45 0.15 1"/></material>
    </visual>
    <collision>
      <origin rpy="0 0 0" xyz="0 0 0.025"/>
      <geometry><box size="0.022 0.016 0.05"/></geometry>
    </collision>
  </link>
  <joint name="proximal_a" type="revolute">
    <parent link="palm"/>
    <child link="finger_a_proximal"/>
    <origin rpy="0 0 0" xyz="0 -0.05 0.05"/>
    <axis xyz="-1 0 0"/>
    <limit effort="10" lower="0" upper="1" velocity="5.0"/>
  </joint>
  <link name="finger_a_distal">
    <contact>
      <lateral_friction value="1.0"/>
      <spinning_friction value="0.01"/>
    </contact>
    <inertial>
      <origin rpy="0 0 0" xyz="0 0 0.02"/>
      <mass value="0.03"/>
      <inertia ixx="4.640e-06" ixy="0" ixz="0" iyy="5.210e-06" iyz="0" izz="1.850e-06"/>
    </inertial>
    <visual>
      <origin rpy="0 0 0" xyz="0 0 0.02"/>
      <geometry><box size="0.022 0.016 0.04"/></geometry>
      <material name="finger_a_distal_mat"><color rgba="0.95 0.65 0.3 1"/></material>
    </visual>
    <collision>
      <origin rpy="0 0 0" xyz="0 0 0.02"/>
      <geometry><box size="0.022 0.016 0.04"/></geometry>
    </collision>
  </link>
  <joint name="distal_a" type="revolute">
    <parent link="finger_a_proximal"/>
    <child link="finger_a_distal"/>
    <origin rpy="0 0 0" xyz="0 0 0.05"/>
    <axis xyz="-1 0 0"/>
    <limit effort="10" lower="0" upper="1" velocity="5.0"/>
  </joint>
</robot>
