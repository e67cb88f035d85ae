<!-- Grasp scene "dlr3_ellipsoid" (written by scripts/make_scenes.py): hand dlr3.xml, object "ellipsoid",
     keyframe "grasp" with the tips f1_tip, f2_tip, f3_tip touching the object. -->
<mujoco model="dlr3_ellipsoid">
  <include file="../hands/dlr3.xml"/>
  <worldbody>
    <body name="object" pos="0 0.004 0.08" euler="10 0 20">
      <freejoint name="object_free"/>
      <geom name="object" type="ellipsoid" size="0.026 0.03 0.034" mass="0.15" condim="3" friction="1 0.005 0.0001" rgba="0.3 0.6 0.9 1"/>
    </body>
  </worldbody>
  <keyframe>
    <key name="grasp" qpos="0.0199440424299 0.0997202121493 0.124650265187 0.124650265187 0 0.0917535487376 0.114691935922 0.114691935922 -0.01062564457 0.0850051565602 0.1062564457 0.1062564457 0 0.004 0.08 0.98106026219 0.0858316511774 -0.0151344359013 0.172987393925"/>
  </keyframe>
</mujoco>
