"""Recording an episode (common.agent.evaluate.fly) and writing it as a video, as mac sim / eval / experiment do."""

import gymnasium as gym
import imageio.v2 as imageio
import numpy as np

import common.sim  # noqa: F401  (selects EGL before mujoco loads)
from common.agent.evaluate import fly, write_video
from common.sim.env import SqueezeDroneEnv
from common.sim.scripted import ScriptedPilot


def test_fly_records_every_kth_frame_and_stops_at_the_step_limit(tmp_path):
    env = SqueezeDroneEnv(render_mode="rgb_array")
    pilot = ScriptedPilot(env, squeeze=True)
    flight = fly(env, pilot.act, seed=3, frame_every=4, max_steps=30)
    assert flight.steps == 30
    assert len(flight.frames) == 1 + 30 // 4  # the reset frame, then every 4th step
    assert flight.frames[0].shape[2] == 3 and not np.array_equal(flight.frames[0], flight.frames[-1])  # it moved
    assert "outcome" in flight.info and np.isfinite(flight.ret)
    gif, mp4 = tmp_path / "f.gif", tmp_path / "f.mp4"
    write_video(gif, flight.frames, shrink=2)
    write_video(mp4, flight.frames)
    back = imageio.mimread(gif)
    assert len(back) == len(flight.frames)
    assert back[0].shape[:2] == tuple((s + 1) // 2 for s in flight.frames[0].shape[:2])
    assert mp4.stat().st_size > 1000
    env.close()


def test_fly_without_frames_runs_to_the_end_of_the_episode():
    env = gym.make("mac/SqueezeDrone-v0", max_episode_steps=50)
    flight = fly(env, lambda obs: np.zeros(5, np.float32), seed=0, frame_every=0)
    assert flight.frames == [] and flight.steps <= 50
    assert flight.info["outcome"] is not None or flight.steps == 50  # ended, or hit the time limit
    env.close()
