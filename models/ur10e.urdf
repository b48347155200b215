<?xml version="1.0"?>
<!--
  uvs arm model: a 6-DOF arm with UR10e kinematics (Universal Robots' published DH
  parameters: d1 = 0.1807, a2 = -0.6127, a3 = -0.57155, d4 = 0.17415, d5 = 0.11985,
  d6 = 0.11655 m; alpha = [pi/2, 0, 0, pi/2, -pi/2, 0]), reach about 1.3 m.

  Geometry is primitive (cylinders) and neutral grey so that the feature detector
  never mistakes the arm for a target mark. Masses follow the UR10e datasheet split
  over links; inertias are those of solid cylinders of the link size.

  Joint i's origin is Tx(a_{i-1}) Rx(alpha_{i-1}) Tz(d_i) (standard DH regrouped), so the
  frame of link i is DH frame i and wrist_3_link is the flange (z out of the flange).
  The tool frame F is the link `tool` at 0.10 m along the flange z axis: the task frame
  of IBUVS-R. The camera mount is added by the diagram from the scenario's hand-eye
  transform, because it is a per-scenario choice.

  No drake:controller_gains: the diagram drives the arm with an
  InverseDynamicsController (an arm with gains whose desired-state input is
  not connected silently ignores its actuation input).
-->
<robot name="ur10e">
  <material name="arm_grey"><color rgba="0.62 0.62 0.63 1"/></material>
  <material name="joint_grey"><color rgba="0.40 0.40 0.41 1"/></material>
  <material name="flange_dark"><color rgba="0.22 0.22 0.22 1"/></material>

  <link name="base_link">
    <inertial>
      <origin xyz="0 0 0.05"/>
      <mass value="4.0"/>
      <inertia ixx="0.0090" ixy="0" ixz="0" iyy="0.0090" iyz="0" izz="0.0113"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.05"/>
      <geometry><cylinder radius="0.09" length="0.10"/></geometry>
      <material name="joint_grey"/>
    </visual>
  </link>

  <link name="shoulder_link">
    <inertial>
      <mass value="7.369"/>
      <inertia ixx="0.0334" ixy="0" ixz="0" iyy="0.0334" iyz="0" izz="0.0207"/>
    </inertial>
    <visual>
      <origin xyz="0 0 -0.03"/>
      <geometry><cylinder radius="0.075" length="0.12"/></geometry>
      <material name="joint_grey"/>
    </visual>
    <visual>
      <origin xyz="0 -0.02 0" rpy="1.5707963267948966 0 0"/>
      <geometry><cylinder radius="0.075" length="0.17"/></geometry>
      <material name="joint_grey"/>
    </visual>
  </link>

  <link name="upper_arm_link">
    <inertial>
      <origin xyz="-0.30635 0 0.17"/>
      <mass value="13.051"/>
      <inertia ixx="0.0235" ixy="0" ixz="0" iyy="0.4200" iyz="0" izz="0.4200"/>
    </inertial>
    <visual>
      <origin xyz="-0.30635 0 0.17" rpy="0 1.5707963267948966 0"/>
      <geometry><cylinder radius="0.06" length="0.6127"/></geometry>
      <material name="arm_grey"/>
    </visual>
    <visual>
      <origin xyz="0 0 0.09"/>
      <geometry><cylinder radius="0.075" length="0.18"/></geometry>
      <material name="joint_grey"/>
    </visual>
    <visual>
      <origin xyz="-0.6127 0 0.10"/>
      <geometry><cylinder radius="0.065" length="0.16"/></geometry>
      <material name="joint_grey"/>
    </visual>
  </link>

  <link name="forearm_link">
    <inertial>
      <origin xyz="-0.285775 0 0.04"/>
      <mass value="3.989"/>
      <inertia ixx="0.0050" ixy="0" ixz="0" iyy="0.1110" iyz="0" izz="0.1110"/>
    </inertial>
    <visual>
      <origin xyz="-0.285775 0 0.04" rpy="0 1.5707963267948966 0"/>
      <geometry><cylinder radius="0.045" length="0.57155"/></geometry>
      <material name="arm_grey"/>
    </visual>
    <visual>
      <origin xyz="-0.57155 0 0.11"/>
      <geometry><cylinder radius="0.05" length="0.14"/></geometry>
      <material name="joint_grey"/>
    </visual>
  </link>

  <link name="wrist_1_link">
    <inertial>
      <mass value="2.1"/>
      <inertia ixx="0.0040" ixy="0" ixz="0" iyy="0.0040" iyz="0" izz="0.0026"/>
    </inertial>
    <visual>
      <origin xyz="0 -0.06 0" rpy="1.5707963267948966 0 0"/>
      <geometry><cylinder radius="0.045" length="0.12"/></geometry>
      <material name="joint_grey"/>
    </visual>
  </link>

  <link name="wrist_2_link">
    <inertial>
      <mass value="1.98"/>
      <inertia ixx="0.0038" ixy="0" ixz="0" iyy="0.0038" iyz="0" izz="0.0020"/>
    </inertial>
    <visual>
      <origin xyz="0 0.055 0" rpy="1.5707963267948966 0 0"/>
      <geometry><cylinder radius="0.045" length="0.11"/></geometry>
      <material name="joint_grey"/>
    </visual>
  </link>

  <link name="wrist_3_link">
    <inertial>
      <origin xyz="0 0 -0.02"/>
      <mass value="0.615"/>
      <inertia ixx="0.0004" ixy="0" ixz="0" iyy="0.0004" iyz="0" izz="0.0006"/>
    </inertial>
    <visual>
      <origin xyz="0 0 -0.02"/>
      <geometry><cylinder radius="0.045" length="0.04"/></geometry>
      <material name="flange_dark"/>
    </visual>
  </link>

  <link name="tool">
    <inertial>
      <origin xyz="0 0 -0.075"/>
      <mass value="0.3"/>
      <inertia ixx="0.0001" ixy="0" ixz="0" iyy="0.0001" iyz="0" izz="0.0001"/>
    </inertial>
    <!-- A short stub only: a longer tool would stand in the camera's view. -->
    <visual>
      <origin xyz="0 0 -0.08"/>
      <geometry><cylinder radius="0.025" length="0.04"/></geometry>
      <material name="flange_dark"/>
    </visual>
  </link>

  <joint name="shoulder_pan_joint" type="revolute">
    <parent link="base_link"/><child link="shoulder_link"/>
    <origin xyz="0 0 0.1807" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.283185307179586" upper="6.283185307179586" effort="330" velocity="2.0944"/>
    <dynamics damping="0.5"/>
  </joint>
  <joint name="shoulder_lift_joint" type="revolute">
    <parent link="shoulder_link"/><child link="upper_arm_link"/>
    <origin xyz="0 0 0" rpy="1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.283185307179586" upper="6.283185307179586" effort="330" velocity="2.0944"/>
    <dynamics damping="0.5"/>
  </joint>
  <joint name="elbow_joint" type="revolute">
    <parent link="upper_arm_link"/><child link="forearm_link"/>
    <origin xyz="-0.6127 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.141592653589793" upper="3.141592653589793" effort="150" velocity="3.1416"/>
    <dynamics damping="0.5"/>
  </joint>
  <joint name="wrist_1_joint" type="revolute">
    <parent link="forearm_link"/><child link="wrist_1_link"/>
    <origin xyz="-0.57155 0 0.17415" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.283185307179586" upper="6.283185307179586" effort="56" velocity="3.1416"/>
    <dynamics damping="0.2"/>
  </joint>
  <joint name="wrist_2_joint" type="revolute">
    <parent link="wrist_1_link"/><child link="wrist_2_link"/>
    <origin xyz="0 -0.11985 0" rpy="1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.283185307179586" upper="6.283185307179586" effort="56" velocity="3.1416"/>
    <dynamics damping="0.2"/>
  </joint>
  <joint name="wrist_3_joint" type="revolute">
    <parent link="wrist_2_link"/><child link="wrist_3_link"/>
    <origin xyz="0 0.11655 0" rpy="-1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.283185307179586" upper="6.283185307179586" effort="56" velocity="3.1416"/>
    <dynamics damping="0.2"/>
  </joint>
  <joint name="tool_joint" type="fixed">
    <parent link="wrist_3_link"/><child link="tool"/>
    <origin xyz="0 0 0.10" rpy="0 0 0"/>
  </joint>
  <transmission name="shoulder_pan_joint_trans">
    <type>transmission_interface/SimpleTransmission</type>
    <joint name="shoulder_pan_joint"><hardwareInterface>EffortJointInterface</hardwareInterface></joint>
    <actuator name="shoulder_pan_joint_motor"><mechanicalReduction>1</mechanicalReduction></actuator>
  </transmission>
  <transmission name="shoulder_lift_joint_trans">
    <type>transmission_interface/SimpleTransmission</type>
    <joint name="shoulder_lift_joint"><hardwareInterface>EffortJointInterface</hardwareInterface></joint>
    <actuator name="shoulder_lift_joint_motor"><mechanicalReduction>1</mechanicalReduction></actuator>
  </transmission>
  <transmission name="elbow_joint_trans">
    <type>transmission_interface/SimpleTransmission</type>
    <joint name="elbow_joint"><hardwareInterface>EffortJointInterface</hardwareInterface></joint>
    <actuator name="elbow_joint_motor"><mechanicalReduction>1</mechanicalReduction></actuator>
  </transmission>
  <transmission name="wrist_1_joint_trans">
    <type>transmission_interface/SimpleTransmission</type>
    <joint name="wrist_1_joint"><hardwareInterface>EffortJointInterface</hardwareInterface></joint>
    <actuator name="wrist_1_joint_motor"><mechanicalReduction>1</mechanicalReduction></actuator>
  </transmission>
  <transmission name="wrist_2_joint_trans">
    <type>transmission_interface/SimpleTransmission</type>
    <joint name="wrist_2_joint"><hardwareInterface>EffortJointInterface</hardwareInterface></joint>
    <actuator name="wrist_2_joint_motor"><mechanicalReduction>1</mechanicalReduction></actuator>
  </transmission>
  <transmission name="wrist_3_joint_trans">
    <type>transmission_interface/SimpleTransmission</type>
    <joint name="wrist_3_joint"><hardwareInterface>EffortJointInterface</hardwareInterface></joint>
    <actuator name="wrist_3_joint_motor"><mechanicalReduction>1</mechanicalReduction></actuator>
  </transmission>
</robot>
