<!-- Grasp scene "dlr3_sphere" (written by scripts/make_scenes.py): hand dlr3.xml, object "sphere",
     keyframe "grasp" with the tips f1_tip, f2_tip, f3_tip touching the object. -->
<mujoco model="dlr3_sphere">
  <include file="../hands/dlr3.xml"/>
  <worldbody>
    <body name="object" pos="0 0 0.07" euler="0 0 0">
      <freejoint name="object_free"/>
      <geom name="object" type="sphere" size="0.03" mass="0.15" condim="3" friction="1 0.005 0.0001" rgba="0.3 0.6 0.9 1"/>
    </body>
  </worldbody>
  <keyframe>
    <key name="grasp" qpos="0 0.106602543223 0.479711444505 0.479711444505 0 0.106568555151 0.47955849818 0.47955849818 0 0.106568555151 0.47955849818 0.47955849818 0 0 0.07 1 0 0 0"/>
  </keyframe>
</mujoco>
