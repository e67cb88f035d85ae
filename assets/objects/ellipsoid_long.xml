<!-- Object "ellipsoid_long": one free body, geom "object" (written by scripts/make_scenes.py). -->
<mujoco model="ellipsoid_long">
  <compiler angle="degree"/>
  <worldbody>
    <body name="object" pos="0 0 0" euler="0 0 0">
      <freejoint name="object_free"/>
      <geom name="object" type="ellipsoid" size="0.028 0.07 0.04" mass="0.2" condim="3" friction="1 0.005 0.0001" rgba="0.3 0.6 0.9 1"/>
    </body>
  </worldbody>
</mujoco>
