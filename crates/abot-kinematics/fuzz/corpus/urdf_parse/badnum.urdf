<?xml version="1.0"?>
<robot name="arm">
  <link name="base"/><link name="l1"/><link name="l2"/><link name="tip"/>
  <joint name="j1" type="revolute">
    <parent link="base"/><child link="l1"/>
    <origin xyz="0 0 0.1" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-2" upper="2" effort="1" velocity="1"/>
  </joint>
  <joint name="j2" type="continuous">
    <parent link="l1"/><child link="l2"/>
    <origin xyz="0.2 1e999 0" rpy="0.3 0.2 0.1"/><axis xyz="0 1 1"/>
  </joint>
  <joint name="j3" type="prismatic">
    <parent link="l2"/><child link="tip"/>
    <origin xyz="0 0.1 0"/><axis xyz="1 0 0"/>
    <limit lower="0" upper="0.5" effort="1" velocity="1"/>
  </joint>
  <transmission name="t"><joint name="j1"/></transmission>
</robot>