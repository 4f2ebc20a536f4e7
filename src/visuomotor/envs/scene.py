"""MJCF of the ``compound-push`` scene, built from the task and arm geometry.

Shadows and reflections are off by construction (``castshadow="false"``, no reflectance, shadow map
size 0): with MuJoCo's default shadow map, CPU rendering drops from ~900 to ~33 frames/s.
"""

from __future__ import annotations

from visuomotor.envs.geometry import DEFAULT_ARM, DEFAULT_TASK, JOINT_NAMES, ArmGeometry, TaskGeometry

BLOCK_RGBA = (0.85, 0.12, 0.10, 1.0)
TABLE_RGBA = (0.78, 0.74, 0.66, 1.0)


def build_scene_xml(task: TaskGeometry = DEFAULT_TASK, arm: ArmGeometry = DEFAULT_ARM) -> str:
    """Return the MJCF string of the scene: table, 5-joint arm with a paddle, block, goal, camera."""
    b = task.block_half
    gx, gy0 = task.goal_half_x, task.goal_min_y
    goal_len = 0.06
    ph, phh = arm.paddle_half, arm.paddle_half_height
    actuators = "\n".join(
        f'    <position name="{name}" joint="{name}" kp="300" dampratio="1" ctrlrange="{lo} {hi}" ctrllimited="true"/>'
        for name, lo, hi in zip(JOINT_NAMES, arm.lower, arm.upper, strict=True)
    )
    ranges = dict(zip(JOINT_NAMES, zip(arm.lower, arm.upper, strict=True), strict=True))

    def jr(name: str) -> str:
        lo, hi = ranges[name]
        return f'range="{lo} {hi}" limited="true"'

    return f"""
<mujoco model="compound_push">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{task.physics_dt}" integrator="implicitfast" gravity="0 0 -9.81"/>
  <visual>
    <quality shadowsize="0" offsamples="0"/>
    <headlight ambient="0.3 0.3 0.3" diffuse="0.3 0.3 0.3" specular="0 0 0"/>
    <global offwidth="256" offheight="256"/>
  </visual>
  <default>
    <joint armature="0.01" damping="0.5"/>
    <geom solref="0.004 1" solimp="0.95 0.99 0.001" friction="0.5 0.005 0.0001"/>
    <default class="visual">
      <geom contype="0" conaffinity="0" group="1"/>
    </default>
  </default>
  <asset>
    <material name="table" rgba="{" ".join(map(str, TABLE_RGBA))}" reflectance="0" specular="0"/>
    <material name="arm" rgba="0.30 0.36 0.48 1" reflectance="0" specular="0.1"/>
    <material name="paddle" rgba="0.95 0.95 0.95 1" reflectance="0" specular="0"/>
    <material name="block" rgba="{" ".join(map(str, BLOCK_RGBA))}" reflectance="0" specular="0"/>
    <material name="goal" rgba="0.20 0.70 0.25 1" reflectance="0" specular="0"/>
  </asset>
  <worldbody>
    <light name="sun" directional="true" pos="0 0 1" dir="0 0 -1" castshadow="false"
           diffuse="0.35 0.35 0.35" specular="0 0 0"/>
    <camera name="top" mode="fixed" pos="0 {task.camera_y} {task.camera_height}" xyaxes="1 0 0 0 1 0"
            fovy="{task.camera_fovy}"/>
    <geom name="table" type="box" pos="0 0 -0.02" size="0.4 0.4 0.02" material="table"/>
    <geom name="goal" class="visual" type="box" pos="0 {gy0 + goal_len / 2} 0.0004"
          size="{gx + b} {goal_len / 2 + b} 0.0004" material="goal"/>
    <body name="block" pos="0 0 {b}">
      <freejoint name="block"/>
      <geom name="block" type="box" size="{b} {b} {b}" mass="0.1" material="block" friction="0.4 0.005 0.0001"/>
    </body>
    <body name="distractor" mocap="true" pos="0.3 0.3 0">
      <geom name="distractor_box" class="visual" type="box" size="0.015 0.015 0.015" rgba="0 0 0 0"/>
      <geom name="distractor_cylinder" class="visual" type="cylinder" size="0.015 0.015" rgba="0 0 0 0"/>
      <geom name="distractor_sphere" class="visual" type="sphere" size="0.016" rgba="0 0 0 0"/>
    </body>
    <body name="arm_base" pos="0 {arm.base_y} 0">
      <geom class="visual" type="cylinder" size="0.035 {arm.shoulder_height / 2}"
            pos="0 0 {arm.shoulder_height / 2}" material="arm"/>
      <body name="turret" pos="0 0 {arm.shoulder_height}" gravcomp="1">
        <joint name="yaw" axis="0 0 1" {jr("yaw")}/>
        <geom class="visual" type="sphere" size="0.025" material="arm"/>
        <body name="upper_arm" gravcomp="1">
          <joint name="shoulder" axis="1 0 0" {jr("shoulder")}/>
          <geom class="visual" type="capsule" fromto="0 0 0 0 {arm.upper_arm} 0" size="0.014" material="arm"/>
          <body name="forearm" pos="0 {arm.upper_arm} 0" gravcomp="1">
            <joint name="elbow" axis="1 0 0" {jr("elbow")}/>
            <geom class="visual" type="capsule" fromto="0 0 0 0 {arm.forearm} 0" size="0.012" material="arm"/>
            <body name="wrist" pos="0 {arm.forearm} 0" gravcomp="1">
              <joint name="wrist_pitch" axis="1 0 0" {jr("wrist_pitch")}/>
              <geom class="visual" type="capsule" fromto="0 0 0 0 {arm.wrist_link - phh} 0" size="0.008"
                    material="arm"/>
              <body name="paddle" pos="0 {arm.wrist_link} 0" gravcomp="1">
                <joint name="wrist_roll" axis="0 1 0" {jr("wrist_roll")}/>
                <geom name="paddle" type="box" size="{ph} {phh} {ph}" mass="0.05" material="paddle"
                      friction="0.3 0.005 0.0001"/>
                <site name="tip" size="0.002"/>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
{actuators}
  </actuator>
</mujoco>
"""
