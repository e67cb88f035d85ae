<!-- Four-finger hand with an Allegro-like layout: index, middle and ring fingers in a row
     (abduction + three independent flexion joints each, links 50 / 35 / 33 mm), and an opposed
     thumb (rotation, abduction, two flexions) at the front of the palm.  Non-spherical tips:
     ellipsoids (11 x 9.5 x 15 mm semi-axes) on the fingers, a capsule (radius 11 mm, half
     length 8 mm) on the thumb.  A two-joint wrist (flexion, deviation) moves the whole hand: the
     wrist dofs are shared by every tip.  Only the tips collide.  See assets/README.md. -->
<mujoco model="allegro4">
  <compiler angle="degree"/>
  <option timestep="0.002" cone="elliptic" impratio="10"/>
  <default>
    <joint damping="0.05" armature="0.0005"/>
    <default class="link">
      <geom type="capsule" contype="0" conaffinity="0" rgba="0.2 0.2 0.22 1" density="1200"/>
    </default>
    <default class="tip">
      <geom contype="1" conaffinity="1" condim="3" friction="1 0.005 0.0001" rgba="0.95 0.95 0.9 1" density="1200"/>
    </default>
  </default>
  <worldbody>
    <body name="forearm" pos="0 0 0">
      <geom name="forearm" type="cylinder" size="0.03 0.04" pos="0 0 -0.04" contype="0" conaffinity="0" rgba="0.3 0.3 0.3 1"/>
    <body name="palm" pos="0 0 0.0">
      <joint name="wrist_flex" axis="0 1 0" range="-40 40"/>
      <joint name="wrist_dev" axis="1 0 0" range="-20 20"/>
      <geom name="palm" type="box" size="0.012 0.065 0.05" pos="0.0 0 0.05" contype="0" conaffinity="0" rgba="0.2 0.2 0.22 1"/>
      <geom name="thumb_mount" type="box" size="0.05 0.015 0.01" pos="0.05 0 0.02" contype="0" conaffinity="0" rgba="0.2 0.2 0.22 1"/>
      <body name="index_base" pos="0 0.045 0.1">
        <joint name="index_abd" axis="1 0 0" range="-27 27"/>
        <joint name="index_mcp" axis="0 1 0" range="-11 92"/>
        <geom class="link" fromto="0 0 0 0 0 0.05" size="0.009"/>
        <body name="index_middle" pos="0 0 0.05">
          <joint name="index_pip" axis="0 1 0" range="-10 98"/>
          <geom class="link" fromto="0 0 0 0 0 0.035" size="0.0085"/>
          <body name="index_distal" pos="0 0 0.035">
            <joint name="index_dip" axis="0 1 0" range="-13 94"/>
            <geom class="link" fromto="0 0 0 0 0 0.012" size="0.008"/>
            <geom name="index_tip" class="tip" type="ellipsoid" size="0.011 0.0095 0.015" pos="0 0 0.021"/>
          </body>
        </body>
      </body>
      <body name="middle_base" pos="0 0.0 0.1">
        <joint name="middle_abd" axis="1 0 0" range="-27 27"/>
        <joint name="middle_mcp" axis="0 1 0" range="-11 92"/>
        <geom class="link" fromto="0 0 0 0 0 0.05" size="0.009"/>
        <body name="middle_middle" pos="0 0 0.05">
          <joint name="middle_pip" axis="0 1 0" range="-10 98"/>
          <geom class="link" fromto="0 0 0 0 0 0.035" size="0.0085"/>
          <body name="middle_distal" pos="0 0 0.035">
            <joint name="middle_dip" axis="0 1 0" range="-13 94"/>
            <geom class="link" fromto="0 0 0 0 0 0.012" size="0.008"/>
            <geom name="middle_tip" class="tip" type="ellipsoid" size="0.011 0.0095 0.015" pos="0 0 0.021"/>
          </body>
        </body>
      </body>
      <body name="ring_base" pos="0 -0.045 0.1">
        <joint name="ring_abd" axis="1 0 0" range="-27 27"/>
        <joint name="ring_mcp" axis="0 1 0" range="-11 92"/>
        <geom class="link" fromto="0 0 0 0 0 0.05" size="0.009"/>
        <body name="ring_middle" pos="0 0 0.05">
          <joint name="ring_pip" axis="0 1 0" range="-10 98"/>
          <geom class="link" fromto="0 0 0 0 0 0.035" size="0.0085"/>
          <body name="ring_distal" pos="0 0 0.035">
            <joint name="ring_dip" axis="0 1 0" range="-13 94"/>
            <geom class="link" fromto="0 0 0 0 0 0.012" size="0.008"/>
            <geom name="ring_tip" class="tip" type="ellipsoid" size="0.011 0.0095 0.015" pos="0 0 0.021"/>
          </body>
        </body>
      </body>
      <body name="thumb_base" pos="0.1 0 0.03">
        <joint name="thumb_rot" axis="0 0 1" range="-60 60"/>
        <joint name="thumb_abd" axis="1 0 0" range="-20 60"/>
        <geom class="link" fromto="0 0 0 0 0 0.05" size="0.0095"/>
        <body name="thumb_middle" pos="0 0 0.05">
          <joint name="thumb_pip" axis="0 -1 0" range="-15 100"/>
          <geom class="link" fromto="0 0 0 0 0 0.035" size="0.009"/>
          <body name="thumb_distal" pos="0 0 0.035">
            <joint name="thumb_dip" axis="0 -1 0" range="-15 100"/>
            <geom class="link" fromto="0 0 0 0 0 0.01" size="0.0085"/>
            <geom name="thumb_tip" class="tip" type="capsule" size="0.011 0.008" pos="0 0 0.019"/>
          </body>
        </body>
      </body>
    </body>
    </body>
  </worldbody>
  <actuator>
    <position name="index_abd_act" joint="index_abd" kp="3"/>
    <position name="index_mcp_act" joint="index_mcp" kp="3"/>
    <position name="index_pip_act" joint="index_pip" kp="3"/>
    <position name="index_dip_act" joint="index_dip" kp="3"/>
    <position name="middle_abd_act" joint="middle_abd" kp="3"/>
    <position name="middle_mcp_act" joint="middle_mcp" kp="3"/>
    <position name="middle_pip_act" joint="middle_pip" kp="3"/>
    <position name="middle_dip_act" joint="middle_dip" kp="3"/>
    <position name="ring_abd_act" joint="ring_abd" kp="3"/>
    <position name="ring_mcp_act" joint="ring_mcp" kp="3"/>
    <position name="ring_pip_act" joint="ring_pip" kp="3"/>
    <position name="ring_dip_act" joint="ring_dip" kp="3"/>
    <position name="thumb_rot_act" joint="thumb_rot" kp="3"/>
    <position name="thumb_abd_act" joint="thumb_abd" kp="3"/>
    <position name="thumb_pip_act" joint="thumb_pip" kp="3"/>
    <position name="thumb_dip_act" joint="thumb_dip" kp="3"/>
    <position name="wrist_flex_act" joint="wrist_flex" kp="3"/>
    <position name="wrist_dev_act" joint="wrist_dev" kp="3"/>
  </actuator>
</mujoco>
