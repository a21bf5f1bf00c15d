"""A trained policy's action in numpy, computed as the evaluator computes it.

Observations are normalised by the run's running statistics,
``clip((x - mean) / sqrt(var + 1e-8), ±obs_clip)`` in float64, then cast to float32 for the
network. PPO's actor is three tanh layers and a linear output; PTN's and PPN's policy reads
the abstract state (two tanh layers projected to unit length) through a tanh layer and a
linear output. The mean is not clipped to the action bounds (the task clips when it steps).
"""

import pathlib
import tomllib

import numpy as np
from safetensors import safe_open


def _weights_file(path: pathlib.Path) -> pathlib.Path:
    """The safetensors file of a run folder (its latest checkpoint), or `path` itself."""
    if path.is_dir():
        latest = path / "checkpoints" / "latest"
        if not latest.is_file():
            raise FileNotFoundError(f"{path}: a folder without checkpoints/latest is not a run folder")
        return path / "checkpoints" / latest.read_text().strip()
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such weights file or run folder")
    return path


class Policy:
    """The model-free policy of a run folder, checkpoint or zoo entry."""

    def __init__(self, tensors: dict, config: dict):
        self.config = config
        self.algo = config["algo"]
        self.env = config["env"]
        prefix = "model.actor." if self.algo == "ppo" else "model.encoder."
        first = tensors[f"{prefix}0.weight"]
        self.obs_dim = first.shape[1]
        self.act_dim = tensors["model.log_std"].shape[0]
        self.log_std = tensors["model.log_std"].astype(np.float32)
        self.obs_mean = tensors["obs_norm.mean"].astype(np.float64)
        self.obs_var = tensors["obs_norm.var"].astype(np.float64)
        self.normalize = bool(config.get("normalize_observations", True))
        self.obs_clip = float(config.get("obs_clip", 10.0))

        def linear(name):
            return (
                tensors[f"model.{name}.weight"].astype(np.float32).T.copy(),
                tensors[f"model.{name}.bias"].astype(np.float32),
            )

        if self.algo == "ppo":
            self._hidden = [linear("actor.0"), linear("actor.1"), linear("actor.2")]
            self._project = False
            self._out = linear("actor.out")
        elif self.algo in ("ptn", "ppn"):
            self._hidden = [linear("encoder.0"), linear("encoder.1"), linear("policy.hidden")]
            self._project = True
            self._out = linear("policy.out")
        else:
            raise ValueError(f"unknown algorithm {self.algo!r} in the weights' config")

    @classmethod
    def load(cls, path) -> "Policy":
        """Reads a zoo entry or checkpoint (.safetensors) or a run folder's latest checkpoint."""
        path = _weights_file(pathlib.Path(path))
        with safe_open(str(path), framework="numpy") as f:
            metadata = f.metadata() or {}
            if "config" not in metadata:
                raise ValueError(f"{path}: no 'config' metadata; not weights written by ptn")
            tensors = {name: f.get_tensor(name) for name in f.keys()}
        return cls(tensors, tomllib.loads(metadata["config"]))

    def normalize_observations(self, obs) -> np.ndarray:
        """The network's float32 input for raw observations, shape [rows, obs_dim]."""
        x = np.asarray(obs, dtype=np.float64)
        if x.ndim == 1:
            x = x[None, :]
        if x.ndim != 2 or x.shape[1] != self.obs_dim:
            raise ValueError(f"{self.env} takes {self.obs_dim}-wide observations, got shape {x.shape}")
        if not np.isfinite(x).all():
            raise ValueError("observations hold NaN or infinite values")
        if self.normalize:
            x = np.clip((x - self.obs_mean) / np.sqrt(self.obs_var + 1e-8), -self.obs_clip, self.obs_clip)
        return x.astype(np.float32)

    def mean(self, obs) -> np.ndarray:
        """The policy's mean action for raw observations: [act_dim] for one, [rows, act_dim] for a batch."""
        single = np.ndim(obs) == 1
        h = self.normalize_observations(obs)
        for i, (w, b) in enumerate(self._hidden):
            h = np.tanh(h @ w + b)
            if self._project and i == 1:
                # The abstract state on the unit sphere (norm clamped at 1e-6, as the network does).
                h = h / np.maximum(np.linalg.norm(h, axis=1, keepdims=True), 1e-6)
        w, b = self._out
        action = h @ w + b
        return action[0] if single else action

    def sample(self, obs, rng: np.random.Generator) -> np.ndarray:
        """A sample of the Gaussian policy: the mean plus exp(log_std) times standard noise."""
        mean = self.mean(obs)
        return mean + rng.standard_normal(mean.shape).astype(np.float32) * np.exp(self.log_std)
