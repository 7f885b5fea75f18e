"""Gymnasium ids, registered in a loop so tests can cover every one (``keto.ENV_IDS``)."""

from __future__ import annotations

import gymnasium as gym

TASK_IDS = {"hammer": "Hammer", "push": "Push", "reach": "Reach", "pull": "Pull"}
ENV_IDS: tuple[str, ...] = tuple(f"keto/{name}-v0" for name in TASK_IDS.values())


def register_envs() -> None:
    for task, name in TASK_IDS.items():
        env_id = f"keto/{name}-v0"
        if env_id not in gym.registry:
            # one step per episode: no time limit wrapper is needed
            gym.register(env_id, entry_point="keto.env:KetoEnv", kwargs={"task": task}, max_episode_steps=None,
                         disable_env_checker=True)
