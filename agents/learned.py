"""Trained Stable-Baselines3 models as policies.

:func:`load_policy` opens a run folder written by ``unicycle train`` (``run.json``,
``model.zip`` and, if the run normalised observations, ``normalization.json``) or a bare SB3
model file (``.zip``, PPO, SAC or TD3) and returns a :class:`LearnedPolicy`: observations are
normalised with the run's *frozen* statistics, and actions are deterministic by default.
"""

from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np

from .base import ArrayPolicy

__all__ = ["LearnedPolicy", "load_policy"]

ALGORITHMS = ("PPO", "SAC", "TD3")


class LearnedPolicy(ArrayPolicy):
    """An SB3 model with its frozen observation normalisation.

    Attributes:
        model: the SB3 model (CPU).
        normalization: the saved statistics (``train.sb3.normalization_state``) or ``None``.
        run: the run's ``run.json`` (``action_type``, ``n_neighbours``, ...) or ``{}``.
    """

    def __init__(self, model, normalization: dict | None = None, run: dict | None = None):
        self.model, self.normalization, self.run = model, normalization, run or {}
        self.obs_dim = int(model.observation_space.shape[0])

    @property
    def action_type(self) -> str | None:
        return self.run.get("action_type")

    @property
    def n_neighbours(self) -> int | None:
        return self.run.get("n_neighbours")

    @property
    def agents(self) -> str | None:
        """``"ego"`` (trained on vehicle 0, the others on law (10)) or ``"all"`` (shared by
        every vehicle), from the run's ``run.json``; ``None`` for a bare model."""
        return self.run.get("agents")

    def act(self, obs: np.ndarray, deterministic: bool) -> np.ndarray:
        from train.sb3 import normalize_observation

        obs = np.asarray(obs, dtype=np.float32)
        if obs.shape[-1] != self.obs_dim:
            raise ValueError(f"the policy was trained on observations of size {self.obs_dim} "
                             f"(n_neighbours={self.n_neighbours}), got {obs.shape[-1]}")
        lead = obs.shape[:-1]
        flat = normalize_observation(self.normalization, obs.reshape(-1, self.obs_dim))
        action, _ = self.model.predict(flat, deterministic=deterministic)
        return np.asarray(action, dtype=np.float32).reshape(lead + (2,))

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        return super().predict(observation, state, episode_start, deterministic)


def _load_model(path: Path):
    try:
        import stable_baselines3 as sb3
    except ImportError:  # pragma: no cover - the learn extra is installed by make
        raise ValueError("loading a trained policy needs the 'learn' extra "
                         "(pip install -e .[learn])") from None
    if not path.is_file() or not zipfile.is_zipfile(path):
        raise ValueError(f"{path} is not an SB3 model file (a .zip archive)")
    with zipfile.ZipFile(path) as zf:
        if "data" not in zf.namelist():
            raise ValueError(f"{path} is a zip archive but not an SB3 model (no 'data' entry)")
    errors = []
    for name in ALGORITHMS:
        try:
            return getattr(sb3, name).load(str(path), device="cpu")
        except Exception as exc:  # noqa: BLE001 - report every failed attempt
            errors.append(f"{name}: {exc}")
    raise ValueError(f"{path} could not be loaded as PPO, SAC or TD3: {'; '.join(errors)}")


def load_policy(path: str | Path) -> LearnedPolicy:
    """Load a run folder of ``unicycle train`` or an SB3 ``.zip``; ``ValueError`` if it is not
    one of ours to read (missing, corrupted or foreign files, another schema version)."""
    path = Path(path)
    if path.is_dir():
        from train.io import read_json

        run = read_json(path / "run.json", "a unicycle train run",
                        ("algo", "action_type", "n_neighbours", "normalized"))
        norm = (read_json(path / "normalization.json", "normalisation statistics",
                          ("norm_obs", "epsilon", "clip_obs"))
                if run["normalized"] else None)
        if norm is not None and norm["norm_obs"] and not {"obs_mean", "obs_var"} <= set(norm):
            raise ValueError(f"{path / 'normalization.json'} lacks the observation statistics")
        model = _load_model(path / "model.zip")
        policy = LearnedPolicy(model, norm, run)
        if norm is not None and norm["norm_obs"] and len(norm["obs_mean"]) != policy.obs_dim:
            raise ValueError(f"{path / 'normalization.json'} is for observations of size "
                             f"{len(norm['obs_mean'])}, the model's are {policy.obs_dim}")
        return policy
    return LearnedPolicy(_load_model(path))
