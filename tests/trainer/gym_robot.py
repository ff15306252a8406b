"""A robot of the user's own, registered with Gymnasium on import: `--env tests.trainer.gym_robot:Slider-v0`.

A ball on two slide joints with a motor on each, rewarded for moving right; its episode ends
early (terminated) when it leaves the table. Small enough to train a `tiny` run in seconds, and a
real MuJoCo model, so its pairs render from saved states like any built-in task's.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import gymnasium
import numpy as np
from gymnasium.envs.mujoco import MujocoEnv
from gymnasium.spaces import Box

XML = """<mujoco model="slider">
  <option timestep="0.01"/>
  <worldbody>
    <light pos="0 0 3"/>
    <geom name="table" type="plane" size="2 2 0.1" rgba="0.8 0.8 0.8 1"/>
    <body name="ball" pos="0 0 0.1">
      <joint name="x" type="slide" axis="1 0 0" damping="1"/>
      <joint name="y" type="slide" axis="0 1 0" damping="1"/>
      <geom name="ball" type="sphere" size="0.1" rgba="0.2 0.4 0.9 1" mass="1"/>
    </body>
    <camera name="top" pos="0 0 4" xyaxes="1 0 0 0 1 0"/>
  </worldbody>
  <actuator>
    <motor joint="x" gear="5" ctrlrange="-1 1"/>
    <motor joint="y" gear="5" ctrlrange="-1 1"/>
  </actuator>
</mujoco>
"""


class SliderEnv(MujocoEnv):
    metadata = {"render_modes": ["human", "rgb_array", "depth_array", "rgbd_tuple"], "render_fps": 20}

    def __init__(self, **kwargs) -> None:
        path = Path(tempfile.gettempdir()) / "rlhf-test-slider.xml"
        path.write_text(XML)
        super().__init__(
            str(path),
            frame_skip=5,
            observation_space=Box(-np.inf, np.inf, (4,), np.float64),
            default_camera_config={"distance": 4.0, "elevation": -90.0},
            **kwargs,
        )

    def step(self, action):
        before = self.data.qpos[0]
        self.do_simulation(action, self.frame_skip)
        reward = (self.data.qpos[0] - before) / self.dt
        terminated = bool(np.abs(self.data.qpos[:2]).max() > 1.8)  # off the table
        return self._get_obs(), float(reward), terminated, False, {}

    def reset_model(self):
        self.set_state(self.init_qpos + self.np_random.uniform(-0.1, 0.1, 2), self.init_qvel)
        return self._get_obs()

    def _get_obs(self):
        return np.concatenate([self.data.qpos, self.data.qvel])


gymnasium.register("Slider-v0", entry_point=SliderEnv, max_episode_steps=200)
