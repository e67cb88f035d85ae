<!-- A three-finger hand written in the style of the MuJoCo Menagerie (test asset; see
     assets/README.md): default classes, collision geoms unnamed in group 3, visual mesh geoms in
     group 2 with collisions off, each fingertip a separate body (ff_tip, mf_tip, th_tip) holding
     one unnamed collision geom, a fixed tendon coupling ff_pip and ff_dip with an actuator on the
     tendon (as the Shadow Hand's J0), and equality-coupled distal joints on mf and th.
     Tips: ff a capsule (r 11 mm, half length 5 mm), mf a sphere (r 12 mm, with a visual sphere
     shell over it), th a convex mesh (assets/tip_pad.obj, a coarse faceted ellipsoid).
     Kinematics as assets/hands/dlr3.xml (links 55 / 30 / 32 mm).  Meshes: scripts/make_menagerie_style.py. -->
<mujoco model="menagerie3">
  <compiler angle="radian" meshdir="assets" autolimits="true"/>
  <option timestep="0.002" cone="elliptic" impratio="10"/>

  <asset>
    <material name="black" rgba="0.2 0.2 0.2 1"/>
    <material name="white" rgba="0.9 0.9 0.9 1"/>
    <mesh name="link" file="link.obj"/>
    <mesh name="link_short" file="link.obj" scale="1 1 0.012"/>
    <mesh name="link_mid" file="link.obj" scale="1 1 0.03"/>
    <mesh name="link_long" file="link.obj" scale="1 1 0.055"/>
    <mesh name="tip_visual" file="tip_visual.obj"/>
    <mesh name="tip_pad" file="tip_pad.obj"/>
  </asset>

  <default>
    <default class="menagerie3">
      <joint damping="0.05" armature="0.0005" range="-0.17 1.75"/>
      <position kp="2" ctrlrange="-0.17 1.75"/>
      <default class="abduction">
        <joint axis="1 0 0" range="-0.52 0.52"/>
        <position ctrlrange="-0.52 0.52"/>
      </default>
      <default class="flexion">
        <joint axis="0 -1 0"/>
      </default>
      <default class="visual">
        <geom type="mesh" contype="0" conaffinity="0" group="2" material="black" density="0"/>
      </default>
      <default class="collision">
        <geom type="capsule" group="3" density="1200"/>
        <default class="fingertip">
          <geom condim="3" friction="1 0.005 0.0001" rgba="0.9 0.5 0.2 1"/>
        </default>
      </default>
    </default>
  </default>

  <worldbody>
    <body name="palm" childclass="menagerie3">
      <geom class="visual" type="cylinder" size="0.08 0.01" material="white"/>
      <geom class="collision" type="cylinder" size="0.08 0.01"/>
      <body name="ff_base" pos="0.0606 0.0350 0.01" euler="0 0 0.5235987756">
        <joint name="ff_abd" class="abduction"/>
        <joint name="ff_mcp" class="flexion"/>
        <geom class="visual" mesh="link_long"/>
        <geom class="collision" fromto="0 0 0 0 0 0.055" size="0.009"/>
        <body name="ff_middle" pos="0 0 0.055">
          <joint name="ff_pip" class="flexion"/>
          <geom class="visual" mesh="link_mid"/>
          <geom class="collision" fromto="0 0 0 0 0 0.03" size="0.008"/>
          <body name="ff_distal" pos="0 0 0.03">
            <joint name="ff_dip" class="flexion"/>
            <geom class="visual" mesh="link_short"/>
            <geom class="collision" fromto="0 0 0 0 0 0.012" size="0.008"/>
            <body name="ff_tip" pos="0 0 0.02">
              <geom class="fingertip" size="0.011 0.005"/>
              <geom class="visual" mesh="tip_visual"/>
            </body>
          </body>
        </body>
      </body>
      <body name="mf_base" pos="-0.0606 0.0350 0.01" euler="0 0 2.617993878">
        <joint name="mf_abd" class="abduction"/>
        <joint name="mf_mcp" class="flexion"/>
        <geom class="visual" mesh="link_long"/>
        <geom class="collision" fromto="0 0 0 0 0 0.055" size="0.009"/>
        <body name="mf_middle" pos="0 0 0.055">
          <joint name="mf_pip" class="flexion"/>
          <geom class="visual" mesh="link_mid"/>
          <geom class="collision" fromto="0 0 0 0 0 0.03" size="0.008"/>
          <body name="mf_distal" pos="0 0 0.03">
            <joint name="mf_dip" class="flexion"/>
            <geom class="visual" mesh="link_short"/>
            <geom class="collision" fromto="0 0 0 0 0 0.012" size="0.008"/>
            <body name="mf_tip" pos="0 0 0.02">
              <geom class="fingertip" type="sphere" size="0.012"/>
              <geom class="visual" type="sphere" size="0.0122" material="white"/>
            </body>
          </body>
        </body>
      </body>
      <body name="th_base" pos="0 -0.0700 0.01" euler="0 0 4.71238898">
        <joint name="th_abd" class="abduction"/>
        <joint name="th_mcp" class="flexion"/>
        <geom class="visual" mesh="link_long"/>
        <geom class="collision" fromto="0 0 0 0 0 0.055" size="0.009"/>
        <body name="th_middle" pos="0 0 0.055">
          <joint name="th_pip" class="flexion"/>
          <geom class="visual" mesh="link_mid"/>
          <geom class="collision" fromto="0 0 0 0 0 0.03" size="0.008"/>
          <body name="th_distal" pos="0 0 0.03">
            <joint name="th_dip" class="flexion"/>
            <geom class="visual" mesh="link_short"/>
            <geom class="collision" fromto="0 0 0 0 0 0.008" size="0.007"/>
            <body name="th_tip" pos="0 0 0.02">
              <geom class="fingertip" type="mesh" mesh="tip_pad"/>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <tendon>
    <fixed name="ff_j0">
      <joint joint="ff_pip" coef="1"/>
      <joint joint="ff_dip" coef="1"/>
    </fixed>
  </tendon>

  <equality>
    <joint name="mf_coupling" joint1="mf_dip" joint2="mf_pip" polycoef="0 1 0 0 0"/>
    <joint name="th_coupling" joint1="th_dip" joint2="th_pip" polycoef="0 1 0 0 0"/>
  </equality>

  <actuator>
    <position name="ff_abd_act" joint="ff_abd" class="abduction"/>
    <position name="ff_mcp_act" joint="ff_mcp" class="menagerie3"/>
    <position name="ff_j0_act" tendon="ff_j0" class="menagerie3" ctrlrange="0 3.5"/>
    <position name="mf_abd_act" joint="mf_abd" class="abduction"/>
    <position name="mf_mcp_act" joint="mf_mcp" class="menagerie3"/>
    <position name="mf_pip_act" joint="mf_pip" class="menagerie3"/>
    <position name="th_abd_act" joint="th_abd" class="abduction"/>
    <position name="th_mcp_act" joint="th_mcp" class="menagerie3"/>
    <position name="th_pip_act" joint="th_pip" class="menagerie3"/>
  </actuator>
</mujoco>
