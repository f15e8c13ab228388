"""PettingZoo entry points, in the ``<name>_v0`` module style of PettingZoo environments.

>>> from unicycle_env import multi_v0
>>> par = multi_v0.parallel_env(scenario="crossing", n_agents=4, shield=True)
>>> obs, infos = par.reset(seed=0)
>>> sorted(obs)
['robot_0', 'robot_1', 'robot_2', 'robot_3']
"""

from .envs.multi import MultiTrackingEnv, env, parallel_env, raw_env

__all__ = ["MultiTrackingEnv", "parallel_env", "raw_env", "env"]
