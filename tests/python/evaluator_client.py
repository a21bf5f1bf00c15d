"""A client of the evaluator written the way a Python user would: stubs generated from
proto/ptn.proto with stock grpcio-tools (by the package in python/, on PYTHONPATH), the service discovered by reflection (grpcio-reflection
speaks v1alpha), then Act called over TLS with the shared token: once with the byte form of the
arrays, once from a JSON request with plain numbers (as grpcurl sends), answered in plain
numbers too.

    python evaluator_client.py --addr 127.0.0.1:50052 --ca ca.pem --token-file token \
        --obs-dim 17

Prints one JSON line: the services reflection listed, the action shape and values, and the
actions of the JSON request.
"""

import argparse
import json
import pathlib
import struct
import sys

import grpc
from google.protobuf import json_format
from grpc_reflection.v1alpha.proto_reflection_descriptor_database import (
    ProtoReflectionDescriptorDatabase,
)

from ptn.client import stubs


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--addr", required=True)
    parser.add_argument("--ca", required=True, help="PEM CA that signed the server's certificate")
    parser.add_argument("--token-file", required=True)
    parser.add_argument("--obs-dim", type=int, required=True)
    args = parser.parse_args()

    token = pathlib.Path(args.token_file).read_text().strip()
    credentials = grpc.ssl_channel_credentials(root_certificates=pathlib.Path(args.ca).read_bytes())
    channel = grpc.secure_channel(args.addr, credentials)
    grpc.channel_ready_future(channel).result(timeout=10)

    services = sorted(ProtoReflectionDescriptorDatabase(channel).get_services())
    if "ptn.v1.Evaluator" not in services:
        sys.exit(f"reflection lists no ptn.v1.Evaluator: {services}")

    pb, pb_grpc = stubs()
    evaluator = pb_grpc.EvaluatorStub(channel)
    observation = [0.01 * i for i in range(args.obs_dim)]
    request = pb.ActRequest(
        protocol=pb.PROTOCOL_V1,
        observations=pb.Matrix(
            rows=1,
            cols=args.obs_dim,
            dtype=pb.DTYPE_F32,
            data=struct.pack(f"<{args.obs_dim}f", *observation),
        ),
        policy=pb.Policy(
            # `lambda` is a Python keyword: the field is set by name.
            tree=pb.TreeParams(depth=2, branches=5, backup=pb.BACKUP_PI_Q, **{"lambda": 0.95})
        ),
        seed=3,
    )
    metadata = [("authorization", f"Bearer {token}")]
    try:
        evaluator.Act(request, timeout=10)
        sys.exit("Act without the token was answered")
    except grpc.RpcError as err:
        if err.code() != grpc.StatusCode.UNAUTHENTICATED:
            sys.exit(f"Act without the token: {err.code()} (expected UNAUTHENTICATED)")
    reply = evaluator.Act(request, metadata=metadata, timeout=10)
    actions = reply.actions
    values = struct.unpack(f"<{actions.rows * actions.cols}f", actions.data)

    # The same request as JSON with plain numbers, the reply asked for in plain numbers.
    text = json.dumps(
        {
            "protocol": "PROTOCOL_V1",
            "observations": {"rows": 1, "cols": args.obs_dim, "values": observation},
            "policy": {"tree": {"depth": 2, "branches": 5, "lambda": 0.95, "backup": "BACKUP_PI_Q"}},
            "seed": "3",
            "plainValues": True,
        }
    )
    plain = evaluator.Act(json_format.Parse(text, pb.ActRequest()), metadata=metadata, timeout=10)
    answer = json.loads(json_format.MessageToJson(plain))
    if answer["actions"].get("data"):
        sys.exit(f"asked for plain values, got bytes: {answer}")
    print(
        json.dumps(
            {
                "services": services,
                "rows": actions.rows,
                "cols": actions.cols,
                "actions": values,
                "weights_version": reply.weights_version,
                "json_actions": answer["actions"]["values"],
            }
        )
    )


if __name__ == "__main__":
    main()
