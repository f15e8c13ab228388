"""The import contract: the core imports no optional extra and no CLI module, and the package
has no import cycles (function-local imports included)."""

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

EXTRAS = ("torch", "stable_baselines3", "tensorboard", "moviepy", "ray", "torchrl",
          "benchmarl")


def test_core_imports_no_optional_extra():
    code = ("import sys, gymnasium as gym, unicycle_env, unicycle_env.envs.shield, "
            "unicycle_env.safety.design, "
            "unicycle_env.agents.tracking, unicycle_env.agents.learned\n"
            "from unicycle_env import multi_v0\n"
            "env = gym.make('unicycle_env/Tracking-v0', shield=True); env.reset(seed=0)\n"
            f"bad = sorted(m for m in sys.modules if m.split('.')[0] in {EXTRAS!r} "
            f"or m.startswith('unicycle_env.train'))\n"
            "print(','.join(bad))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, cwd=Path(__file__).resolve().parents[1])
    assert out.stdout.strip() == "", f"the core imported {out.stdout.strip()}"


def test_engine_modules_import_no_engine():
    """The CLI checks --engine, --algo and --ray before it imports BenchMARL, TorchRL, torch or
    Ray: unicycle_env.train.marl, unicycle_env.train.algos and unicycle_env.train.distributed import
    none of them."""
    code = ("import sys, unicycle_env, unicycle_env.train.marl, unicycle_env.train.algos, "
            "unicycle_env.train.distributed\n"
            "bad = sorted(m for m in sys.modules if m.split('.')[0] in "
            "('torch', 'torchrl', 'benchmarl', 'ray'))\n"
            "print(','.join(bad))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, cwd=Path(__file__).resolve().parents[1])
    assert out.stdout.strip() == "", f"imported {out.stdout.strip()}"


def test_no_import_cycles(tmp_path):
    tool = Path(__file__).resolve().parents[2] / "shared" / "tools" / "import-cycles"
    if not tool.exists():
        pytest.skip("shared/tools/import-cycles is not beside this checkout")
    # The tool names modules by their path and does not follow links: it reads a copy of
    # unicycle_env/ with its linked safety/, agents/ and train/ as real folders.
    root = Path(__file__).resolve().parents[1]
    tree = tmp_path / "unicycle_env"
    shutil.copytree(root / "unicycle_env", tree, ignore=shutil.ignore_patterns("__pycache__"))
    assert (tree / "safety" / "base.py").is_file() and not (tree / "safety").is_symlink()
    out = subprocess.run([sys.executable, str(tool), "unicycle_env"], capture_output=True,
                         text=True, cwd=tmp_path)
    assert "0 import cycle(s)" in out.stdout, out.stdout[-2000:]
    counted = re.search(r"among (\d+) modules", out.stdout)  # it read every module
    assert counted and int(counted.group(1)) == sum(1 for _ in tree.rglob("*.py")), out.stdout


def test_clis_validate_options_before_importing_extras():
    """``unicycle train --n-envs 0`` is a one-line error even without the ``learn`` extra
    (stable_baselines3 and torch made unimportable here)."""
    code = ("import sys\n"
            "for m in ('stable_baselines3', 'torch', 'tensorboard'):\n"
            "    sys.modules[m] = None\n"
            "from unicycle_env.train import train\n"
            "sys.exit(train.main(['--n-envs', '0', '--out', '/tmp/unused-train-out']))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=Path(__file__).resolve().parents[1])
    assert out.returncode == 2, out.stderr[-2000:]
    assert "--n-envs must be >= 1" in out.stderr and "Traceback" not in out.stderr
