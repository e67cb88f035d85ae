<!-- Grasp scene "dlr3_sphere_hold" (written by scripts/make_scenes.py): hand dlr3.xml, object "sphere",
     keyframe "grasp" with the tips f1_tip, f2_tip, f3_tip touching the object. -->
<mujoco model="dlr3_sphere_hold">
  <include file="../hands/dlr3.xml"/>
  <worldbody>
    <body name="object" pos="0 0 0.098" euler="0 0 0">
      <freejoint name="object_free"/>
      <geom name="object" type="sphere" size="0.03" mass="0.15" condim="3" friction="1 0.005 0.0001" rgba="0.3 0.6 0.9 1"/>
    </body>
  </worldbody>
  <keyframe>
    <key name="grasp" qpos="0 0.0729652277413 0.328343524836 0.328343524836 0 0.0729183264168 0.328132468876 0.328132468876 0 0.0729183264168 0.328132468876 0.328132468876 0 0 0.098 1 0 0 0"/>
  </keyframe>
</mujoco>
