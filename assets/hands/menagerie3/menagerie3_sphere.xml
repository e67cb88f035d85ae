<!-- Grasp scene "menagerie3_sphere" (written by scripts/make_scenes.py): hand menagerie3/menagerie3.xml, object "sphere",
     keyframe "grasp" with the tips ff_tip, mf_tip, th_tip touching the object. -->
<mujoco model="menagerie3_sphere">
  <include file="menagerie3.xml"/>
  <worldbody>
    <body name="object" pos="0 0 0.07" euler="0 0 0">
      <freejoint name="object_free"/>
      <geom name="object" type="sphere" size="0.03" mass="0.15" condim="3" friction="1 0.005 0.0001" rgba="0.3 0.6 0.9 1"/>
    </body>
  </worldbody>
  <keyframe>
    <key name="grasp" qpos="0 0.10621599565 0.477971980427 0.477971980427 0 0.106568555151 0.47955849818 0.47955849818 0.0215107024494 0.107553512247 0.483990805111 0.483990805111 0 0 0.07 1 0 0 0"/>
  </keyframe>
</mujoco>
