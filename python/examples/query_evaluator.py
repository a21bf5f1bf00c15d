"""Asks a served policy (``ptn evaluator``) for actions and for an evaluation over gRPC.

    pip install -e 'python[grpc]'
    ptn evaluator --weights results/reproduce/zoo/Walker2d-v4-ptn-s0.safetensors &
    python python/examples/query_evaluator.py 127.0.0.1:50052
    python python/examples/query_evaluator.py evaluator:50052 --ca deploy/secrets/ptn_ca --token-file deploy/secrets/ptn_token
"""

import argparse
import pathlib

import numpy as np

from ptn.client import EvaluatorClient


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("addr", help="host:port of the evaluator")
    parser.add_argument("--ca", help="PEM CA of the server's certificate (TLS)")
    parser.add_argument("--token-file", help="the evaluator's shared token")
    parser.add_argument("--episodes", type=int, default=2)
    args = parser.parse_args()

    token = pathlib.Path(args.token_file).read_text().strip() if args.token_file else None
    with EvaluatorClient(args.addr, ca=args.ca, token=token) as client:
        status = client.status()
        print(f"serving {status.task} ({status.algo}), weights version {status.weights_version}")
        obs_dim = status.obs_dim
        observations = np.random.default_rng(0).normal(size=(4, obs_dim))
        print("mean actions:\n", client.act(observations, policy="mean"))
        if status.can_plan:  # PTN and PPN weights; PPO has no model to plan with
            print("tree actions (d 2, b 5):\n", client.act(observations, policy="tree", depth=2, branches=5))
        summary = client.evaluate(
            status.task,
            episodes=args.episodes,
            policy="mean",
            on_episode=lambda done, total, e: print(f"episode {done}/{total}: return {e.total_reward:.1f}"),
        )
        print(f"mean policy: mean return {summary.mean_return:.1f} ± {summary.std_return:.1f} over {len(summary.returns)} episodes")


if __name__ == "__main__":
    main()
