"""The Python package (python/) beside a served policy: the numpy mean action of the weights the
evaluator serves, and the evaluator's own answer through the package's gRPC client.

    PYTHONPATH=python python package_check.py --weights W --observations obs.json --addr 127.0.0.1:50052

Prints one JSON object: {"numpy": [[...]], "client": [[...]], "env": ..., "algo": ...}.
"""

import argparse
import json

from ptn import Policy
from ptn.client import EvaluatorClient


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--weights", required=True)
    parser.add_argument("--observations", required=True, help="JSON file of [rows][obs_dim] raw observations")
    parser.add_argument("--addr", required=True)
    args = parser.parse_args()

    with open(args.observations) as f:
        observations = json.load(f)
    policy = Policy.load(args.weights)
    with EvaluatorClient(args.addr) as client:
        served = client.act(observations, policy="mean")
    print(
        json.dumps(
            {
                "env": policy.env,
                "algo": policy.algo,
                "numpy": policy.mean(observations).tolist(),
                "client": served.tolist(),
            }
        )
    )


if __name__ == "__main__":
    main()
