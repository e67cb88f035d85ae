<!-- Three-finger hand after the DLR Hand II (Haidacher & Hirzinger 2002, fig. 1).
     Per finger: abduction + flexion at the base (2 DoF), a middle flexion joint, and a distal
     flexion joint coupled 1:1 to it (equality constraint), i.e. 3 independent DoF.  Links
     55 / 30 / 32 mm (base to tip centre), spherical tips of radius 12 mm (geoms f1_tip,
     f2_tip, f3_tip).  Finger 1 (at -y) plays the thumb; all three close toward the palm axis
     (+z).  Only the tips collide (links: contype 0).  See assets/README.md. -->
<mujoco model="dlr3">
  <compiler angle="degree"/>
  <option timestep="0.002" cone="elliptic" impratio="10"/>
  <default>
    <joint damping="0.05" armature="0.0005"/>
    <default class="link">
      <geom type="capsule" contype="0" conaffinity="0" rgba="0.6 0.6 0.65 1" density="1200"/>
    </default>
    <default class="tip">
      <geom contype="1" conaffinity="1" condim="3" friction="1 0.005 0.0001" rgba="0.9 0.5 0.2 1" density="1200"/>
    </default>
  </default>
  <worldbody>
    <body name="palm" pos="0 0 0">
      <geom name="palm" type="cylinder" size="0.08 0.01" contype="0" conaffinity="0" rgba="0.4 0.4 0.45 1"/>
    <body name="f1_base" pos="0.0000 -0.0700 0.01" euler="0 0 270">
      <joint name="f1_abd" axis="1 0 0" range="-30 30"/>
      <joint name="f1_mcp" axis="0 -1 0" range="-10 90"/>
      <geom class="link" fromto="0 0 0 0 0 0.055" size="0.009"/>
      <body name="f1_middle" pos="0 0 0.055">
        <joint name="f1_pip" axis="0 -1 0" range="0 100"/>
        <geom class="link" fromto="0 0 0 0 0 0.03" size="0.008"/>
        <body name="f1_distal" pos="0 0 0.03">
          <joint name="f1_dip" axis="0 -1 0" range="0 100"/>
          <geom class="link" fromto="0 0 0 0 0 0.012" size="0.008"/>
          <geom name="f1_tip" class="tip" type="sphere" size="0.012" pos="0 0 0.02"/>
        </body>
      </body>
    </body>
    <body name="f2_base" pos="0.0606 0.0350 0.01" euler="0 0 30">
      <joint name="f2_abd" axis="1 0 0" range="-30 30"/>
      <joint name="f2_mcp" axis="0 -1 0" range="-10 90"/>
      <geom class="link" fromto="0 0 0 0 0 0.055" size="0.009"/>
      <body name="f2_middle" pos="0 0 0.055">
        <joint name="f2_pip" axis="0 -1 0" range="0 100"/>
        <geom class="link" fromto="0 0 0 0 0 0.03" size="0.008"/>
        <body name="f2_distal" pos="0 0 0.03">
          <joint name="f2_dip" axis="0 -1 0" range="0 100"/>
          <geom class="link" fromto="0 0 0 0 0 0.012" size="0.008"/>
          <geom name="f2_tip" class="tip" type="sphere" size="0.012" pos="0 0 0.02"/>
        </body>
      </body>
    </body>
    <body name="f3_base" pos="-0.0606 0.0350 0.01" euler="0 0 150">
      <joint name="f3_abd" axis="1 0 0" range="-30 30"/>
      <joint name="f3_mcp" axis="0 -1 0" range="-10 90"/>
      <geom class="link" fromto="0 0 0 0 0 0.055" size="0.009"/>
      <body name="f3_middle" pos="0 0 0.055">
        <joint name="f3_pip" axis="0 -1 0" range="0 100"/>
        <geom class="link" fromto="0 0 0 0 0 0.03" size="0.008"/>
        <body name="f3_distal" pos="0 0 0.03">
          <joint name="f3_dip" axis="0 -1 0" range="0 100"/>
          <geom class="link" fromto="0 0 0 0 0 0.012" size="0.008"/>
          <geom name="f3_tip" class="tip" type="sphere" size="0.012" pos="0 0 0.02"/>
        </body>
      </body>
    </body>
    </body>
  </worldbody>
  <equality>
    <joint name="f1_coupling" joint1="f1_dip" joint2="f1_pip" polycoef="0 1 0 0 0"/>
    <joint name="f2_coupling" joint1="f2_dip" joint2="f2_pip" polycoef="0 1 0 0 0"/>
    <joint name="f3_coupling" joint1="f3_dip" joint2="f3_pip" polycoef="0 1 0 0 0"/>
  </equality>
  <actuator>
    <position name="f1_abd_act" joint="f1_abd" kp="2" ctrlrange="-0.52 0.52"/>
    <position name="f1_mcp_act" joint="f1_mcp" kp="2" ctrlrange="-0.17 1.57"/>
    <position name="f1_pip_act" joint="f1_pip" kp="2" ctrlrange="0 1.75"/>
    <position name="f2_abd_act" joint="f2_abd" kp="2" ctrlrange="-0.52 0.52"/>
    <position name="f2_mcp_act" joint="f2_mcp" kp="2" ctrlrange="-0.17 1.57"/>
    <position name="f2_pip_act" joint="f2_pip" kp="2" ctrlrange="0 1.75"/>
    <position name="f3_abd_act" joint="f3_abd" kp="2" ctrlrange="-0.52 0.52"/>
    <position name="f3_mcp_act" joint="f3_mcp" kp="2" ctrlrange="-0.17 1.57"/>
    <position name="f3_pip_act" joint="f3_pip" kp="2" ctrlrange="0 1.75"/>
  </actuator>
</mujoco>
