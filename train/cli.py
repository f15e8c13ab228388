"""The ``unicycle`` command: one entry point, one module per subcommand.

Each subcommand is also ``python -m train.<name>`` and owns its parser (``--help`` lists every
option with units).
"""

from __future__ import annotations

import importlib
import os
import sys
from collections.abc import Sequence

__all__ = ["COMMANDS", "main"]

COMMANDS = {
    "scenarios": ("unicycle_env.train.scenarios",
                  "every scenario with its options, defaults and units"),
    "design": ("unicycle_env.train.design", "avoidance design of Section 4.3 and its certificate"),
    "eval": ("unicycle_env.train.eval", "evaluate a policy with the shield on, off or both"),
    "reproduce": ("unicycle_env.train.reproduce",
                  "the paper's five scenarios: figures, summary, report"),
    "train": ("unicycle_env.train.train",
              "train PPO, SAC, TD3 (SB3) or MAPPO, IPPO, MASAC (BenchMARL)"),
    "sweep": ("unicycle_env.train.sweep",
              "training sweeps over seeds and hyperparameters (Ray Tune: --ray)"),
    "compare": ("unicycle_env.train.compare",
                "every policy x scenario x shield: one table and plots"),
    "certify": ("unicycle_env.train.certify",
                "the safety claim at scale, inside and outside the assumptions"),
    "adversary": ("unicycle_env.train.adversary",
                  "cross-entropy search for what breaks the shield's claim"),
    "bench": ("unicycle_env.train.bench", "step times and ratios against Pendulum, MPE2 and VMAS"),
    "demo": ("unicycle_env.train.demo", "the main job on the embedded paper scenarios (make demo)"),
}


def _usage() -> str:
    rows = "\n".join(f"  {name:<9} {text}" for name, (_, text) in COMMANDS.items())
    return ("usage: unicycle COMMAND [options]\n\ncommands:\n" + rows +
            "\n\n'unicycle COMMAND --help' lists the options of a command, with units.")


def main(argv: Sequence[str] | None = None) -> int:
    """Dispatch ``unicycle COMMAND ...`` to ``unicycle_env.train.COMMAND.main``; a reader that
    closes the pipe early (``unicycle --help | head -1``) ends it quietly."""
    try:
        return _dispatch(argv)
    except BrokenPipeError:
        devnull = os.open(os.devnull, os.O_WRONLY)  # (flushing at exit would raise again)
        os.dup2(devnull, sys.stdout.fileno())
        return 141  # 128 + SIGPIPE, what a shell reports for a command killed by the pipe


def _dispatch(argv: Sequence[str] | None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return 0 if argv else 2
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"error: unknown command {name!r}; allowed: {', '.join(COMMANDS)}", file=sys.stderr)
        return 2
    module = importlib.import_module(COMMANDS[name][0])
    return module.main(rest, prog=f"unicycle {name}")


if __name__ == "__main__":
    sys.exit(main())
