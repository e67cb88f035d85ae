<!-- Object "box": one free body, geom "object" (written by scripts/make_scenes.py). -->
<mujoco model="box">
  <compiler angle="degree"/>
  <worldbody>
    <body name="object" pos="0 0 0" euler="0 0 0">
      <freejoint name="object_free"/>
      <geom name="object" type="box" size="0.024 0.024 0.024" mass="0.12" condim="3" friction="1 0.005 0.0001" rgba="0.3 0.6 0.9 1"/>
    </body>
  </worldbody>
</mujoco>
