<?xml version="1.0"?>
<!-- UR5 authored for bayesgrasp from Universal Robots' published DH parameters (UR5:
     d1 0.089159, a2 -0.425, a3 -0.39225, d4 0.10915, d5 0.09465, d6 0.0823 m,
     alpha = pi/2, 0, 0, pi/2, -pi/2, 0; link masses 3.7, 8.393, 2.275, 1.219, 1.219, 0.1879 kg).
     Joint i origin = the fixed part Tz(d) Tx(a) Rx(alpha) of DH row i-1; link i = joint i's child,
     its geometry the DH segment from (0,0,0) to (a_i, 0, d_i) (cylinders) plus a joint hub along z.
     The shoulder's collision cylinder starts 1 cm above the base plane (it turns on the base, never
     into the table). Limits +-2 pi, efforts 150/150/150/28/28/28 N m, speeds pi rad/s (the UR5 datasheet).
     "flange" = DH frame 6 (tool flange, z out of the flange). Primitive shapes only. -->
<robot name="ur5_dh">
  <material name="grey"><color rgba="0.7 0.7 0.72 1"/></material>
  <material name="blue"><color rgba="0.35 0.55 0.8 1"/></material>
  <link name="base_link">
    <inertial><origin xyz="0 0 0.03"/><mass value="4.0"/><inertia ixx="0.0061" iyy="0.0061" izz="0.0113" ixy="0" ixz="0" iyz="0"/></inertial>
    <visual><origin xyz="0 0 0.03"/><geometry><cylinder radius="0.075" length="0.06"/></geometry><material name="grey"/></visual>
    <collision><origin xyz="0 0 0.03"/><geometry><cylinder radius="0.075" length="0.06"/></geometry></collision>
  </link>
  <joint name="shoulder_pan_joint" type="revolute">
    <parent link="base_link"/><child link="shoulder_pan_link"/>
    <origin xyz="0 0 0" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-6.283185" upper="6.283185" effort="150" velocity="3.141593"/>
    <dynamics damping="0.0" friction="0.0"/>
  </joint>
  <link name="shoulder_pan_link">
    <inertial><origin xyz="0 0 0.0445795" rpy="0 0 0"/><mass value="3.7"/><inertia ixx="0.00777" iyy="0.00777" izz="0.00666" ixy="0" ixz="0" iyz="0"/></inertial>
    <visual><origin xyz="0 0 0.0445795" rpy="0 0 0"/><geometry><cylinder radius="0.06" length="0.089159"/></geometry><material name="blue"/></visual>
    <collision><origin xyz="0 0 0.0495795" rpy="0 0 0"/><geometry><cylinder radius="0.06" length="0.079159"/></geometry></collision>
  </link>
  <joint name="shoulder_lift_joint" type="revolute">
    <parent link="shoulder_pan_link"/><child link="shoulder_lift_link"/>
    <origin xyz="0 0 0.089159" rpy="1.5707963267949 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-6.283185" upper="6.283185" effort="150" velocity="3.141593"/>
    <dynamics damping="0.0" friction="0.0"/>
  </joint>
  <link name="shoulder_lift_link">
    <inertial><origin xyz="-0.2125 0 0" rpy="0 1.5707963267949 0"/><mass value="8.393"/><inertia ixx="0.13245" iyy="0.13245" izz="0.012237" ixy="0" ixz="0" iyz="0"/></inertial>
    <visual><origin xyz="0 0 0"/><geometry><cylinder radius="0.06" length="0.12"/></geometry><material name="grey"/></visual>
    <collision><origin xyz="0 0 0"/><geometry><cylinder radius="0.06" length="0.12"/></geometry></collision>
    <visual><origin xyz="-0.2125 0 0" rpy="0 1.5707963267949 0"/><geometry><cylinder radius="0.054" length="0.425"/></geometry><material name="grey"/></visual>
    <collision><origin xyz="-0.2125 0 0" rpy="0 1.5707963267949 0"/><geometry><cylinder radius="0.054" length="0.425"/></geometry></collision>
  </link>
  <joint name="elbow_joint" type="revolute">
    <parent link="shoulder_lift_link"/><child link="elbow_link"/>
    <origin xyz="-0.425 0 0" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-6.283185" upper="6.283185" effort="150" velocity="3.141593"/>
    <dynamics damping="0.0" friction="0.0"/>
  </joint>
  <link name="elbow_link">
    <inertial><origin xyz="-0.196125 0 0" rpy="0 1.5707963267949 0"/><mass value="2.275"/><inertia ixx="0.030321" iyy="0.030321" izz="0.0023034" ixy="0" ixz="0" iyz="0"/></inertial>
    <visual><origin xyz="0 0 0"/><geometry><cylinder radius="0.05" length="0.1"/></geometry><material name="blue"/></visual>
    <collision><origin xyz="0 0 0"/><geometry><cylinder radius="0.05" length="0.1"/></geometry></collision>
    <visual><origin xyz="-0.196125 0 0" rpy="0 1.5707963267949 0"/><geometry><cylinder radius="0.045" length="0.39225"/></geometry><material name="blue"/></visual>
    <collision><origin xyz="-0.196125 0 0" rpy="0 1.5707963267949 0"/><geometry><cylinder radius="0.045" length="0.39225"/></geometry></collision>
  </link>
  <joint name="wrist_1_joint" type="revolute">
    <parent link="elbow_link"/><child link="wrist_1_link"/>
    <origin xyz="-0.39225 0 0" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-6.283185" upper="6.283185" effort="28" velocity="3.141593"/>
    <dynamics damping="0.0" friction="0.0"/>
  </joint>
  <link name="wrist_1_link">
    <inertial><origin xyz="0 0 0.054575" rpy="0 0 0"/><mass value="1.219"/><inertia ixx="0.0018274" iyy="0.0018274" izz="0.0012342" ixy="0" ixz="0" iyz="0"/></inertial>
    <visual><origin xyz="0 0 0"/><geometry><cylinder radius="0.045" length="0.09"/></geometry><material name="grey"/></visual>
    <collision><origin xyz="0 0 0"/><geometry><cylinder radius="0.045" length="0.09"/></geometry></collision>
    <visual><origin xyz="0 0 0.054575" rpy="0 0 0"/><geometry><cylinder radius="0.045" length="0.10915"/></geometry><material name="grey"/></visual>
    <collision><origin xyz="0 0 0.054575" rpy="0 0 0"/><geometry><cylinder radius="0.045" length="0.10915"/></geometry></collision>
  </link>
  <joint name="wrist_2_joint" type="revolute">
    <parent link="wrist_1_link"/><child link="wrist_2_link"/>
    <origin xyz="0 0 0.10915" rpy="1.5707963267949 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-6.283185" upper="6.283185" effort="28" velocity="3.141593"/>
    <dynamics damping="0.0" friction="0.0"/>
  </joint>
  <link name="wrist_2_link">
    <inertial><origin xyz="0 0 0.047325" rpy="0 0 0"/><mass value="1.219"/><inertia ixx="0.0015272" iyy="0.0015272" izz="0.0012342" ixy="0" ixz="0" iyz="0"/></inertial>
    <visual><origin xyz="0 0 0"/><geometry><cylinder radius="0.045" length="0.09"/></geometry><material name="blue"/></visual>
    <collision><origin xyz="0 0 0"/><geometry><cylinder radius="0.045" length="0.09"/></geometry></collision>
    <visual><origin xyz="0 0 0.047325" rpy="0 0 0"/><geometry><cylinder radius="0.045" length="0.09465"/></geometry><material name="blue"/></visual>
    <collision><origin xyz="0 0 0.047325" rpy="0 0 0"/><geometry><cylinder radius="0.045" length="0.09465"/></geometry></collision>
  </link>
  <joint name="wrist_3_joint" type="revolute">
    <parent link="wrist_2_link"/><child link="wrist_3_link"/>
    <origin xyz="0 0 0.09465" rpy="-1.5707963267949 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-6.283185" upper="6.283185" effort="28" velocity="3.141593"/>
    <dynamics damping="0.0" friction="0.0"/>
  </joint>
  <link name="wrist_3_link">
    <inertial><origin xyz="0 0 0.04115" rpy="0 0 0"/><mass value="0.1879"/><inertia ixx="0.00020199" iyy="0.00020199" izz="0.00015032" ixy="0" ixz="0" iyz="0"/></inertial>
    <visual><origin xyz="0 0 0"/><geometry><cylinder radius="0.045" length="0.09"/></geometry><material name="grey"/></visual>
    <collision><origin xyz="0 0 0"/><geometry><cylinder radius="0.045" length="0.09"/></geometry></collision>
    <visual><origin xyz="0 0 0.04115" rpy="0 0 0"/><geometry><cylinder radius="0.04" length="0.0823"/></geometry><material name="grey"/></visual>
    <collision><origin xyz="0 0 0.04115" rpy="0 0 0"/><geometry><cylinder radius="0.04" length="0.0823"/></geometry></collision>
  </link>
  <joint name="flange_joint" type="fixed">
    <parent link="wrist_3_link"/><child link="flange"/>
    <origin xyz="0 0 0.0823" rpy="0 0 0"/>
  </joint>
  <link name="flange">
    <inertial><origin xyz="0 0 0"/><mass value="0.01"/><inertia ixx="1e-6" iyy="1e-6" izz="1e-6" ixy="0" ixz="0" iyz="0"/></inertial>
  </link>
</robot>
