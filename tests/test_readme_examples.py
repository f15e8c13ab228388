"""The README's examples run: every ```python block right after a ``<!-- example: NAME -->``
line is executed as it stands (a new marker is picked up without editing this file)."""

import re
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[1] / "README.md"
MARKER = re.compile(r"^<!-- example: ([A-Za-z0-9_.-]+) -->[ \t]*$", re.MULTILINE)
FENCE = re.compile(r"\s*```python[ \t]*\n(.*?)^```[ \t]*$", re.DOTALL | re.MULTILINE)


def example_blocks(text: str) -> dict[str, str]:
    """``{NAME: code}`` of every ``<!-- example: NAME -->`` marker in ``text``: the code of the
    fenced ```python block following it (only blank lines between). ``ValueError`` for a marker
    without one, or a name used twice."""
    out: dict[str, str] = {}
    for m in MARKER.finditer(text):
        name = m.group(1)
        block = FENCE.match(text, m.end())
        if block is None:
            raise ValueError(f"README marker {name!r} is not followed by a ```python block")
        if name in out:
            raise ValueError(f"README marker {name!r} is used twice")
        out[name] = block.group(1)
    return out


def example_block(text: str, name: str) -> str:
    """The code of the ```python block following ``<!-- example: name -->`` (``KeyError`` if
    there is no such marker)."""
    return example_blocks(text)[name]


EXAMPLES = example_blocks(README.read_text(encoding="utf-8"))


def test_the_extractor_finds_marked_blocks_only():
    text = ("<!-- example: a -->\n\n```python\nx = 1\n```\n"
            "```python\nnot = marked\n```\n"
            "<!-- example: b -->\n```python\ny = 2\nz = 3\n```\n")
    assert example_blocks(text) == {"a": "x = 1\n", "b": "y = 2\nz = 3\n"}
    assert example_block(text, "b") == "y = 2\nz = 3\n"
    with pytest.raises(ValueError, match="'c' is not followed"):
        example_blocks("<!-- example: c -->\ntext\n```python\nx = 1\n```\n")
    with pytest.raises(ValueError, match="used twice"):
        example_blocks(text + text)


def test_the_scenario_example_is_marked():
    assert "scenario" in EXAMPLES


@pytest.mark.parametrize("name", list(EXAMPLES))
def test_readme_example_runs(name, tmp_path, monkeypatch):
    from unicycle_env.scenarios import scenario_names, unregister_scenario

    monkeypatch.chdir(tmp_path)  # anything an example writes stays out of the checkout
    before = set(scenario_names())
    namespace = {"__name__": f"readme_example_{name}"}
    try:
        exec(compile(EXAMPLES[name], f"README.md <!-- example: {name} -->", "exec"), namespace)
    finally:
        for added in set(scenario_names()) - before:  # what an example registered
            unregister_scenario(added)
        env = namespace.get("env")
        if hasattr(env, "close"):
            env.close()
