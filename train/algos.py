"""The algorithms of ``unicycle train``, by engine (no import of either engine here, so the CLI
validates ``--engine``/``--algo`` before it imports one)."""

SB3_ALGOS = ("ppo", "sac", "td3", "ppo-lagrangian")
"""Stable-Baselines3's (``--engine sb3``, the default; :mod:`unicycle_env.train.sb3`), and
PPO-Lagrangian on SB3's PPO (:mod:`unicycle_env.train.lagrangian`)."""


def sb3_class_name(algo: str) -> str:
    """The SB3 class an algorithm trains and saves (``ppo-lagrangian`` is a PPO model)."""
    return "PPO" if algo == "ppo-lagrangian" else algo.upper()

BENCHMARL_ALGOS = ("mappo", "ippo", "masac")
"""BenchMARL's (``--engine benchmarl``, the ``marl`` extra; :mod:`unicycle_env.train.marl`)."""

ENGINES = {"sb3": SB3_ALGOS, "benchmarl": BENCHMARL_ALGOS}
"""Each engine's algorithms."""


def check_engine(engine: str, algo: str) -> None:
    """``ValueError`` unless ``algo`` is one of ``engine``'s, naming the allowed."""
    if engine not in ENGINES:
        raise ValueError(f"--engine must be one of {', '.join(ENGINES)}, got {engine!r}")
    if algo not in ENGINES[engine]:
        other = [e for e, algos in ENGINES.items() if algo in algos]
        hint = f" (it is a {other[0]} algorithm: --engine {other[0]})" if other else ""
        raise ValueError(f"--algo {algo} is not a {engine} algorithm{hint}; --engine {engine} "
                         f"takes {', '.join(ENGINES[engine])}")
