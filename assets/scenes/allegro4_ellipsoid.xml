<!-- Grasp scene "allegro4_ellipsoid" (written by scripts/make_scenes.py): hand allegro4.xml, object "ellipsoid_long",
     keyframe "grasp" with the tips index_tip, middle_tip, ring_tip, thumb_tip touching the object. -->
<mujoco model="allegro4_ellipsoid">
  <include file="../hands/allegro4.xml"/>
  <worldbody>
    <body name="object" pos="0.05 0 0.16" euler="0 0 0">
      <freejoint name="object_free"/>
      <geom name="object" type="ellipsoid" size="0.028 0.07 0.04" mass="0.2" condim="3" friction="1 0.005 0.0001" rgba="0.3 0.6 0.9 1"/>
    </body>
  </worldbody>
  <keyframe>
    <key name="grasp" qpos="0 0 0.0178053553719 0.213664264463 0.178053553719 0.142442842976 0 0.163474245604 0.136228538003 0.108982830403 -0.0178053553719 0.213664264463 0.178053553719 0.142442842976 0.0279037275904 0 0.167422365542 0.139518637952 0.05 0 0.16 1 0 0 0"/>
  </keyframe>
</mujoco>
