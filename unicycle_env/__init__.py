"""unicycle_env: torque-limited unicycle worlds with limited, noisy, delayed sensing.

Implements Rodríguez-Seda, Tang, Spong & Stipanović, *Trajectory Tracking with Collision
Avoidance for Nonholonomic Vehicles with Acceleration Constraints and Limited Sensing*.
The physics lives once, in :mod:`unicycle_env.dynamics`.
"""

from .params import PRESETS, VehicleParams, preset
from .sensing import SensingModel

__version__ = "0.1.0"
__all__ = ["PRESETS", "VehicleParams", "preset", "SensingModel", "__version__"]
