<?xml version="1.0"?>
<!--
  uvs arm model: a 7-DOF arm with KUKA LBR iiwa 7 R800 kinematics (KUKA's published
  dimensions: base to shoulder d_bs = 0.340 m, shoulder to elbow d_se = 0.400 m,
  elbow to wrist d_ew = 0.400 m, wrist to flange d_wf = 0.126 m), reach about 0.8 m
  (shoulder to wrist centre), an S-R-S layout: three intersecting axes at the
  shoulder (joints 1, 2, 3), one at the elbow (4), three at the wrist (5, 6, 7).

  Every link frame has the world's orientation at q = 0 (the arm stands straight up)
  and its origin on the joint that moves it, at the joint heights of the real arm
  (joint 1 at 0.1575 m above the base plate, joint 3 at 0.5245 m, joint 5 at 0.924 m,
  joint 7 at 1.221 m: joints 1, 3, 5, 7 turn about the link's long axis, so where they
  sit along it changes no kinematics). Axes alternate z / y / z / -y / z / y / z, as
  on the real arm; this equals the classic DH table
      d = [0.34, 0, 0.4, 0, 0.4, 0, 0.126], a = 0,
      alpha = [-pi/2, pi/2, pi/2, -pi/2, -pi/2, pi/2, 0]
  (tests/test_arm_models.py checks it against that product, not against this file).

  Joint limits and speeds are KUKA's datasheet values: +-170, +-120, +-170, +-120,
  +-170, +-120, +-175 deg; 98, 98, 100, 130, 140, 180, 180 deg/s. Efforts are the
  datasheet's max torques (176, 176, 110, 110, 110, 40, 40 N m).

  Geometry is primitive (cylinders) and neutral grey so that the feature detector
  never mistakes the arm for a target mark. Masses split the datasheet's 23.9 kg over
  the links like the manufacturer's model does; inertias are those of solid
  cylinders of the link size, about centres of mass off the axis where the real
  links carry their motors.

  iiwa_link_ee is the media flange (z out of the flange). The tool frame is the link
  `tcp` at 0.10 m along the flange z axis: the task frame of IBUVS-R. The camera
  mount is added by the diagram from the scenario's hand-eye transform.

  No drake:controller_gains: the diagram drives the arm with an
  InverseDynamicsController on the joint torques.
