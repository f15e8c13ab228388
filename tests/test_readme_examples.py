"""The examples of the README and of the documentation pages run.

Every fenced ```python block right after a ``<!-- example: NAME -->`` line of ``README.md`` or
of a ``docs/**/*.md`` page is executed as it stands; a ```toml block so marked is a
``unicycle sweep`` file, read and expanded into its trials. A new marker is picked up without
editing this file. Names are unique per file; a test id is ``FILE::NAME``
(``docs/safety.md::filter``). ``<!-- example: NAME needs: MODULE[,MODULE] -->`` skips the block
when one of those modules (a package in no extra of the project) is not installed.
"""

import re
from pathlib import Path
from typing import NamedTuple

import pytest

pytestmark = pytest.mark.e2e  # every documented example, training runs included

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
DOCS = ROOT / "docs"
MARKER = re.compile(r"^<!-- example: ([A-Za-z0-9_.-]+)(?: needs: ([A-Za-z0-9_.,]+))? -->[ \t]*$",
                    re.MULTILINE)
FENCE = re.compile(r"\s*```(python|toml)[ \t]*\n(.*?)^```[ \t]*$", re.DOTALL | re.MULTILINE)

# Blocks that must stay marked wherever the text moves (the README's own examples among them).
DOCUMENTED = ("README.md::quickstart", "docs/getting-started.md::quickstart",
              "docs/safety.md::filter", "docs/safety.md::cbf", "docs/scenarios.md::scenario",
              "docs/scenarios.md::condition", "docs/extending.md::noise",
              "docs/extending.md::reward-weights", "docs/evaluation.md::metric",
              "docs/liveness.md::resolve", "docs/environments.md::torchrl",
              "docs/training.md::benchmarl", "docs/training.md::sweep-config",
              "docs/errata.md::printed-sign", "docs/errata.md::figure-eight",
              "docs/supersuit.md::seeded-ppo")

# The installed names are unicycle_env.safety, .agents and .train: the bare folder names as
# import names (``from safety import``, ``python -m train.demo``, ``train.metrics``) are stale.
OLD_NAMES = re.compile(r"(?:\bfrom (?:safety|agents|train)[. ]|\bimport (?:safety|agents|train)\b"
                       r"|-m (?:safety|agents|train)\.|`(?:safety|agents|train)\.(?!py`)\w)")


class Example(NamedTuple):
    """A marked block: where it is, its language, its code and the modules it needs."""

    file: str
    name: str
    lang: str
    code: str
    needs: tuple[str, ...]

    @property
    def id(self) -> str:
        return f"{self.file}::{self.name}"


def example_blocks(text: str, file: str = "README.md") -> dict[str, Example]:
    """``{NAME: Example}`` of every ``<!-- example: NAME -->`` marker in ``text``: the fenced
    ```python or ```toml block following it (only blank lines between). ``ValueError`` for a
    marker without one, or a name used twice."""
    out: dict[str, Example] = {}
    for m in MARKER.finditer(text):
        name = m.group(1)
        block = FENCE.match(text, m.end())
        if block is None:
            raise ValueError(f"{file} marker {name!r} is not followed by a ```python or ```toml "
                             "block")
        if name in out:
            raise ValueError(f"{file} marker {name!r} is used twice")
        needs = tuple(filter(None, (m.group(2) or "").split(",")))
        out[name] = Example(file, name, block.group(1), block.group(2), needs)
    return out


def example_block(text: str, name: str) -> str:
    """The code of the block following ``<!-- example: name -->`` (``KeyError`` if there is no
    such marker)."""
    return example_blocks(text)[name].code


def pages() -> list[Path]:
    """README.md and every page of the documentation."""
    return [README, *sorted(DOCS.rglob("*.md"))]


def collect() -> dict[str, Example]:
    """Every marked block of :func:`pages`, by test id."""
    out: dict[str, Example] = {}
    for page in pages():
        rel = page.relative_to(ROOT).as_posix()
        for ex in example_blocks(page.read_text(encoding="utf-8"), rel).values():
            out[ex.id] = ex
    return out


BLOCKS = collect()
EXAMPLES = {key: ex.code for key, ex in BLOCKS.items()}
"""The code of every marked block, by test id (``"docs/evaluation.md::metric"``)."""


