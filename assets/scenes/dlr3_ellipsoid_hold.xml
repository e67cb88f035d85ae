<!-- Grasp scene "dlr3_ellipsoid_hold" (written by scripts/make_scenes.py): hand dlr3.xml, object "ellipsoid",
     keyframe "grasp" with the tips f1_tip, f2_tip, f3_tip touching the object. -->
<mujoco model="dlr3_ellipsoid_hold">
  <include file="../hands/dlr3.xml"/>
  <worldbody>
    <body name="object" pos="0 0.004 0.1" euler="10 0 20">
      <freejoint name="object_free"/>
      <geom name="object" type="ellipsoid" size="0.026 0.03 0.034" mass="0.15" condim="3" friction="1 0.005 0.0001" rgba="0.3 0.6 0.9 1"/>
    </body>
  </worldbody>
  <keyframe>
    <key name="grasp" qpos="0.0335538917616 0.083884729404 0.377481282318 0.377481282318 0 0.077337599985 0.348019199933 0.348019199933 -0.0183090280688 0.0732361122753 0.329562505239 0.329562505239 0 0.004 0.1 0.98106026219 0.0858316511774 -0.0151344359013 0.172987393925"/>
  </keyframe>
</mujoco>
