"""Helpers shared by the test modules (plain functions; fixtures live in conftest.py)."""

from __future__ import annotations

import numpy as np

from train import cli


def run_unicycle(argv, capsys) -> tuple[int, str]:
    """``(exit status, stderr)`` of ``unicycle ARGV`` (argparse's exits caught)."""
    capsys.readouterr()
    try:
        code = cli.main([str(a) for a in argv])
    except SystemExit as exc:  # argparse
        code = exc.code
    return code, capsys.readouterr().err.strip()


def push_beyond_lemma_2_1(env) -> float:
    """Put the ego of a reset ``Tracking-v0`` (possibly wrapped) beyond Lemma 2.1's speeds
    (1.9 × v_max and ω_max, which raw torques can reach), heading at Example 1's first
    obstacle, and sense it; returns its torque limit M [N m]."""
    w = env.unwrapped.world
    p = w.params
    w.state[0, 0] = [1.665 - 0.6 - float(p.L[0]), 0.0, 0.0, 1.9 * float(p.v_max[0]),
                     1.9 * float(p.omega_max[0])]
    w._sense(env.unwrapped.np_random, np.arange(1))
    return float(p.M[0])
