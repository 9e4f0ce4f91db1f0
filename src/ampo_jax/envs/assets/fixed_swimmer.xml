<!-- The fixed swimmer of the MBBL benchmark (Wang et al. 2019), as used by AMPO, written for MJX.
     Three capsule segments of length 1 (front x in [0.5, 1.5], middle [-0.5, 0.5], back [-1.5, -0.5]);
     the root joints (two planar sliders and a hinge) sit at x = 0, the middle of the chain, and the site
     "tip" marks the front end of the first segment, whose x velocity is the reward. A viscous medium
     (density 4000, viscosity 0.1), RK4 with a 0.01 s timestep (4 frames per env step), two actuated hinges
     with gear 150. No contacts: Gym's swimmer used collision="predefined" with no pairs, which modern
     MuJoCo expresses with contype = conaffinity = 0. -->
<mujoco model="fixed_swimmer">
  <compiler angle="radian" inertiafromgeom="true" autolimits="true"/>
  <option density="4000" integrator="RK4" timestep="0.01" viscosity="0.1"/>
  <default>
    <geom contype="0" conaffinity="0" condim="1" rgba="0.8 0.6 0.4 1"/>
    <joint armature="0.1"/>
  </default>
  <worldbody>
    <light cutoff="100" diffuse="1 1 1" dir="0 0 -1.3" directional="true" exponent="1" pos="0 0 1.3" specular=".1 .1 .1"/>
    <geom name="floor" pos="0 0 -0.1" rgba="0.8 0.9 0.8 1" size="40 40 0.1" type="plane"/>
    <body name="front" pos="0 0 0">
      <joint axis="1 0 0" name="slider1" pos="0 0 0" type="slide"/>
      <joint axis="0 1 0" name="slider2" pos="0 0 0" type="slide"/>
      <joint axis="0 0 1" name="root" pos="0 0 0" type="hinge"/>
      <geom density="1000" fromto="1.5 0 0 0.5 0 0" size="0.1" type="capsule"/>
      <site name="tip" pos="1.5 0 0" size="0.02"/>
      <body name="middle" pos="0.5 0 0">
        <joint axis="0 0 1" name="hinge1" pos="0 0 0" range="-1.745329 1.745329" type="hinge"/>
        <geom density="1000" fromto="0 0 0 -1 0 0" size="0.1" type="capsule"/>
        <body name="back" pos="-1 0 0">
          <joint axis="0 0 1" name="hinge2" pos="0 0 0" range="-1.745329 1.745329" type="hinge"/>
          <geom density="1000" fromto="0 0 0 -1 0 0" size="0.1" type="capsule"/>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor ctrlrange="-1 1" gear="150" joint="hinge1"/>
    <motor ctrlrange="-1 1" gear="150" joint="hinge2"/>
  </actuator>
</mujoco>
