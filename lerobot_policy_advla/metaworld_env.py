"""`--env.type=advla_metaworld`: LeRobot's MetaWorld env with `--env.episode_length` honoured.

LeRobot 0.6.1's `MetaworldEnv` hard-codes `_max_episode_steps = 500` (its `episode_length` field is read by
nothing), so on a CPU every failed evaluation episode costs 500 rendered steps (about 2 minutes on 2 cores).
This config is LeRobot's own (`lerobot.envs.configs.MetaworldEnv`: same features, same renderer, same task
descriptions, same success signal) with one change: the rollout stops after `episode_length` steps. The scripted
experts finish MetaWorld's easy tasks in 60-80 steps, so a cap of 150-300 keeps their successes and cuts the
cost of a failure 2-3x. With the default (500) it is exactly LeRobot's env.

    lerobot-eval --policy.path=... --env.type=advla_metaworld --env.task=button-press-topdown-v3 \\
        --env.episode_length=200 --eval.n_episodes=10

Numbers taken with a cap below 500 are not comparable with published MetaWorld success rates (a policy that
succeeds late counts as a failure); the demo report says which cap it used.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from lerobot.envs.configs import EnvConfig, MetaworldEnv, _make_vec_env_cls

METAWORLD_MAX_STEPS = 500  # MetaWorld MT1's max_path_length: the env itself truncates there


def capped(factory: Callable[[], Any], max_steps: int) -> Callable[[], Any]:
    """A factory whose env reports `max_steps` as `_max_episode_steps` (what lerobot-eval's rollout loop reads)."""

    def make():
        env = factory()
        env._max_episode_steps = max_steps
        return env

    return make


@EnvConfig.register_subclass("advla_metaworld")
@dataclass
class CappedMetaworldEnv(MetaworldEnv):
    """LeRobot's MetaWorld config; `episode_length` (1..500) caps every evaluation episode."""

    task: str = "button-press-topdown-v3"
    episode_length: int = METAWORLD_MAX_STEPS

    def __post_init__(self):
        super().__post_init__()
        if not 1 <= self.episode_length <= METAWORLD_MAX_STEPS:
            raise ValueError(
                f"--env.episode_length must be in [1, {METAWORLD_MAX_STEPS}] (MetaWorld truncates every episode at "
                f"{METAWORLD_MAX_STEPS} steps). Got {self.episode_length}."
            )

    def create_envs(self, n_envs: int, use_async_envs: bool = False):
        from lerobot.envs.metaworld import create_metaworld_envs

        vec_cls = _make_vec_env_cls(use_async_envs, n_envs)

        def env_cls(fns: Sequence[Callable[[], Any]]):
            return vec_cls([capped(fn, self.episode_length) for fn in fns])

        return create_metaworld_envs(task=self.task, n_envs=n_envs, gym_kwargs=self.gym_kwargs, env_cls=env_cls)
