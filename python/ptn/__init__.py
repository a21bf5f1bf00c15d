"""Trained PTN, PPN and PPO policies from Python.

* ``ptn.Policy.load(path)`` reads a run folder, a checkpoint or a model-zoo entry with
  safetensors and numpy and computes the model-free policy's action exactly as the evaluator's
  ``mean`` (and ``sample``) policies do, without the ``ptn`` binary.
* ``ptn.client.EvaluatorClient`` calls a served policy (``ptn evaluator``) over gRPC, with stubs
  generated from ``proto/ptn.proto`` by stock grpcio-tools.
"""

from .policy import Policy

__all__ = ["Policy"]
