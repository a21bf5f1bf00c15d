"""Runs a trained policy in Gymnasium's own MuJoCo task, with numpy and no ptn binary.

    pip install -e 'python[gymnasium]'
    python python/examples/run_in_gymnasium.py results/reproduce/zoo/Walker2d-v4-ptn-s0.safetensors
    python python/examples/run_in_gymnasium.py runs/<run> --episodes 3 --policy sample --render human
"""

import argparse

import gymnasium as gym
import numpy as np

from ptn import Policy


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("weights", help="a zoo entry, checkpoint or run folder")
    parser.add_argument("--episodes", type=int, default=5)
    parser.add_argument("--policy", choices=["mean", "sample"], default="mean")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--render", choices=["human", "rgb_array"], default=None)
    args = parser.parse_args()

    policy = Policy.load(args.weights)
    env = gym.make(policy.env, render_mode=args.render)
    rng = np.random.default_rng(args.seed)
    returns = []
    for episode in range(args.episodes):
        obs, _ = env.reset(seed=args.seed + episode)
        total, steps, done = 0.0, 0, False
        while not done:
            action = policy.mean(obs) if args.policy == "mean" else policy.sample(obs, rng)
            obs, reward, terminated, truncated, _ = env.step(action)
            total += float(reward)
            steps += 1
            done = terminated or truncated
        returns.append(total)
        print(f"episode {episode + 1}: return {total:.1f} in {steps} steps")
    print(f"{policy.env} {policy.algo} {args.policy}: mean return {np.mean(returns):.1f} ± {np.std(returns):.1f} over {len(returns)} episodes")


if __name__ == "__main__":
    main()
