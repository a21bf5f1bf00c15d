"""A client of the evaluator written the way a Python user would: stubs generated from
proto/ptn.proto with stock grpcio-tools, the service discovered by reflection (grpcio-reflection
speaks v1alpha), then Act called over TLS with the shared token.

    python evaluator_client.py --addr 127.0.0.1:50052 --ca ca.pem --token-file token \
        --obs-dim 17

Prints one JSON line: the services reflection listed, the action shape and values.
"""

import argparse
import json
import pathlib
import struct
import sys
import tempfile

import grpc
from grpc_reflection.v1alpha.proto_reflection_descriptor_database import (
    ProtoReflectionDescriptorDatabase,
)
from grpc_tools import protoc


def stubs(proto: pathlib.Path, out: pathlib.Path):
    """Generates ptn_pb2 and ptn_pb2_grpc from the .proto and imports them."""
    code = protoc.main(
        [
            "grpc_tools.protoc",
            f"-I{proto.parent}",
            f"--python_out={out}",
            f"--grpc_python_out={out}",
            str(proto),
        ]
    )
    if code != 0:
        sys.exit(f"protoc failed on {proto} ({code})")
    sys.path.insert(0, str(out))
    import ptn_pb2
    import ptn_pb2_grpc

    return ptn_pb2, ptn_pb2_grpc


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--addr", required=True)
    parser.add_argument("--ca", required=True, help="PEM CA that signed the server's certificate")
    parser.add_argument("--token-file", required=True)
    parser.add_argument("--obs-dim", type=int, required=True)
    parser.add_argument("--proto", default=str(pathlib.Path(__file__).parents[2] / "proto" / "ptn.proto"))
    args = parser.parse_args()

    token = pathlib.Path(args.token_file).read_text().strip()
    credentials = grpc.ssl_channel_credentials(root_certificates=pathlib.Path(args.ca).read_bytes())
    channel = grpc.secure_channel(args.addr, credentials)
    grpc.channel_ready_future(channel).result(timeout=10)

    services = sorted(ProtoReflectionDescriptorDatabase(channel).get_services())
    if "ptn.v1.Evaluator" not in services:
        sys.exit(f"reflection lists no ptn.v1.Evaluator: {services}")

    with tempfile.TemporaryDirectory() as out:
        pb, pb_grpc = stubs(pathlib.Path(args.proto), pathlib.Path(out))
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
    print(
        json.dumps(
            {
                "services": services,
                "rows": actions.rows,
                "cols": actions.cols,
                "actions": values,
                "weights_version": reply.weights_version,
            }
        )
    )


if __name__ == "__main__":
    main()
