<!-- Grasp scene "allegro4_cylinder" (written by scripts/make_scenes.py): hand allegro4.xml, object "cylinder",
     keyframe "grasp" with the tips index_tip, middle_tip, ring_tip, thumb_tip touching the object. -->
<mujoco model="allegro4_cylinder">
  <include file="../hands/allegro4.xml"/>
  <worldbody>
    <body name="object" pos="0.05 0 0.16" euler="90 0 0">
      <freejoint name="object_free"/>
      <geom name="object" type="cylinder" size="0.03 0.07" mass="0.2" condim="3" friction="1 0.005 0.0001" rgba="0.3 0.6 0.9 1"/>
    </body>
  </worldbody>
  <keyframe>
    <key name="grasp" qpos="0 0 0 0.210952919185 0.175794099321 0.140635279456 0 0.210950534054 0.175792111712 0.14063368937 0 0.210952919185 0.175794099321 0.140635279456 0 0 0.168572793193 0.140477327661 0.05 0 0.16 0.707106781187 0.707106781187 0 0"/>
  </keyframe>
</mujoco>
