<!-- Grasp scene "dlr3_ellipsoid" (written by scripts/make_scenes.py): hand dlr3.xml, object "ellipsoid",
     keyframe "grasp" with the tips f1_tip, f2_tip, f3_tip touching the object. -->
<mujoco model="dlr3_ellipsoid">
  <include file="../hands/dlr3.xml"/>
  <worldbody>
    <body name="object" pos="0 0.004 0.07" euler="10 0 20">
      <freejoint name="object_free"/>
      <geom name="object" type="ellipsoid" size="0.026 0.03 0.034" mass="0.15" condim="3" friction="1 0.005 0.0001" rgba="0.3 0.6 0.9 1"/>
    </body>
  </worldbody>
  <keyframe>
    <key name="grasp" qpos="0.0439280507325 0.109820126831 0.494190570741 0.494190570741 0 0.105597948966 0.475190770346 0.475190770346 -0.0257279131799 0.10291165272 0.463102437239 0.463102437239 0 0.004 0.07 0.98106026219 0.0858316511774 -0.0151344359013 0.172987393925"/>
  </keyframe>
</mujoco>
