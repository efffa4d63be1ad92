"""Closed-loop tasks on HPT-sim: a parallel gripper with two tactile fingertips (paper Q4).

  env          `make(task, num_envs)`: the batched environment, reset(seeds) / step(actions)
  gripper      the robot: actions, wrist and finger servos, the finger flexure
  grasp        batched contact mechanics: Winkler depth, brush friction, load balance, wrench
  fingertips   a registry sensor on a fingertip: its pad and its in-loop renderer
  tasks        lift (grasp without slip or crush) and align (peg insertion), their experts
  demos        expert demonstrations: record_demos, save_demos, load_demos
  rollout      controllers over many seeded episodes, outcome counts and timing
  baselines    blind controllers: the expert's mean actions open loop, a fixed grip

`python -m data_pipelines.envs` measures success rates and records demonstrations.

Imports `htt_jax` (the sensor registry) and `data_pipelines.sim` (the dataset's physics and
sensor models), never `experiments` or `benchmarks`.
"""

from data_pipelines.envs.demos import DemoFileError, load_demos, record_demos, save_demos
from data_pipelines.envs.env import DEFAULT_FINGERTIPS, EnvSpec, GripperEnv, make
from data_pipelines.envs.tasks import OUTCOMES, TASKS

__all__ = ["DEFAULT_FINGERTIPS", "DemoFileError", "EnvSpec", "GripperEnv", "OUTCOMES", "TASKS", "load_demos",
           "make", "record_demos", "save_demos"]
