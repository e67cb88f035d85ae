<!-- Grasp scene "dlr3_box" (written by scripts/make_scenes.py): hand dlr3.xml, object "box",
     keyframe "grasp" with the tips f1_tip, f2_tip, f3_tip touching the object. -->
<mujoco model="dlr3_box">
  <include file="../hands/dlr3.xml"/>
  <worldbody>
    <body name="object" pos="0 0 0.07" euler="0 0 15">
      <freejoint name="object_free"/>
      <geom name="object" type="box" size="0.024 0.024 0.024" mass="0.12" condim="3" friction="1 0.005 0.0001" rgba="0.3 0.6 0.9 1"/>
    </body>
  </worldbody>
  <keyframe>
    <key name="grasp" qpos="0 0.0946613382303 0.425976022036 0.425976022036 0 0.0946232879537 0.425804795791 0.425804795791 0 0.0822668870776 0.370200991849 0.370200991849 0 0 0.07 0.991444861374 0 0 0.13052619222"/>
  </keyframe>
</mujoco>
