<?xml version="1.0"?>
<!--
  The paper's planar RR elbow arm (shared/DESIGN.md section 8).
  Point masses m1 = m2 = 2 kg at the tips of links a1 = a2 = 0.5 m, no friction.
  The joint axes are local z. The base is rotated by +90 deg about world x so
  that the plane of motion (local x-y) is vertical and holds world gravity
  (-z): local x is horizontal and local y points up, so q1 is measured from
  the horizontal and q2 relative to link 1. Without this rotation gravity
  would be along the joint axes and silently vanish.
  The links carry point masses (zero rotational inertia): ctpdc's registry
  lists the 'point_masses' override this file needs.
-->
<robot name="rr_paper">
  <link name="world"/>
  <link name="base"/>
  <joint name="base_rotation" type="fixed">
    <parent link="world"/>
    <child link="base"/>
    <origin xyz="0 0 0" rpy="1.5707963267948966 0 0"/>
  </joint>
  <link name="link1">
    <inertial>
      <origin xyz="0.5 0 0" rpy="0 0 0"/>
      <mass value="2.0"/>
      <inertia ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"/>
    </inertial>
  </link>
  <joint name="q1" type="revolute">
    <parent link="base"/>
    <child link="link1"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.141592653589793" upper="3.141592653589793" velocity="5.0" effort="1000.0"/>
  </joint>
  <link name="link2">
    <inertial>
      <origin xyz="0.5 0 0" rpy="0 0 0"/>
      <mass value="2.0"/>
      <inertia ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"/>
    </inertial>
  </link>
  <joint name="q2" type="revolute">
    <parent link="link1"/>
    <child link="link2"/>
    <origin xyz="0.5 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.141592653589793" upper="3.141592653589793" velocity="5.0" effort="1000.0"/>
  </joint>
</robot>
