<?xml version="1.0"?>
<!--
  KUKA LBR iiwa 14 R820 for the slave station, written by hand from KUKA's published data (DESIGN.md §9).
  Simplified geometry: every link is a plain cylinder (visual and collision), no meshes, no xacro, so that
  PyBullet and a plain URDF reader (Rerun) load the same file.

  Where the numbers come from
  - Kinematics (all DH a = 0): d1 = 0.360 m (base -> A2), d3 = 0.420 m (A2 -> A4), d5 = 0.400 m (A4 -> A6),
    d7 = 0.126 m (A6 -> flange), from the LBR iiwa 14 R820 data sheet / spec. In the zero (straight-up) pose
    the joint origins lie on the base z axis at A1 0.1575, A2 0.360, A3 0.5645 (+0.2045), A4 0.780,
    A5 0.9645 (+0.1845), A6 1.180, A7 1.261 (+0.081), flange 1.306. The intermediate splits (0.1575, 0.2045,
    0.1845, 0.081) are where the housings put the A1/A3/A5/A7 axes, as in the common iiwa14 descriptions.
    Axes A1..A7: z, y, z, -y, z, y, z (the usual iiwa14 convention); every link frame is parallel to the
    base frame in the zero pose.
  - Joint position limits A1..A7: +-170, +-120, +-170, +-120, +-170, +-120, +-175 deg (KUKA spec), in rad.
  - Joint speed limits A1..A7: 85, 85, 100, 75, 130, 135, 135 deg/s (KUKA spec for the R820), in rad/s.
  - Effort limits A1..A7: 320, 320, 176, 176, 110, 40, 40 N m (KUKA's maximum torques for the iiwa 14).
  - Link masses 1..7: 6.404, 7.890, 2.540, 4.820, 1.760, 2.500, 0.420 kg (KUKA's published link masses).
    The base mass (link 0) is nominal: the base is fixed. Inertias are those of solid cylinders of the
    drawn radius and length (m(3r^2+h^2)/12, m r^2/2) about the cylinder centre: approximations.
  - Joint damping 0.5 N m s/rad: a nominal value, not KUKA data.
  - Tool: a light pen, 0.10 m long, 5 mm radius, 0.05 kg (our choice), rigidly fixed to the flange by
    `tool_joint` (the joint carrying the simulated flange force/torque sensor). Its collision shape is a
    shaft plus a 5 mm ball whose lowest point is the pen's end, so contact is one point right below the tip;
    `tool_tip` is a massless frame at that end.
  Note: pybullet_data's kuka_iiwa/model.urdf (often taken for the iiwa 7 R800) is not this robot: it has
  lighter, R800-like masses (4, 4, 3, 2.7, 1.7, 1.8, 0.3 kg) and uniform 10 rad/s, 300 N m limits. Its joint
  offsets, though, sum to the same 0.360 / 0.420 / 0.400 as here (the R800 is usually quoted with
  d1 = 0.340, d3 = 0.400), and its intermediate splits are the ones used here.
  Not re-checked against a KUKA document here: the intermediate splits and the effort figures.
-->
<robot name="iiwa14_r820">
  <material name="orange"><color rgba="1.0 0.45 0.0 1.0"/></material>
  <material name="grey"><color rgba="0.55 0.55 0.58 1.0"/></material>
  <material name="black"><color rgba="0.1 0.1 0.1 1.0"/></material>
  <material name="red"><color rgba="0.85 0.1 0.1 1.0"/></material>

  <link name="iiwa_link_0">
    <inertial>
      <origin xyz="0 0 0.07875" rpy="0 0 0"/>
      <mass value="5"/>
      <inertia ixx="0.0254609" ixy="0" ixz="0" iyy="0.0254609" iyz="0" izz="0.03025"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.07875" rpy="0 0 0"/>
      <geometry><cylinder radius="0.11" length="0.1575"/></geometry>
      <material name="grey"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.07875" rpy="0 0 0"/>
      <geometry><cylinder radius="0.11" length="0.1575"/></geometry>
    </collision>
  </link>

  <joint name="iiwa_joint_1" type="revolute">
    <parent link="iiwa_link_0"/>
    <child link="iiwa_link_1"/>
    <origin xyz="0 0 0.1575" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.967060" upper="2.967060" effort="320" velocity="1.483530"/>
    <dynamics damping="0.5" friction="0.0"/>
  </joint>

  <link name="iiwa_link_1">
    <inertial>
      <origin xyz="0 0 0.10125" rpy="0 0 0"/>
      <mass value="6.404"/>
      <inertia ixx="0.0348518" ixy="0" ixz="0" iyy="0.0348518" iyz="0" izz="0.0259362"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.10125" rpy="0 0 0"/>
      <geometry><cylinder radius="0.09" length="0.2025"/></geometry>
      <material name="orange"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.10125" rpy="0 0 0"/>
      <geometry><cylinder radius="0.09" length="0.2025"/></geometry>
    </collision>
  </link>

  <joint name="iiwa_joint_2" type="revolute">
    <parent link="iiwa_link_1"/>
    <child link="iiwa_link_2"/>
    <origin xyz="0 0 0.2025" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.094395" upper="2.094395" effort="320" velocity="1.483530"/>
    <dynamics damping="0.5" friction="0.0"/>
  </joint>

  <link name="iiwa_link_2">
    <inertial>
      <origin xyz="0 0 0.10225" rpy="0 0 0"/>
      <mass value="7.89"/>
      <inertia ixx="0.0434741" ixy="0" ixz="0" iyy="0.0434741" iyz="0" izz="0.0319545"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.10225" rpy="0 0 0"/>
      <geometry><cylinder radius="0.09" length="0.2045"/></geometry>
      <material name="orange"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.10225" rpy="0 0 0"/>
      <geometry><cylinder radius="0.09" length="0.2045"/></geometry>
    </collision>
  </link>

  <joint name="iiwa_joint_3" type="revolute">
    <parent link="iiwa_link_2"/>
    <child link="iiwa_link_3"/>
    <origin xyz="0 0 0.2045" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.967060" upper="2.967060" effort="176" velocity="1.745329"/>
    <dynamics damping="0.5" friction="0.0"/>
  </joint>

  <link name="iiwa_link_3">
    <inertial>
      <origin xyz="0 0 0.10775" rpy="0 0 0"/>
      <mass value="2.54"/>
      <inertia ixx="0.0134017" ixy="0" ixz="0" iyy="0.0134017" iyz="0" izz="0.00714375"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.10775" rpy="0 0 0"/>
      <geometry><cylinder radius="0.075" length="0.2155"/></geometry>
      <material name="orange"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.10775" rpy="0 0 0"/>
      <geometry><cylinder radius="0.075" length="0.2155"/></geometry>
    </collision>
  </link>

  <joint name="iiwa_joint_4" type="revolute">
    <parent link="iiwa_link_3"/>
    <child link="iiwa_link_4"/>
    <origin xyz="0 0 0.2155" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <limit lower="-2.094395" upper="2.094395" effort="176" velocity="1.308997"/>
    <dynamics damping="0.5" friction="0.0"/>
  </joint>

  <link name="iiwa_link_4">
    <inertial>
      <origin xyz="0 0 0.09225" rpy="0 0 0"/>
      <mass value="4.82"/>
      <inertia ixx="0.020451" ixy="0" ixz="0" iyy="0.020451" iyz="0" izz="0.0135562"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.09225" rpy="0 0 0"/>
      <geometry><cylinder radius="0.075" length="0.1845"/></geometry>
      <material name="orange"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.09225" rpy="0 0 0"/>
      <geometry><cylinder radius="0.075" length="0.1845"/></geometry>
    </collision>
  </link>

  <joint name="iiwa_joint_5" type="revolute">
    <parent link="iiwa_link_4"/>
    <child link="iiwa_link_5"/>
    <origin xyz="0 0 0.1845" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.967060" upper="2.967060" effort="110" velocity="2.268928"/>
    <dynamics damping="0.5" friction="0.0"/>
  </joint>

  <link name="iiwa_link_5">
    <inertial>
      <origin xyz="0 0 0.10775" rpy="0 0 0"/>
      <mass value="1.76"/>
      <inertia ixx="0.00867024" ixy="0" ixz="0" iyy="0.00867024" iyz="0" izz="0.003718"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.10775" rpy="0 0 0"/>
      <geometry><cylinder radius="0.065" length="0.2155"/></geometry>
      <material name="orange"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.10775" rpy="0 0 0"/>
      <geometry><cylinder radius="0.065" length="0.2155"/></geometry>
    </collision>
  </link>

  <joint name="iiwa_joint_6" type="revolute">
    <parent link="iiwa_link_5"/>
    <child link="iiwa_link_6"/>
    <origin xyz="0 0 0.2155" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.094395" upper="2.094395" effort="40" velocity="2.356194"/>
    <dynamics damping="0.5" friction="0.0"/>
  </joint>

  <link name="iiwa_link_6">
    <inertial>
      <origin xyz="0 0 0.0405" rpy="0 0 0"/>
      <mass value="2.5"/>
      <inertia ixx="0.00361687" ixy="0" ixz="0" iyy="0.00361687" iyz="0" izz="0.0045"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.0405" rpy="0 0 0"/>
      <geometry><cylinder radius="0.06" length="0.081"/></geometry>
      <material name="orange"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.0405" rpy="0 0 0"/>
      <geometry><cylinder radius="0.06" length="0.081"/></geometry>
    </collision>
  </link>

  <joint name="iiwa_joint_7" type="revolute">
    <parent link="iiwa_link_6"/>
    <child link="iiwa_link_7"/>
    <origin xyz="0 0 0.081" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.054326" upper="3.054326" effort="40" velocity="2.356194"/>
    <dynamics damping="0.5" friction="0.0"/>
  </joint>

  <link name="iiwa_link_7">
    <inertial>
      <origin xyz="0 0 0.0225" rpy="0 0 0"/>
      <mass value="0.42"/>
      <inertia ixx="0.0002835" ixy="0" ixz="0" iyy="0.0002835" iyz="0" izz="0.00042525"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.0225" rpy="0 0 0"/>
      <geometry><cylinder radius="0.045" length="0.045"/></geometry>
      <material name="grey"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.0225" rpy="0 0 0"/>
      <geometry><cylinder radius="0.045" length="0.045"/></geometry>
    </collision>
  </link>

  <joint name="tool_joint" type="fixed">
    <parent link="iiwa_link_7"/>
    <child link="tool"/>
    <origin xyz="0 0 0.045" rpy="0 0 0"/>
  </joint>

  <link name="tool">
    <inertial>
      <origin xyz="0 0 0.05" rpy="0 0 0"/>
      <mass value="0.05"/>
      <inertia ixx="4.19792e-05" ixy="0" ixz="0" iyy="4.19792e-05" iyz="0" izz="6.25e-07"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.05" rpy="0 0 0"/>
      <geometry><cylinder radius="0.005" length="0.1"/></geometry>
      <material name="black"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.0475" rpy="0 0 0"/>
      <geometry><cylinder radius="0.005" length="0.095"/></geometry>
    </collision>
    <collision>
      <origin xyz="0 0 0.095" rpy="0 0 0"/>
      <geometry><sphere radius="0.005"/></geometry>
    </collision>
  </link>

  <joint name="tool_tip_joint" type="fixed">
    <parent link="tool"/>
    <child link="tool_tip"/>
    <origin xyz="0 0 0.1" rpy="0 0 0"/>
  </joint>

  <link name="tool_tip">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0"/>
      <inertia ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"/>
    </inertial>
  </link>
</robot>
