<?xml version="1.0"?>
<!-- A bimanual tabletop robot authored for ModAR Workbench: a fixed torso and two 6-DoF arms
     (pan, lift, elbow, wrist roll, wrist pitch, tool roll) with 1-DoF parallel grippers
     (the second finger mimics the first): 14 actuated degrees of freedom. Units: m, kg, rad.
     Links ending in _tcp are massless tool frames (MuJoCo sites in the generated MJCF). -->
<robot name="modar_bimanual">
  <material name="torso_grey"><color rgba="0.35 0.37 0.40 1"/></material>
  <material name="arm_white"><color rgba="0.85 0.86 0.88 1"/></material>
  <material name="joint_dark"><color rgba="0.18 0.19 0.21 1"/></material>
  <material name="finger_orange"><color rgba="0.95 0.55 0.15 1"/></material>
  <link name="torso">
    <inertial>
      <origin xyz="-0.12 0 0.12" rpy="0 0 0"/>
      <mass value="12.0"/>
      <inertia ixx="0.3712" ixy="0" ixz="0" iyy="0.0772" iyz="0" izz="0.3332"/>
    </inertial>
    <visual>
      <origin xyz="-0.12 0 0.12" rpy="0 0 0"/>
      <geometry><box size="0.14 0.56 0.24"/></geometry>
      <material name="torso_grey"/>
    </visual>
    <collision>
      <origin xyz="-0.12 0 0.12" rpy="0 0 0"/>
      <geometry><box size="0.14 0.56 0.24"/></geometry>
    </collision>
  </link>
  <link name="left_shoulder">
    <inertial>
      <origin xyz="0 0 0.04" rpy="0 0 0"/>
      <mass value="1.2"/>
      <inertia ixx="0.0012475" ixy="0" ixz="0" iyy="0.0012475" iyz="0" izz="0.001215"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.04" rpy="0 0 0"/>
      <geometry><cylinder radius="0.045" length="0.08"/></geometry>
      <material name="joint_dark"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.04" rpy="0 0 0"/>
      <geometry><cylinder radius="0.045" length="0.08"/></geometry>
    </collision>
  </link>
  <joint name="left_shoulder_pan" type="revolute">
    <parent link="torso"/>
    <child link="left_shoulder"/>
    <origin xyz="-0.06 0.22 0.24" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-1.6" upper="1.6" effort="40" velocity="3.0"/>
    <dynamics damping="2.0" friction="0.0"/>
  </joint>
  <link name="left_upper_arm">
    <inertial>
      <origin xyz="0.14 0 0" rpy="0 0 0"/>
      <mass value="1.0"/>
      <inertia ixx="0.000416667" ixy="0" ixz="0" iyy="0.00674167" iyz="0" izz="0.00674167"/>
    </inertial>
    <visual>
      <origin xyz="0.14 0 0" rpy="0 0 0"/>
      <geometry><box size="0.28 0.05 0.05"/></geometry>
      <material name="arm_white"/>
    </visual>
    <collision>
      <origin xyz="0.14 0 0" rpy="0 0 0"/>
      <geometry><box size="0.28 0.05 0.05"/></geometry>
    </collision>
  </link>
  <joint name="left_shoulder_lift" type="revolute">
    <parent link="left_shoulder"/>
    <child link="left_upper_arm"/>
    <origin xyz="0 0 0.08" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-1.8" upper="1.8" effort="40" velocity="3.0"/>
    <dynamics damping="2.0" friction="0.0"/>
  </joint>
  <link name="left_forearm">
    <inertial>
      <origin xyz="0.125 0 0" rpy="0 0 0"/>
      <mass value="0.8"/>
      <inertia ixx="0.00027" ixy="0" ixz="0" iyy="0.00430167" iyz="0" izz="0.00430167"/>
    </inertial>
    <visual>
      <origin xyz="0.125 0 0" rpy="0 0 0"/>
      <geometry><box size="0.25 0.045 0.045"/></geometry>
      <material name="arm_white"/>
    </visual>
    <collision>
      <origin xyz="0.125 0 0" rpy="0 0 0"/>
      <geometry><box size="0.25 0.045 0.045"/></geometry>
    </collision>
  </link>
  <joint name="left_elbow" type="revolute">
    <parent link="left_upper_arm"/>
    <child link="left_forearm"/>
    <origin xyz="0.28 0 0" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.6" upper="2.6" effort="25" velocity="3.0"/>
    <dynamics damping="2.0" friction="0.0"/>
  </joint>
  <link name="left_wrist_roll_link">
    <inertial>
      <origin xyz="0.02 0 0" rpy="0 1.570796 0"/>
      <mass value="0.3"/>
      <inertia ixx="0.0001075" ixy="0" ixz="0" iyy="0.0001075" iyz="0" izz="0.000135"/>
    </inertial>
    <visual>
      <origin xyz="0.02 0 0" rpy="0 1.570796 0"/>
      <geometry><cylinder radius="0.03" length="0.04"/></geometry>
      <material name="joint_dark"/>
    </visual>
    <collision>
      <origin xyz="0.02 0 0" rpy="0 1.570796 0"/>
      <geometry><cylinder radius="0.03" length="0.04"/></geometry>
    </collision>
  </link>
  <joint name="left_wrist_roll" type="revolute">
    <parent link="left_forearm"/>
    <child link="left_wrist_roll_link"/>
    <origin xyz="0.25 0 0" rpy="0 0 0"/>
    <axis xyz="1 0 0"/>
    <limit lower="-3.0" upper="3.0" effort="10" velocity="4.0"/>
    <dynamics damping="2.0" friction="0.0"/>
  </joint>
  <link name="left_wrist_pitch_link">
    <inertial>
      <origin xyz="0.02 0 0" rpy="0 0 0"/>
      <mass value="0.3"/>
      <inertia ixx="8e-05" ixy="0" ixz="0" iyy="8e-05" iyz="0" izz="8e-05"/>
    </inertial>
    <visual>
      <origin xyz="0.02 0 0" rpy="0 0 0"/>
      <geometry><box size="0.04 0.04 0.04"/></geometry>
      <material name="arm_white"/>
    </visual>
    <collision>
      <origin xyz="0.02 0 0" rpy="0 0 0"/>
      <geometry><box size="0.04 0.04 0.04"/></geometry>
    </collision>
  </link>
  <joint name="left_wrist_pitch" type="revolute">
    <parent link="left_wrist_roll_link"/>
    <child link="left_wrist_pitch_link"/>
    <origin xyz="0.04 0 0" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.2" upper="2.2" effort="10" velocity="4.0"/>
    <dynamics damping="2.0" friction="0.0"/>
  </joint>
  <link name="left_hand">
    <inertial>
      <origin xyz="0.015 0 0" rpy="0 0 0"/>
      <mass value="0.4"/>
      <inertia ixx="0.000444167" ixy="0" ixz="0" iyy="7.08333e-05" iyz="0" izz="0.000433333"/>
    </inertial>
    <visual>
      <origin xyz="0.015 0 0" rpy="0 0 0"/>
      <geometry><box size="0.03 0.11 0.035"/></geometry>
      <material name="joint_dark"/>
    </visual>
    <collision>
      <origin xyz="0.015 0 0" rpy="0 0 0"/>
      <geometry><box size="0.03 0.11 0.035"/></geometry>
    </collision>
  </link>
  <joint name="left_tool_roll" type="revolute">
    <parent link="left_wrist_pitch_link"/>
    <child link="left_hand"/>
    <origin xyz="0.04 0 0" rpy="0 0 0"/>
    <axis xyz="1 0 0"/>
    <limit lower="-3.0" upper="3.0" effort="10" velocity="4.0"/>
    <dynamics damping="2.0" friction="0.0"/>
  </joint>
  <link name="left_finger_a">
    <inertial>
      <origin xyz="0.03 0.006 0" rpy="0 0 0"/>
      <mass value="0.05"/>
      <inertia ixx="3.20417e-06" ixy="0" ixz="0" iyy="1.76042e-05" iyz="0" izz="1.56e-05"/>
    </inertial>
    <visual>
      <origin xyz="0.03 0.006 0" rpy="0 0 0"/>
      <geometry><box size="0.06 0.012 0.025"/></geometry>
      <material name="finger_orange"/>
    </visual>
    <collision>
      <origin xyz="0.03 0.006 0" rpy="0 0 0"/>
      <geometry><box size="0.06 0.012 0.025"/></geometry>
    </collision>
  </link>
  <link name="left_finger_b">
    <inertial>
      <origin xyz="0.03 -0.006 0" rpy="0 0 0"/>
      <mass value="0.05"/>
      <inertia ixx="3.20417e-06" ixy="0" ixz="0" iyy="1.76042e-05" iyz="0" izz="1.56e-05"/>
    </inertial>
    <visual>
      <origin xyz="0.03 -0.006 0" rpy="0 0 0"/>
      <geometry><box size="0.06 0.012 0.025"/></geometry>
      <material name="finger_orange"/>
    </visual>
    <collision>
      <origin xyz="0.03 -0.006 0" rpy="0 0 0"/>
      <geometry><box size="0.06 0.012 0.025"/></geometry>
    </collision>
  </link>
  <joint name="left_gripper" type="prismatic">
    <parent link="left_hand"/>
    <child link="left_finger_a"/>
    <origin xyz="0.03 0 0" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="0.0" upper="0.045" effort="30" velocity="0.2"/>
    <dynamics damping="5.0" friction="0.0"/>
  </joint>
  <joint name="left_gripper_mimic" type="prismatic">
    <parent link="left_hand"/>
    <child link="left_finger_b"/>
    <origin xyz="0.03 0 0" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <limit lower="0.0" upper="0.045" effort="30" velocity="0.2"/>
    <dynamics damping="5.0" friction="0.0"/>
    <mimic joint="left_gripper" multiplier="1" offset="0"/>
  </joint>
  <link name="left_tcp"/>
  <joint name="left_tcp_fixed" type="fixed">
    <parent link="left_hand"/>
    <child link="left_tcp"/>
    <origin xyz="0.075 0 0" rpy="0 0 0"/>
  </joint>
  <link name="right_shoulder">
    <inertial>
      <origin xyz="0 0 0.04" rpy="0 0 0"/>
      <mass value="1.2"/>
      <inertia ixx="0.0012475" ixy="0" ixz="0" iyy="0.0012475" iyz="0" izz="0.001215"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.04" rpy="0 0 0"/>
      <geometry><cylinder radius="0.045" length="0.08"/></geometry>
      <material name="joint_dark"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.04" rpy="0 0 0"/>
      <geometry><cylinder radius="0.045" length="0.08"/></geometry>
    </collision>
  </link>
  <joint name="right_shoulder_pan" type="revolute">
    <parent link="torso"/>
    <child link="right_shoulder"/>
    <origin xyz="-0.06 -0.22 0.24" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-1.6" upper="1.6" effort="40" velocity="3.0"/>
    <dynamics damping="2.0" friction="0.0"/>
  </joint>
  <link name="right_upper_arm">
    <inertial>
      <origin xyz="0.14 0 0" rpy="0 0 0"/>
      <mass value="1.0"/>
      <inertia ixx="0.000416667" ixy="0" ixz="0" iyy="0.00674167" iyz="0" izz="0.00674167"/>
    </inertial>
    <visual>
      <origin xyz="0.14 0 0" rpy="0 0 0"/>
      <geometry><box size="0.28 0.05 0.05"/></geometry>
      <material name="arm_white"/>
    </visual>
    <collision>
      <origin xyz="0.14 0 0" rpy="0 0 0"/>
      <geometry><box size="0.28 0.05 0.05"/></geometry>
    </collision>
  </link>
  <joint name="right_shoulder_lift" type="revolute">
    <parent link="right_shoulder"/>
    <child link="right_upper_arm"/>
    <origin xyz="0 0 0.08" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-1.8" upper="1.8" effort="40" velocity="3.0"/>
    <dynamics damping="2.0" friction="0.0"/>
  </joint>
  <link name="right_forearm">
    <inertial>
      <origin xyz="0.125 0 0" rpy="0 0 0"/>
      <mass value="0.8"/>
      <inertia ixx="0.00027" ixy="0" ixz="0" iyy="0.00430167" iyz="0" izz="0.00430167"/>
    </inertial>
    <visual>
      <origin xyz="0.125 0 0" rpy="0 0 0"/>
      <geometry><box size="0.25 0.045 0.045"/></geometry>
      <material name="arm_white"/>
    </visual>
    <collision>
      <origin xyz="0.125 0 0" rpy="0 0 0"/>
      <geometry><box size="0.25 0.045 0.045"/></geometry>
    </collision>
  </link>
  <joint name="right_elbow" type="revolute">
    <parent link="right_upper_arm"/>
    <child link="right_forearm"/>
    <origin xyz="0.28 0 0" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.6" upper="2.6" effort="25" velocity="3.0"/>
    <dynamics damping="2.0" friction="0.0"/>
  </joint>
  <link name="right_wrist_roll_link">
    <inertial>
      <origin xyz="0.02 0 0" rpy="0 1.570796 0"/>
      <mass value="0.3"/>
      <inertia ixx="0.0001075" ixy="0" ixz="0" iyy="0.0001075" iyz="0" izz="0.000135"/>
    </inertial>
    <visual>
      <origin xyz="0.02 0 0" rpy="0 1.570796 0"/>
      <geometry><cylinder radius="0.03" length="0.04"/></geometry>
      <material name="joint_dark"/>
    </visual>
    <collision>
      <origin xyz="0.02 0 0" rpy="0 1.570796 0"/>
      <geometry><cylinder radius="0.03" length="0.04"/></geometry>
    </collision>
  </link>
  <joint name="right_wrist_roll" type="revolute">
    <parent link="right_forearm"/>
    <child link="right_wrist_roll_link"/>
    <origin xyz="0.25 0 0" rpy="0 0 0"/>
    <axis xyz="1 0 0"/>
    <limit lower="-3.0" upper="3.0" effort="10" velocity="4.0"/>
    <dynamics damping="2.0" friction="0.0"/>
  </joint>
  <link name="right_wrist_pitch_link">
    <inertial>
      <origin xyz="0.02 0 0" rpy="0 0 0"/>
      <mass value="0.3"/>
      <inertia ixx="8e-05" ixy="0" ixz="0" iyy="8e-05" iyz="0" izz="8e-05"/>
    </inertial>
    <visual>
      <origin xyz="0.02 0 0" rpy="0 0 0"/>
      <geometry><box size="0.04 0.04 0.04"/></geometry>
      <material name="arm_white"/>
    </visual>
    <collision>
      <origin xyz="0.02 0 0" rpy="0 0 0"/>
      <geometry><box size="0.04 0.04 0.04"/></geometry>
    </collision>
  </link>
  <joint name="right_wrist_pitch" type="revolute">
    <parent link="right_wrist_roll_link"/>
    <child link="right_wrist_pitch_link"/>
    <origin xyz="0.04 0 0" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.2" upper="2.2" effort="10" velocity="4.0"/>
    <dynamics damping="2.0" friction="0.0"/>
  </joint>
  <link name="right_hand">
    <inertial>
      <origin xyz="0.015 0 0" rpy="0 0 0"/>
      <mass value="0.4"/>
      <inertia ixx="0.000444167" ixy="0" ixz="0" iyy="7.08333e-05" iyz="0" izz="0.000433333"/>
    </inertial>
    <visual>
      <origin xyz="0.015 0 0" rpy="0 0 0"/>
      <geometry><box size="0.03 0.11 0.035"/></geometry>
      <material name="joint_dark"/>
    </visual>
    <collision>
      <origin xyz="0.015 0 0" rpy="0 0 0"/>
      <geometry><box size="0.03 0.11 0.035"/></geometry>
    </collision>
  </link>
  <joint name="right_tool_roll" type="revolute">
    <parent link="right_wrist_pitch_link"/>
    <child link="right_hand"/>
    <origin xyz="0.04 0 0" rpy="0 0 0"/>
    <axis xyz="1 0 0"/>
    <limit lower="-3.0" upper="3.0" effort="10" velocity="4.0"/>
    <dynamics damping="2.0" friction="0.0"/>
  </joint>
  <link name="right_finger_a">
    <inertial>
      <origin xyz="0.03 0.006 0" rpy="0 0 0"/>
      <mass value="0.05"/>
      <inertia ixx="3.20417e-06" ixy="0" ixz="0" iyy="1.76042e-05" iyz="0" izz="1.56e-05"/>
    </inertial>
    <visual>
      <origin xyz="0.03 0.006 0" rpy="0 0 0"/>
      <geometry><box size="0.06 0.012 0.025"/></geometry>
      <material name="finger_orange"/>
    </visual>
    <collision>
      <origin xyz="0.03 0.006 0" rpy="0 0 0"/>
      <geometry><box size="0.06 0.012 0.025"/></geometry>
    </collision>
  </link>
  <link name="right_finger_b">
    <inertial>
      <origin xyz="0.03 -0.006 0" rpy="0 0 0"/>
      <mass value="0.05"/>
      <inertia ixx="3.20417e-06" ixy="0" ixz="0" iyy="1.76042e-05" iyz="0" izz="1.56e-05"/>
    </inertial>
    <visual>
      <origin xyz="0.03 -0.006 0" rpy="0 0 0"/>
      <geometry><box size="0.06 0.012 0.025"/></geometry>
      <material name="finger_orange"/>
    </visual>
    <collision>
      <origin xyz="0.03 -0.006 0" rpy="0 0 0"/>
      <geometry><box size="0.06 0.012 0.025"/></geometry>
    </collision>
  </link>
  <joint name="right_gripper" type="prismatic">
    <parent link="right_hand"/>
    <child link="right_finger_a"/>
    <origin xyz="0.03 0 0" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="0.0" upper="0.045" effort="30" velocity="0.2"/>
    <dynamics damping="5.0" friction="0.0"/>
  </joint>
  <joint name="right_gripper_mimic" type="prismatic">
    <parent link="right_hand"/>
    <child link="right_finger_b"/>
    <origin xyz="0.03 0 0" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <limit lower="0.0" upper="0.045" effort="30" velocity="0.2"/>
    <dynamics damping="5.0" friction="0.0"/>
    <mimic joint="right_gripper" multiplier="1" offset="0"/>
  </joint>
  <link name="right_tcp"/>
  <joint name="right_tcp_fixed" type="fixed">
    <parent link="right_hand"/>
    <child link="right_tcp"/>
    <origin xyz="0.075 0 0" rpy="0 0 0"/>
  </joint>
</robot>
