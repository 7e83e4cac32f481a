"""The MJCF model of the 17-joint humanoid (a Gymnasium-style humanoid: ours, not a Safe
MAMuJoCo task; docs/tasks.md)."""

from __future__ import annotations

from simulator.models import document

HUMANOID_GEAR = {
    "abdomen_y": 100,
    "abdomen_z": 100,
    "abdomen_x": 100,
    "right_hip_x": 100,
    "right_hip_z": 100,
    "right_hip_y": 300,
    "right_knee": 200,
    "left_hip_x": 100,
    "left_hip_z": 100,
    "left_hip_y": 300,
    "left_knee": 200,
    "right_shoulder1": 25,
    "right_shoulder2": 25,
    "right_elbow": 25,
    "left_shoulder1": 25,
    "left_shoulder2": 25,
    "left_elbow": 25,
}
HUMANOID_JOINTS = tuple(HUMANOID_GEAR)


def _humanoid_leg(side: str, s: int) -> str:
    """One leg; ``s`` is +1 for the left and -1 for the right side."""
    return f"""
          <body name="{side}_thigh" pos="0 {0.1 * s} -0.04">
            <joint name="{side}_hip_x" axis="{-s} 0 0" range="-25 5" armature="0.01"
                   damping="5" stiffness="10"/>
            <joint name="{side}_hip_z" axis="0 0 {-s}" range="-60 35" armature="0.01"
                   damping="5" stiffness="10"/>
            <joint name="{side}_hip_y" axis="0 1 0" range="-110 20" armature="0.008"
                   damping="5" stiffness="20"/>
            <geom name="{side}_thigh1" type="capsule" fromto="0 0 0 0 {-0.01 * s} -.34"
                  size="0.06"/>
            <body name="{side}_shin" pos="0 {-0.01 * s} -0.403">
              <joint name="{side}_knee" axis="0 -1 0" pos="0 0 .02" range="-160 -2"
                     armature="0.006" stiffness="1"/>
              <geom name="{side}_shin1" type="capsule" fromto="0 0 0 0 0 -.3" size="0.049"/>
              <body name="{side}_foot" pos="0 0 -0.45">
                <geom name="{side}_foot" type="sphere" pos="0 0 0.1" size="0.075"/>
              </body>
            </body>
          </body>"""


def _humanoid_arm(side: str, s: int) -> str:
    lo, hi = (-85, 60) if s < 0 else (-60, 85)
    return f"""
      <body name="{side}_upper_arm" pos="0 {0.17 * s} 0.06">
        <joint name="{side}_shoulder1" axis="2 {-s} 1" range="{lo} {hi}" armature="0.0068"
               stiffness="1"/>
        <joint name="{side}_shoulder2" axis="0 {s} 1" range="{lo} {hi}" armature="0.0051"
               stiffness="1"/>
        <geom name="{side}_uarm1" type="capsule" fromto="0 0 0 .16 {0.16 * s} -.16"
              size="0.04 0.16"/>
        <body name="{side}_lower_arm" pos=".18 {0.18 * s} -.18">
          <joint name="{side}_elbow" axis="0 -1 {-s}" range="-90 50" armature="0.0028"
                 stiffness="0"/>
          <geom name="{side}_larm" type="capsule" fromto="0.01 {-0.01 * s} 0.01 .17 {-0.17 * s} .17"
                size="0.031"/>
          <geom name="{side}_hand" type="sphere" pos=".18 {-0.18 * s} .18" size="0.04"/>
        </body>
      </body>"""


def humanoid_xml() -> str:
    defaults = """
  <default>
    <joint type="hinge" armature="1" damping="1" limited="true"/>
    <geom conaffinity="1" condim="1" contype="1" margin="0.001" rgba="0.8 0.6 .4 1"/>
    <motor ctrllimited="true" ctrlrange="-.4 .4"/>
  </default>"""
    world = f"""
    <body name="torso" pos="0 0 1.4">
      <freejoint name="root"/>
      <geom name="torso1" type="capsule" fromto="0 -.07 0 0 .07 0" size="0.07"/>
      <geom name="head" type="sphere" pos="0 0 .19" size=".09"/>
      <geom name="uwaist" type="capsule" fromto="-.01 -.06 -.12 -.01 .06 -.12" size="0.06"/>
      <body name="lwaist" pos="-.01 0 -0.260" quat="1.000 0 -0.002 0">
        <geom name="lwaist" type="capsule" fromto="0 -.06 0 0 .06 0" size="0.06"/>
        <joint name="abdomen_z" axis="0 0 1" pos="0 0 0.065" range="-45 45" armature="0.02"
               damping="5" stiffness="20"/>
        <joint name="abdomen_y" axis="0 1 0" pos="0 0 0.065" range="-75 30" armature="0.02"
               damping="5" stiffness="10"/>
        <body name="pelvis" pos="0 0 -0.165" quat="1.000 0 -0.002 0">
          <joint name="abdomen_x" axis="1 0 0" pos="0 0 0.1" range="-35 35" armature="0.02"
                 damping="5" stiffness="10"/>
          <geom name="butt" type="capsule" fromto="-.02 -.07 0 -.02 .07 0" size="0.09"/>
          {_humanoid_leg("right", -1)}
          {_humanoid_leg("left", 1)}
        </body>
      </body>
      {_humanoid_arm("right", -1)}
      {_humanoid_arm("left", 1)}
    </body>"""
    tendons = "".join(
        f'<fixed name="{s}_hipknee"><joint joint="{s}_hip_y" coef="-1"/>'
        f'<joint joint="{s}_knee" coef="1"/></fixed>'
        for s in ("left", "right")
    )
    motors = "\n".join(
        f'<motor name="{j}" joint="{j}" gear="{g}"/>' for j, g in HUMANOID_GEAR.items()
    )
    return document(
        "humanoid",
        'timestep="0.003" integrator="RK4"',
        defaults,
        world,
        f"<tendon>{tendons}</tendon><actuator>{motors}</actuator>",
    )
