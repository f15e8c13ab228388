"""The installed import names cannot clash: ``safety``, ``agents`` and ``train`` live under
``unicycle_env`` only, so a user's own ``safety.py``, ``agents.py`` or ``train.py`` beside
their script (or PyPI's ``safety``) cannot shadow the package or be shadowed by it."""

import importlib.metadata
import json
import subprocess
import sys
from pathlib import Path

import pytest

import unicycle_env

pytestmark = pytest.mark.e2e  # whole commands, full paper episodes or fresh processes

ROOT = Path(__file__).resolve().parents[1]
UNICYCLE = Path(sys.executable).with_name("unicycle")


def _user_dir(tmp_path: Path) -> Path:
    """A working directory holding a user's own modules with the old top-level names; each
    fails loudly if anything imports it."""
    for name in ("safety", "agents", "train"):
        (tmp_path / f"{name}.py").write_text(
            f"raise ImportError('the user\\'s own {name}.py was imported')\n")
    return tmp_path


def test_the_distribution_installs_one_top_level_name():
    dist = importlib.metadata.distribution("unicycle-env")
    assert dist.read_text("top_level.txt").split() == ["unicycle_env"]
    assert dist.version == unicycle_env.__version__


def test_gym_make_and_the_filters_work_beside_a_users_safety_and_train(tmp_path):
    code = ("import gymnasium as gym, numpy as np, unicycle_env, sys\n"
            "from unicycle_env.safety import SafetyFilter\n"
            "from unicycle_env.agents.tracking import TrackingAgent\n"
            "env = gym.make('unicycle_env/Tracking-v0', scenario='clutter', shield=True)\n"
            "obs, _ = env.reset(seed=0)\n"
            "agent = TrackingAgent()\n"
            "for _ in range(20):\n"
            "    obs, *_ = env.step(agent.predict(obs)[0])\n"
            "print(sorted(m for m in sys.modules if m.split('.')[0] in "
            "('safety', 'agents', 'train')))\n")
    done = subprocess.run([sys.executable, "-c", code], cwd=_user_dir(tmp_path),
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.strip().splitlines()[-1] == "[]"


def test_unicycle_eval_works_beside_a_users_safety_and_train(tmp_path):
    work = _user_dir(tmp_path)
    done = subprocess.run([str(UNICYCLE), "eval", "--policy", "tracking", "--scenario",
                           "clutter", "--shield", "on", "--episodes", "1",
                           "--max-steps", "50", "--out", "out"], cwd=work,
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    assert (work / "out").is_dir() and any((work / "out").iterdir())


def test_a_user_module_named_like_the_old_packages_is_still_importable(tmp_path):
    """The other direction: the package takes none of these names from the user."""
    (tmp_path / "train.py").write_text("VALUE = 42\n")
    code = "import unicycle_env, unicycle_env.train.cli, train, json; print(train.VALUE)"
    done = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True,
                          text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    assert json.loads(done.stdout.strip()) == 42
