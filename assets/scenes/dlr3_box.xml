<!-- Grasp scene "dlr3_box" (written by scripts/make_scenes.py): hand dlr3.xml, object "box",
     keyframe "grasp" with the tips f1_tip, f2_tip, f3_tip touching the object. -->
<mujoco model="dlr3_box">
  <include file="../hands/dlr3.xml"/>
  <worldbody>
    <body name="object" pos="0 0 0.085" euler="0 0 15">
      <freejoint name="object_free"/>
      <geom name="object" type="box" size="0.024 0.024 0.024" mass="0.12" condim="3" friction="1 0.005 0.0001" rgba="0.3 0.6 0.9 1"/>
    </body>
  </worldbody>
  <keyframe>
    <key name="grasp" qpos="0 0.0474289957493 0.0592862446867 0.0592862446867 0 0.0475715077887 0.0594643847359 0.0594643847359 0 0.00358392257524 0.00447990321905 0.00447990321905 0 0 0.085 0.991444861374 0 0 0.13052619222"/>
  </keyframe>
</mujoco>