-->
<robot name="iiwa7">
  <material name="arm_grey"><color rgba="0.62 0.62 0.63 1"/></material>
  <material name="joint_grey"><color rgba="0.40 0.40 0.41 1"/></material>
  <material name="flange_dark"><color rgba="0.22 0.22 0.22 1"/></material>

  <link name="iiwa_link_0">
    <inertial>
      <origin xyz="-0.013 0 0.07"/>
      <mass value="4.9"/>
      <inertia ixx="0.02005" ixy="0" ixz="0" iyy="0.02005" iyz="0" izz="0.01984"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.07875"/>
      <geometry><cylinder radius="0.09" length="0.1575"/></geometry>
      <material name="joint_grey"/>
    </visual>
  </link>

  <link name="iiwa_link_1">
    <inertial>
      <origin xyz="0 -0.03 0.12"/>
      <mass value="3.4"/>
      <inertia ixx="0.0155" ixy="0" ixz="0" iyy="0.0155" iyz="0" izz="0.00833"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.08"/>
      <geometry><cylinder radius="0.07" length="0.16"/></geometry>
      <material name="arm_grey"/>
    </visual>
  </link>

  <link name="iiwa_link_2">
    <inertial>
      <origin xyz="0 0.03 0.067"/>
      <mass value="3.4"/>
      <inertia ixx="0.0155" ixy="0" ixz="0" iyy="0.0155" iyz="0" izz="0.00833"/>
    </inertial>
    <!-- The shoulder knuckle about joint 2's axis (y). -->
    <visual>
      <origin xyz="0 0 0" rpy="1.5707963267948966 0 0"/>
      <geometry><cylinder radius="0.07" length="0.15"/></geometry>
      <material name="joint_grey"/>
    </visual>
    <visual>
      <origin xyz="0 0 0.1"/>
      <geometry><cylinder radius="0.065" length="0.17"/></geometry>
      <material name="arm_grey"/>
    </visual>
  </link>

  <link name="iiwa_link_3">
    <inertial>
      <origin xyz="0 0.03 0.13"/>
      <mass value="3.9"/>
      <inertia ixx="0.02131" ixy="0" ixz="0" iyy="0.02131" iyz="0" izz="0.00824"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.1"/>
      <geometry><cylinder radius="0.065" length="0.2"/></geometry>
      <material name="arm_grey"/>
    </visual>
  </link>

  <link name="iiwa_link_4">
    <inertial>
      <origin xyz="0 -0.034 0.067"/>
      <mass value="3.4"/>
      <inertia ixx="0.01492" ixy="0" ixz="0" iyy="0.01492" iyz="0" izz="0.00718"/>
    </inertial>
    <!-- The elbow knuckle about joint 4's axis (y). -->
    <visual>
      <origin xyz="0 0 0" rpy="1.5707963267948966 0 0"/>
      <geometry><cylinder radius="0.065" length="0.14"/></geometry>
      <material name="joint_grey"/>
    </visual>
    <visual>
      <origin xyz="0 0 0.1"/>
      <geometry><cylinder radius="0.06" length="0.17"/></geometry>
      <material name="arm_grey"/>
    </visual>
  </link>

  <link name="iiwa_link_5">
    <inertial>
      <origin xyz="0 -0.021 0.076"/>
      <mass value="2.1"/>
      <inertia ixx="0.00889" ixy="0" ixz="0" iyy="0.00889" iyz="0" izz="0.00378"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.1"/>
      <geometry><cylinder radius="0.06" length="0.2"/></geometry>
      <material name="arm_grey"/>
    </visual>
  </link>

  <link name="iiwa_link_6">
    <inertial>
      <origin xyz="0 0.0005 0.0026"/>
      <mass value="2.3"/>
      <inertia ixx="0.0045" ixy="0" ixz="0" iyy="0.0045" iyz="0" izz="0.00348"/>
    </inertial>
    <!-- The wrist knuckle about joint 6's axis (y). -->
    <visual>
      <origin xyz="0 0 0" rpy="1.5707963267948966 0 0"/>
      <geometry><cylinder radius="0.055" length="0.12"/></geometry>
      <material name="joint_grey"/>
    </visual>
    <visual>
      <origin xyz="0 0 0.05"/>
      <geometry><cylinder radius="0.05" length="0.06"/></geometry>
      <material name="arm_grey"/>
    </visual>
  </link>

  <link name="iiwa_link_7">
    <inertial>
      <origin xyz="0 0 0.0225"/>
      <mass value="0.4"/>
      <inertia ixx="0.00027" ixy="0" ixz="0" iyy="0.00027" iyz="0" izz="0.0004"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.0225"/>
      <geometry><cylinder radius="0.045" length="0.045"/></geometry>
      <material name="flange_dark"/>
    </visual>
  </link>

  <!-- The media flange: its z axis points out of the flange face. -->
  <link name="iiwa_link_ee">
    <inertial>
      <origin xyz="0 0 -0.005"/>
      <mass value="0.1"/>
      <inertia ixx="0.00005" ixy="0" ixz="0" iyy="0.00005" iyz="0" izz="0.0001"/>
    </inertial>
  </link>

  <link name="tcp">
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

  <joint name="iiwa_joint_1" type="revolute">
    <parent link="iiwa_link_0"/><child link="iiwa_link_1"/>
    <origin xyz="0 0 0.1575" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.9670597283903604" upper="2.9670597283903604" effort="176" velocity="1.710422666954443"/>
    <dynamics damping="0.5"/>
  </joint>
  <joint name="iiwa_joint_2" type="revolute">
    <parent link="iiwa_link_1"/><child link="iiwa_link_2"/>
    <origin xyz="0 0 0.1825" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.0943951023931953" upper="2.0943951023931953" effort="176" velocity="1.710422666954443"/>
    <dynamics damping="0.5"/>
  </joint>
  <joint name="iiwa_joint_3" type="revolute">
    <parent link="iiwa_link_2"/><child link="iiwa_link_3"/>
    <origin xyz="0 0 0.1845" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.9670597283903604" upper="2.9670597283903604" effort="110" velocity="1.7453292519943295"/>
    <dynamics damping="0.5"/>
  </joint>
  <joint name="iiwa_joint_4" type="revolute">
    <parent link="iiwa_link_3"/><child link="iiwa_link_4"/>
    <origin xyz="0 0 0.2155" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <limit lower="-2.0943951023931953" upper="2.0943951023931953" effort="110" velocity="2.2689280275926285"/>
    <dynamics damping="0.5"/>
  </joint>
  <joint name="iiwa_joint_5" type="revolute">
    <parent link="iiwa_link_4"/><child link="iiwa_link_5"/>
    <origin xyz="0 0 0.184" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.9670597283903604" upper="2.9670597283903604" effort="110" velocity="2.443460952792061"/>
    <dynamics damping="0.2"/>
  </joint>
  <joint name="iiwa_joint_6" type="revolute">
    <parent link="iiwa_link_5"/><child link="iiwa_link_6"/>
    <origin xyz="0 0 0.216" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.0943951023931953" upper="2.0943951023931953" effort="40" velocity="3.141592653589793"/>
    <dynamics damping="0.2"/>
  </joint>
  <joint name="iiwa_joint_7" type="revolute">
    <parent link="iiwa_link_6"/><child link="iiwa_link_7"/>
    <origin xyz="0 0 0.081" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.0543261909900767" upper="3.0543261909900767" effort="40" velocity="3.141592653589793"/>
    <dynamics damping="0.2"/>
  </joint>
  <joint name="iiwa_joint_ee" type="fixed">
    <parent link="iiwa_link_7"/><child link="iiwa_link_ee"/>
    <origin xyz="0 0 0.045" rpy="0 0 0"/>
  </joint>
  <joint name="tcp_joint" type="fixed">
    <parent link="iiwa_link_ee"/><child link="tcp"/>
    <origin xyz="0 0 0.10" rpy="0 0 0"/>
  </joint>
  <transmission name="iiwa_joint_1_trans">
    <type>transmission_interface/SimpleTransmission</type>
    <joint name="iiwa_joint_1"><hardwareInterface>EffortJointInterface</hardwareInterface></joint>
    <actuator name="iiwa_joint_1_motor"><mechanicalReduction>1</mechanicalReduction></actuator>
  </transmission>
  <transmission name="iiwa_joint_2_trans">
    <type>transmission_interface/SimpleTransmission</type>
    <joint name="iiwa_joint_2"><hardwareInterface>EffortJointInterface</hardwareInterface></joint>
    <actuator name="iiwa_joint_2_motor"><mechanicalReduction>1</mechanicalReduction></actuator>
  </transmission>
  <transmission name="iiwa_joint_3_trans">
    <type>transmission_interface/SimpleTransmission</type>
    <joint name="iiwa_joint_3"><hardwareInterface>EffortJointInterface</hardwareInterface></joint>
    <actuator name="iiwa_joint_3_motor"><mechanicalReduction>1</mechanicalReduction></actuator>
  </transmission>
  <transmission name="iiwa_joint_4_trans">
    <type>transmission_interface/SimpleTransmission</type>
    <joint name="iiwa_joint_4"><hardwareInterface>EffortJointInterface</hardwareInterface></joint>
    <actuator name="iiwa_joint_4_motor"><mechanicalReduction>1</mechanicalReduction></actuator>
  </transmission>
  <transmission name="iiwa_joint_5_trans">
    <type>transmission_interface/SimpleTransmission</type>
    <joint name="iiwa_joint_5"><hardwareInterface>EffortJointInterface</hardwareInterface></joint>
    <actuator name="iiwa_joint_5_motor"><mechanicalReduction>1</mechanicalReduction></actuator>
  </transmission>
  <transmission name="iiwa_joint_6_trans">
    <type>transmission_interface/SimpleTransmission</type>
    <joint name="iiwa_joint_6"><hardwareInterface>EffortJointInterface</hardwareInterface></joint>
    <actuator name="iiwa_joint_6_motor"><mechanicalReduction>1</mechanicalReduction></actuator>
  </transmission>
  <transmission name="iiwa_joint_7_trans">
    <type>transmission_interface/SimpleTransmission</type>
    <joint name="iiwa_joint_7"><hardwareInterface>EffortJointInterface</hardwareInterface></joint>
    <actuator name="iiwa_joint_7_motor"><mechanicalReduction>1</mechanicalReduction></actuator>
  </transmission>
</robot>
