"""The layers point down: every import of the package (function-local ones included) goes to
its own layer or one below.

0. the math: ``unicycle_env/{params,dynamics,sensing,trajectories,actions,rewards,tracking,
   errors}.py`` (and the package's ``__init__``, which registers the envs by name only);
1. ``safety/`` (the avoidance law, the design, the filters) and ``unicycle_env/scenarios/``;
2. ``unicycle_env/world/``: the simulator, its stages and kernels;
3. ``unicycle_env/envs/``, ``unicycle_env/render.py``, ``unicycle_env/multi_v0.py``: the
   Gymnasium, PettingZoo and TorchRL envs and the shield wrappers;
4. ``agents/``; 5. ``train/`` (the commands).
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FOLDERS = {"unicycle_env": "unicycle_env", "safety": "unicycle_env.safety",
           "agents": "unicycle_env.agents", "train": "unicycle_env.train"}
"""Each top-level folder of the repository and its installed package name."""
MATH = {"params", "dynamics", "sensing", "trajectories", "actions", "rewards", "tracking",
        "geometry", "errors", "__init__"}


def layer(module: str) -> int:
    parts = module.split(".")
    sub = parts[1] if len(parts) > 1 else "__init__"
    if sub == "train":
        return 5
    if sub == "agents":
        return 4
    if sub == "safety":
        return 1
    if sub in MATH:
        return 0
    if sub == "scenarios":
        return 1
    if sub == "world":
        return 2
    return 3  # envs, render, multi_v0


def modules():
    """``(installed module name, path)`` of every module of the four folders."""
    for folder, package in FOLDERS.items():
        for path in sorted((ROOT / folder).rglob("*.py")):
            rel = path.relative_to(ROOT / folder).with_suffix("")
            name = ".".join((package, *rel.parts))
            yield (name[: -len(".__init__")] if name.endswith(".__init__") else name), path


def imports(name: str, path: Path):
    """The package modules ``name`` imports (absolute and relative, anywhere in the file)."""
    is_pkg = path.name == "__init__.py"
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = name.split(".") if is_pkg else name.split(".")[:-1]
                base = base[: len(base) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            targets = [target] + [f"{target}.{a.name}" for a in node.names]
        elif isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        else:
            continue
        for t in targets:
            if t.split(".")[0] in FOLDERS:
                yield t, node.lineno


def test_every_import_points_to_the_same_layer_or_below():
    known = {n for n, _ in modules()}
    upward = []
    for name, path in modules():
        for target, line in imports(name, path):
            # the longest known module the import names (``from a.b import c`` may name c)
            while target not in known and "." in target:
                target = target.rsplit(".", 1)[0]
            if target in known and layer(target) > layer(name):
                upward.append(f"{path.relative_to(ROOT)}:{line} ({name}, layer {layer(name)}) "
                              f"imports {target} (layer {layer(target)})")
    assert not upward, "imports that run back up the layers:\n" + "\n".join(upward)


def test_the_layering_check_sees_an_upward_import(tmp_path):
    """The check is not vacuous: the math importing the world would be caught."""
    path = tmp_path / "dynamics.py"
    path.write_text("from .world import World\n")
    found = list(imports("unicycle_env.dynamics", path))
    assert found == [("unicycle_env.world", 1), ("unicycle_env.world.World", 1)]
    assert layer("unicycle_env.world") > layer("unicycle_env.dynamics")


def test_every_import_uses_the_installed_names():
    """No module imports ``safety``, ``agents`` or ``train`` as a top-level name: they are
    installed under ``unicycle_env`` only (a user's ``safety.py`` must not be picked up)."""
    bare = [f"{path.relative_to(ROOT)}:{line} imports {target}"
            for name, path in modules() for target, line in imports(name, path)
            if target.split(".")[0] != "unicycle_env"]
    assert not bare, "imports of names that are not installed:\n" + "\n".join(bare)


def test_the_installed_name_check_sees_a_bare_import(tmp_path):
    path = tmp_path / "shield.py"
    path.write_text("def f():\n    from safety.base import SafetyFilter\n")
    assert list(imports("unicycle_env.envs.shield", path)) == [
        ("safety.base", 2), ("safety.base.SafetyFilter", 2)]
