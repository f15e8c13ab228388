"""Helpers shared by the test modules (plain functions; fixtures live in conftest.py)."""

from __future__ import annotations

from train import cli


def run_unicycle(argv, capsys) -> tuple[int, str]:
    """``(exit status, stderr)`` of ``unicycle ARGV`` (argparse's exits caught)."""
    capsys.readouterr()
    try:
        code = cli.main([str(a) for a in argv])
    except SystemExit as exc:  # argparse
        code = exc.code
    return code, capsys.readouterr().err.strip()
