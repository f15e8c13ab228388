"""The public API is typed: every public function and method of the four folders annotates
each of its parameters and its return type (checked here from the source with ``ast``), and
mypy (configured in ``pyproject.toml``'s ``[tool.mypy]``) reports no issues over the package.

Public: the name and every enclosing class do not start with ``_``; dunder methods
(``__init__``, ``__call__``, ...) count as public. Functions nested in functions are not.
"""

from __future__ import annotations

import ast
import importlib.util
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FOLDERS = ("unicycle_env", "safety", "agents", "train")
"""The repository's top-level package folders (``safety``, ``agents`` and ``train`` are also
``unicycle_env/safety`` etc., symbolic links, skipped when walking ``unicycle_env``)."""


def _is_public(name: str) -> bool:
    return not name.startswith("_") or (name.startswith("__") and name.endswith("__"))


def _defs(body: list[ast.stmt], scope: tuple[str, ...] = (), in_class: bool = False,
          ) -> Iterator[tuple[tuple[str, ...], ast.FunctionDef | ast.AsyncFunctionDef, bool]]:
    """``(qualified name, def, is a method)`` of every public def of a module body: module-level
    ones (also under ``if``/``try``/``with``) and those of public classes, at any depth."""
    for node in body:
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            if _is_public(node.name):
                yield (*scope, node.name), node, in_class
        elif isinstance(node, ast.ClassDef):
            if not node.name.startswith("_"):
                yield from _defs(node.body, (*scope, node.name), True)
        elif isinstance(node, (ast.If, ast.Try, ast.With)):
            for field in ("body", "orelse", "finalbody", "handlers"):
                for child in getattr(node, field, []):
                    if isinstance(child, ast.ExceptHandler):
                        yield from _defs(child.body, scope, in_class)
                    else:
                        yield from _defs([child], scope, in_class)


def missing_annotations(source: str, filename: str = "<source>") -> list[str]:
    """``"file:line name: what is missing"`` for every public def of ``source`` with an
    unannotated parameter (``self``/``cls`` of a method excepted) or no return annotation."""
    problems = []
    for qualname, fn, is_method in _defs(ast.parse(source, filename).body):
        decorators = {d.id if isinstance(d, ast.Name) else getattr(d, "attr", "")
                      for d in fn.decorator_list}
        args = fn.args
        positional = [*args.posonlyargs, *args.args]
        if is_method and "staticmethod" not in decorators and positional:
            positional = positional[1:]  # self / cls
        params = [*positional, *args.kwonlyargs]
        params += [a for a in (args.vararg, args.kwarg) if a is not None]
        missing = [a.arg for a in params if a.annotation is None]
        what = []
        if missing:
            what.append("parameter(s) " + ", ".join(missing))
        if fn.returns is None:
            what.append("return")
        if what:
            problems.append(f"{filename}:{fn.lineno} {'.'.join(qualname)}: "
                            f"unannotated {' and '.join(what)}")
    return problems


def package_files() -> list[Path]:
    """Every ``.py`` file of the four folders (the links under ``unicycle_env`` skipped)."""
    files = []
    for folder in FOLDERS:
        for path in sorted((ROOT / folder).rglob("*.py")):
            rel = path.relative_to(ROOT)
            if any((ROOT / Path(*rel.parts[:i])).is_symlink() for i in range(2, len(rel.parts))):
                continue
            files.append(path)
    return files


def test_checker_catches_unannotated_defs(tmp_path: Path) -> None:
    module = tmp_path / "mod.py"
    module.write_text(
        "def ok(x: int, *a: int, k: str = '', **kw: float) -> int:\n    return x\n"
        "def no_return(x: int):\n    pass\n"
        "def bare(x, y: int) -> None:\n    pass\n"
        "def _private(x):\n    pass\n"
        "if True:\n    def in_if(*args) -> None:\n        pass\n"
        "class A:\n"
        "    def __init__(self, n) -> None:\n        pass\n"
        "    def method(self) -> int:\n        return 1\n"
        "    @classmethod\n    def make(cls, *, k) -> A:\n        return cls(k)\n"
        "    @staticmethod\n    def static(x) -> int:\n        return x\n"
        "    def __len__(self):\n        return 0\n"
        "    def _helper(self, x):\n        pass\n"
        "    class Inner:\n        def deep(self, **kw) -> None:\n            pass\n"
        "class _Hidden:\n    def public_name(self, x):\n        pass\n"
    )
    found = missing_annotations(module.read_text(), "mod.py")
    names = [p.split()[1].rstrip(":") for p in found]
    assert names == ["no_return", "bare", "in_if", "A.__init__", "A.make", "A.static",
                     "A.__len__", "A.Inner.deep"], found
    assert "unannotated parameter(s) x" in found[1] and "return" not in found[1]
    assert "unannotated return" in found[0]
    assert "parameter(s) k" in found[4] and "parameter(s) x" in found[5]


def test_package_files_are_the_four_folders() -> None:
    files = package_files()
    rels = {str(p.relative_to(ROOT)) for p in files}
    assert "safety/base.py" in rels and "unicycle_env/world/kernels.py" in rels
    assert "train/cli.py" in rels and "agents/base.py" in rels
    assert not any(r.startswith(("unicycle_env/safety/", "unicycle_env/train/",
                                 "unicycle_env/agents/")) for r in rels)


def test_public_api_is_annotated() -> None:
    problems = []
    for path in package_files():
        problems += missing_annotations(path.read_text(), str(path.relative_to(ROOT)))
    assert not problems, f"{len(problems)} public defs not fully annotated:\n" + "\n".join(
        problems)


@pytest.mark.e2e  # mypy over the whole tree in a fresh process (~50 s without its cache)
@pytest.mark.skipif(importlib.util.find_spec("mypy") is None,
                    reason="mypy is not installed (pip install -e '.[dev]')")
def test_mypy_reports_no_issues() -> None:
    # The settings (packages = ["unicycle_env"], strictness) are pyproject.toml's [tool.mypy];
    # mypy's own cache (.mypy_cache) makes a second run quick.
    run = subprocess.run([sys.executable, "-m", "mypy"], cwd=ROOT, capture_output=True,
                         text=True, timeout=900)
    assert "Success: no issues found" in run.stdout, run.stdout + run.stderr
    assert run.returncode == 0
