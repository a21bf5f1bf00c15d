"""Gymnasium's side of the parity check: the same trace `ptn trace` writes, from Python.

Makes the task with gymnasium.make (so its TimeLimit decides truncation), puts it in the exact
start state of --init, steps it through every row of --actions and writes one CSV row per step:
step, reward, terminated, truncated, then the observation. Floats are written with repr(),
the shortest text that reads back as the same float64.
"""

import argparse
import csv
import json
import sys
import warnings

import gymnasium as gym
import numpy as np


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--env", required=True)
    parser.add_argument("--init", required=True)
    parser.add_argument("--actions", required=True)
    parser.add_argument("--out", required=True)
    args = parser.parse_args()

    warnings.filterwarnings("ignore")  # v4 deprecation and float64-action notices
    env = gym.make(args.env)
    env.reset(seed=0)
    with open(args.init) as f:
        init = json.load(f)
    env.unwrapped.set_state(np.array(init["qpos"], dtype=np.float64), np.array(init["qvel"], dtype=np.float64))
    obs = env.unwrapped._get_obs()

    with open(args.actions) as f:
        actions = [
            np.array([float(x) for x in line.split(",")], dtype=np.float64)
            for line in f
            if line.strip() and not line.startswith("#")
        ]

    with open(args.out, "w", newline="") as f:
        out = csv.writer(f, lineterminator="\n")
        out.writerow(["step", "reward", "terminated", "truncated"] + [f"obs_{i}" for i in range(len(obs))])
        out.writerow(["0", "0.0", "false", "false"] + [repr(float(v)) for v in obs])
        for step, action in enumerate(actions, start=1):
            obs, reward, terminated, truncated, _ = env.step(action)
            out.writerow(
                [str(step), repr(float(reward)), str(bool(terminated)).lower(), str(bool(truncated)).lower()]
                + [repr(float(v)) for v in obs]
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
