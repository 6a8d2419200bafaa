<?xml version="1.0"?>
<!-- Kinematic chain of one Interbotix ViperX 300 6DOF arm, as in the ALOHA scenes: the body
     offsets and joint axes of gym-aloha 0.1.5's assets/vx300s_left.xml (the right arm is the
     same chain). Frames only; the tip is the wrist-rotate link (gripper_link). -->
<robot name="vx300s">
  <link name="base_link"/>
  <link name="shoulder_link"/>
  <link name="upper_arm_link"/>
  <link name="upper_forearm_link"/>
  <link name="lower_forearm_link"/>
  <link name="wrist_link"/>
  <link name="gripper_link"/>
  <joint name="waist" type="revolute">
    <parent link="base_link"/><child link="shoulder_link"/>
    <origin xyz="0 0 0.079"/><axis xyz="0 0 1"/>
    <limit lower="-3.14158" upper="3.14158" effort="0" velocity="0"/>
  </joint>
  <joint name="shoulder" type="revolute">
    <parent link="shoulder_link"/><child link="upper_arm_link"/>
    <origin xyz="0 0 0.04805"/><axis xyz="0 1 0"/>
    <limit lower="-1.85005" upper="1.25664" effort="0" velocity="0"/>
  </joint>
  <joint name="elbow" type="revolute">
    <parent link="upper_arm_link"/><child link="upper_forearm_link"/>
    <origin xyz="0.05955 0 0.3"/><axis xyz="0 1 0"/>
    <limit lower="-1.76278" upper="1.6057" effort="0" velocity="0"/>
  </joint>
  <joint name="forearm_roll" type="revolute">
    <parent link="upper_forearm_link"/><child link="lower_forearm_link"/>
    <origin xyz="0.2 0 0"/><axis xyz="1 0 0"/>
    <limit lower="-3.14158" upper="3.14158" effort="0" velocity="0"/>
  </joint>
  <joint name="wrist_angle" type="revolute">
    <parent link="lower_forearm_link"/><child link="wrist_link"/>
    <origin xyz="0.1 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-1.8675" upper="2.23402" effort="0" velocity="0"/>
  </joint>
  <joint name="wrist_rotate" type="revolute">
    <parent link="wrist_link"/><child link="gripper_link"/>
    <origin xyz="0.069744 0 0"/><axis xyz="1 0 0"/>
    <limit lower="-3.14158" upper="3.14158" effort="0" velocity="0"/>
  </joint>
</robot>
