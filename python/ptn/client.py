"""A client of the evaluator (``ptn evaluator``) over gRPC.

The stubs are generated from the project's ``proto/ptn.proto`` by stock grpcio-tools at first
use (the file next to this package in a checkout, or the one ``PTN_PROTO`` names), so they
always match the server's contract::

    from ptn.client import EvaluatorClient
    client = EvaluatorClient("127.0.0.1:50052")               # plain text on loopback
    client = EvaluatorClient("evaluator:50052", ca="ca.pem", token="…")   # TLS with the token
    actions = client.act(observations, policy="tree", depth=2, branches=5)
    print(client.evaluate("Hopper-v4", episodes=5, policy="mean").mean_return)
"""

import importlib
import os
import pathlib
import sys
import tempfile

import grpc
import numpy as np

_stubs = None


def _proto_path() -> pathlib.Path:
    path = pathlib.Path(os.environ.get("PTN_PROTO") or pathlib.Path(__file__).resolve().parents[2] / "proto" / "ptn.proto")
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no ptn.proto; set PTN_PROTO to the project's proto/ptn.proto")
    return path


def stubs():
    """(ptn_pb2, ptn_pb2_grpc), generated from ptn.proto once per process."""
    global _stubs
    if _stubs is None:
        from grpc_tools import protoc

        proto = _proto_path()
        # Imported modules stay loaded, so the generated files need not outlive the import.
        with tempfile.TemporaryDirectory(prefix="ptn-stubs-") as out:
            code = protoc.main(
                ["grpc_tools.protoc", f"-I{proto.parent}", f"--python_out={out}", f"--grpc_python_out={out}", str(proto)]
            )
            if code != 0:
                raise RuntimeError(f"grpc_tools.protoc failed on {proto} (exit {code})")
            sys.path.insert(0, out)
            try:
                _stubs = (importlib.import_module("ptn_pb2"), importlib.import_module("ptn_pb2_grpc"))
            finally:
                sys.path.remove(out)
    return _stubs


def matrix(values) -> object:
    """A ptn.v1.Matrix of rows in the byte form (the fast path): float64 stays float64,
    anything else is sent as float32."""
    pb, _ = stubs()
    x = np.asarray(values)
    if x.dtype != np.float64:
        x = x.astype(np.float32)
    if x.ndim == 1:
        x = x[None, :]
    if x.dtype == np.float64:
        return pb.Matrix(rows=x.shape[0], cols=x.shape[1], dtype=pb.DTYPE_F64, data=x.astype("<f8").tobytes())
    return pb.Matrix(rows=x.shape[0], cols=x.shape[1], dtype=pb.DTYPE_F32, data=x.astype("<f4").tobytes())


def array(m) -> np.ndarray:
    """A Matrix (byte or plain form) as a [rows, cols] numpy array."""
    pb, _ = stubs()
    if m.values:
        return np.asarray(m.values, dtype=np.float64).reshape(m.rows, m.cols)
    dtype = "<f8" if m.dtype == pb.DTYPE_F64 else "<f4"
    return np.frombuffer(m.data, dtype=dtype).reshape(m.rows, m.cols)


class EvaluatorClient:
    """Calls Act, Evaluate and Status. `ca` (a PEM file) switches to TLS; `token` is the
    evaluator's shared token (``--token-file``), sent as ``authorization: Bearer …``."""

    def __init__(self, addr: str, ca=None, token=None, domain=None, timeout: float = 30.0):
        pb, pb_grpc = stubs()
        self._pb = pb
        if ca is not None:
            options = [("grpc.ssl_target_name_override", domain)] if domain else []
            credentials = grpc.ssl_channel_credentials(root_certificates=pathlib.Path(ca).read_bytes())
            self._channel = grpc.secure_channel(addr, credentials, options=options)
        else:
            self._channel = grpc.insecure_channel(addr)
        self._stub = pb_grpc.EvaluatorStub(self._channel)
        self._metadata = [("authorization", f"Bearer {token}")] if token else []
        self._timeout = timeout

    def close(self):
        self._channel.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def _policy(self, policy: str, depth: int, branches: int, backup: str, lam: float):
        pb = self._pb
        if policy == "mean":
            return pb.Policy(mean=pb.Empty())
        if policy == "sample":
            return pb.Policy(sample=pb.Empty())
        if policy == "tree":
            backups = {"pi-q": pb.BACKUP_PI_Q, "q": pb.BACKUP_Q}
            if backup not in backups:
                raise ValueError(f"backup must be one of {sorted(backups)}, got {backup!r}")
            # `lambda` is a Python keyword: the field is set by name.
            return pb.Policy(tree=pb.TreeParams(depth=depth, branches=branches, backup=backups[backup], **{"lambda": lam}))
        raise ValueError(f"policy must be mean, sample or tree, got {policy!r}")

    def act(self, observations, policy="mean", depth=2, branches=5, backup="pi-q", lam=0.95, seed=0) -> np.ndarray:
        """Actions for raw observations ([obs_dim] or [rows, obs_dim]), as [rows, act_dim]."""
        pb = self._pb
        request = pb.ActRequest(
            protocol=pb.PROTOCOL_V1,
            observations=matrix(observations),
            policy=self._policy(policy, depth, branches, backup, lam),
            seed=seed,
        )
        reply = self._stub.Act(request, metadata=self._metadata, timeout=self._timeout)
        return array(reply.actions)

    def evaluate(self, task: str, episodes=5, policy="mean", depth=2, branches=5, backup="pi-q", lam=0.95, seed=0,
                 on_episode=None):
        """Runs `episodes` fresh episodes on the server and returns the EvaluateSummary;
        `on_episode(done, total, episode)` is called as each one finishes."""
        pb = self._pb
        request = pb.EvaluateRequest(
            protocol=pb.PROTOCOL_V1,
            task=task,
            episodes=episodes,
            policy=self._policy(policy, depth, branches, backup, lam),
            seed=seed,
        )
        for progress in self._stub.Evaluate(request, metadata=self._metadata, timeout=self._timeout):
            if progress.HasField("episode") and on_episode is not None:
                on_episode(progress.episodes_done, progress.episodes_total, progress.episode)
            if progress.HasField("summary"):
                return progress.summary
        raise RuntimeError("the evaluation ended without a summary")

    def status(self):
        pb = self._pb
        return self._stub.Status(pb.StatusRequest(protocol=pb.PROTOCOL_V1), metadata=self._metadata, timeout=self._timeout)
