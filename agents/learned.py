"""Trained Stable-Baselines3 models as policies.

:func:`load_policy` opens an SB3 model file (``.zip``) of PPO, SAC or TD3 on the CPU; the model
itself satisfies :class:`agents.base.Policy`. Deterministic actions are the default of the
evaluation harness.
"""

from __future__ import annotations

import zipfile
from pathlib import Path

__all__ = ["load_policy"]

ALGORITHMS = ("PPO", "SAC", "TD3")


def load_policy(path: str | Path):
    """Load an SB3 model from ``path``; ``ValueError`` if it is not one of ours to read."""
    path = Path(path)
    if not path.is_file() or not zipfile.is_zipfile(path):
        raise ValueError(f"{path} is not an SB3 model file (a .zip archive)")
    try:
        import stable_baselines3 as sb3
    except ImportError:  # pragma: no cover - the learn extra is installed by make
        raise ValueError("loading a trained policy needs the 'learn' extra "
                         "(pip install -e .[learn])") from None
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
