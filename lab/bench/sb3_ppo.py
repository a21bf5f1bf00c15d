"""Stable-Baselines3 PPO on Hopper-v4 with the paper's PPO2 settings, timed.

Prints one JSON line: steps, seconds of model.learn(), torch threads, versions; writes every
training episode (the step it ended at, its undiscounted return and length, from the Monitor
wrapper under VecNormalize, so in the environment's own reward) to the CSV file given third.
Same hyperparameters as `ptn train --algo ppo`: n = 2048, M = 64, K = 10, Adam 3e-4 annealed
linearly to 0, gamma 0.99, GAE lambda 0.95, clip 0.2, gradient-norm clip 0.5, separate
3x128 tanh actor and critic without orthogonal initialisation, observations and rewards
normalised (VecNormalize, clip 10), one environment.
"""

import json
import sys
import time

import gymnasium
import stable_baselines3
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.vec_env import VecNormalize


class Episodes(BaseCallback):
    """Collects each finished episode as (step, return, length)."""

    def __init__(self) -> None:
        super().__init__()
        self.rows: list[tuple[int, float, int]] = []

    def _on_step(self) -> bool:
        for info in self.locals["infos"]:
            episode = info.get("episode")
            if episode is not None:
                self.rows.append((self.num_timesteps, float(episode["r"]), int(episode["l"])))
        return True


def main(steps: int, seed: int, episodes_csv: str) -> None:
    env = VecNormalize(make_vec_env("Hopper-v4", n_envs=1, seed=seed), clip_obs=10.0, gamma=0.99)
    model = PPO(
        "MlpPolicy",
        env,
        n_steps=2048,
        batch_size=64,
        n_epochs=10,
        learning_rate=lambda progress: 3e-4 * progress,
        gamma=0.99,
        gae_lambda=0.95,
        clip_range=0.2,
        ent_coef=0.0,
        vf_coef=0.5,
        max_grad_norm=0.5,
        policy_kwargs=dict(
            net_arch=dict(pi=[128, 128, 128], vf=[128, 128, 128]),
            activation_fn=torch.nn.Tanh,
            ortho_init=False,
        ),
        device="cpu",
        seed=seed,
        verbose=0,
    )
    # A logger with no outputs: SB3's default one makes an empty folder in /tmp every run.
    model.set_logger(Logger(folder=None, output_formats=[]))
    episodes = Episodes()
    start = time.perf_counter()
    model.learn(total_timesteps=steps, callback=episodes)
    seconds = time.perf_counter() - start
    with open(episodes_csv, "w") as f:
        f.write("step,return,length\n")
        for step, ret, length in episodes.rows:
            f.write(f"{step},{ret!r},{length}\n")
    print(
        json.dumps(
            {
                "steps": int(model.num_timesteps),
                "learn_seconds": seconds,
                "torch_threads": torch.get_num_threads(),
                "stable_baselines3": stable_baselines3.__version__,
                "torch": torch.__version__,
                "gymnasium": gymnasium.__version__,
            }
        )
    )


if __name__ == "__main__":
    main(int(sys.argv[1]), int(sys.argv[2]), sys.argv[3])
