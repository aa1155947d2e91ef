<?xml version="1.0"?>
<!--
  The RR planar arm of the paper (Abdelwahab et al., Table I): m1 = 7.8 kg,
  m2 = 4.5 kg, l1 = 0.3 m, l2 = 0.15 m, lc1 = 0.1554 m, lc2 = 0.0341 m,
  I1 = 0.176 kg m^2, I2 = 0.0411 kg m^2 (about the centres of mass).

  The arm moves in the x-y plane (joint axes along z); q1 is measured from the x axis
  and q2 relative to link 1.  arfbl_jax.robots.rr() sets gravity along -y (9.8 m/s^2),
  as in arfbl_jax.RRArm.  Only izz enters the planar dynamics; ixx and iyy equal it,
  which makes each tensor a valid one (a thin disc's ratio would do as well).
-->
<robot name="rr">
  <link name="base"/>
  <joint name="joint1" type="continuous">
    <parent link="base"/>
    <child link="link1"/>
    <axis xyz="0 0 1"/>
  </joint>
  <link name="link1">
    <inertial>
      <origin xyz="0.1554 0 0"/>
      <mass value="7.8"/>
      <inertia ixx="0.176" ixy="0" ixz="0" iyy="0.176" iyz="0" izz="0.176"/>
    </inertial>
  </link>
  <joint name="joint2" type="continuous">
    <parent link="link1"/>
    <child link="link2"/>
    <origin xyz="0.3 0 0"/>
    <axis xyz="0 0 1"/>
  </joint>
  <link name="link2">
    <inertial>
      <origin xyz="0.0341 0 0"/>
      <mass value="4.5"/>
      <inertia ixx="0.0411" ixy="0" ixz="0" iyy="0.0411" iyz="0" izz="0.0411"/>
    </inertial>
  </link>
  <joint name="tip_joint" type="fixed">
    <parent link="link2"/>
    <child link="tip"/>
    <origin xyz="0.15 0 0"/>
  </joint>
  <link name="tip"/>
</robot>