def test_the_extractor_finds_marked_blocks_only():
    text = ("<!-- example: a -->\n\n```python\nx = 1\n```\n"
            "```python\nnot = marked\n```\n"
            "<!-- example: b -->\n```python\ny = 2\nz = 3\n```\n"
            "<!-- example: c needs: supersuit,tinyscaler -->\n```toml\n[grid]\nseed = [0]\n```\n")
    blocks = example_blocks(text, "docs/x.md")
    assert {k: v.code for k, v in blocks.items()} == {"a": "x = 1\n", "b": "y = 2\nz = 3\n",
                                                      "c": "[grid]\nseed = [0]\n"}
    assert blocks["c"].lang == "toml" and blocks["c"].needs == ("supersuit", "tinyscaler")
    assert blocks["b"].id == "docs/x.md::b" and blocks["a"].needs == ()
    assert example_block(text, "b") == "y = 2\nz = 3\n"
    with pytest.raises(ValueError, match="'c' is not followed"):
        example_blocks("<!-- example: c -->\ntext\n```python\nx = 1\n```\n")
    with pytest.raises(ValueError, match="used twice"):
        example_blocks(text + text)


def test_the_documented_examples_are_marked():
    missing = [key for key in DOCUMENTED if key not in BLOCKS]
    assert not missing, f"marked examples gone from the pages: {missing}"


def test_the_old_names_are_recognised():
    for stale in ("from safety import SafetyFilter", "python -m train.demo", "`train.metrics`",
                  "import agents", "from agents.tracking import TrackingAgent"):
        assert OLD_NAMES.search(stale), stale
    for fine in ("from unicycle_env.safety import SafetyFilter", "`unicycle_env.train.metrics`",
                 "python -m unicycle_env.train.demo", "`safety/base.py`", "`train.py`",
                 "unicycle train --algo ppo", "trained through the shield"):
        assert not OLD_NAMES.search(fine), fine


def test_no_page_uses_the_old_import_names():
    stale = [f"{page.relative_to(ROOT).as_posix()}:{n}: {line.strip()}"
             for page in pages()
             for n, line in enumerate(page.read_text(encoding="utf-8").splitlines(), 1)
             if OLD_NAMES.search(line)]
    assert not stale, "use unicycle_env.safety, .agents, .train:\n" + "\n".join(stale)


def _registries():
    """The names in every registry an example may add to, and how to remove one."""
    from unicycle_env.safety import filter_names, unregister_filter
    from unicycle_env.scenarios import scenario_names, unregister_scenario
    from unicycle_env.scenarios.conditions import condition_names, unregister_condition
    from unicycle_env.train.metrics import METRICS, unregister_metric

    return ((scenario_names, unregister_scenario), (filter_names, unregister_filter),
            (condition_names, unregister_condition), (lambda: tuple(METRICS), unregister_metric))


def _run_python(ex: Example) -> None:
    import gymnasium as gym

    registries = _registries()
    before = [set(names()) for names, _ in registries]
    namespace = {"__name__": f"example_{ex.name.replace('-', '_')}"}
    try:
        exec(compile(ex.code, f"{ex.file} <!-- example: {ex.name} -->", "exec"), namespace)
    finally:
        for (names, unregister), had in zip(registries, before, strict=True):
            for added in set(names()) - had:  # what the example registered
                unregister(added)
        for value in namespace.values():
            if isinstance(value, gym.Env | gym.vector.VectorEnv):
                value.close()


def _run_toml(ex: Example, where: Path) -> None:
    from unicycle_env.train.sweep import read_sweep, trials

    path = where / f"{ex.name}.toml"
    path.write_text(ex.code, encoding="utf-8")
    assert trials(read_sweep(str(path))), f"{ex.id}: the sweep has no trials"


@pytest.mark.parametrize("key", list(BLOCKS))
def test_example_runs(key, tmp_path, monkeypatch):
    ex = BLOCKS[key]
    for module in ex.needs:
        pytest.importorskip(module, reason=f"{ex.id} needs {module} (in no extra)")
    monkeypatch.chdir(tmp_path)  # anything an example writes stays out of the checkout
    (tmp_path / "examples").symlink_to(ROOT / "examples")  # the shipped policies, as from the root
    if ex.lang == "toml":
        _run_toml(ex, tmp_path)
    else:
        _run_python(ex)
