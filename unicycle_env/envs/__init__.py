"""Gymnasium and PettingZoo environments over :class:`unicycle_env.world.World`."""
