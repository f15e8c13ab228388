"""unicycle_env: torque-limited unicycle worlds with limited, noisy, delayed sensing.

Implements Rodríguez-Seda, Tang, Spong & Stipanović, *Trajectory Tracking with Collision
Avoidance for Nonholonomic Vehicles with Acceleration Constraints and Limited Sensing*.
The physics lives once, in :mod:`unicycle_env.dynamics`.
"""

from types import ModuleType as _ModuleType

import gymnasium as _gym

from .errors import OptionError
from .params import PRESETS, VehicleParams, preset
from .sensing import SensingModel

__version__ = "0.1.0"
__all__ = ["PRESETS", "VehicleParams", "preset", "SensingModel", "OptionError", "multi_v0",
           "__version__"]

ENV_IDS = ("unicycle_env/Tracking-v0",)
"""Registered Gymnasium ids."""

if "unicycle_env/Tracking-v0" not in _gym.registry:
    # 9000 steps = the 180 s of Example 1 at the default 50 Hz control rate.
    _gym.register(id="unicycle_env/Tracking-v0",
                  entry_point="unicycle_env.envs.single:make_tracking_env",
                  vector_entry_point="unicycle_env.envs.vector:TrackingVectorEnv",
                  max_episode_steps=9000)



def __getattr__(name: str) -> _ModuleType:
    # ``unicycle_env.multi_v0`` is imported on first use: the envs import ``safety``, which
    # imports ``unicycle_env.params``, so an eager import here would be circular.
    if name == "multi_v0":
        import importlib

        return importlib.import_module(".multi_v0", __name__)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
