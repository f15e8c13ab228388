"""Every ``unicycle`` command line in the README's and the pages' ```sh blocks parses: its
command exists and every option it passes is one the command accepts, with a value of the
right type (checked without running the job: parsing stops before any work). The Python
blocks run in tests/test_readme_examples.py; the jobs behind these lines (a 10,000-episode
certification, a training run) are exercised at small sizes elsewhere in the suite."""

import argparse
import re
import shlex
from pathlib import Path

import pytest

from unicycle_env.train import cli

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]
SH = re.compile(r"^```(?:sh|bash|console)[ \t]*\n(.*?)^```[ \t]*$", re.DOTALL | re.MULTILINE)


def command_lines(text: str) -> list[str]:
    """The ``unicycle ...`` and ``python -m unicycle_env.train.NAME ...`` lines of the sh
    blocks of ``text`` (continuations joined, comments dropped)."""
    out = []
    for block in SH.findall(text):
        joined = re.sub(r"\s*\\\n\s*", " ", block)
        for line in joined.splitlines():
            line = line.split(" #", 1)[0].strip()
            if line.startswith("$ "):
                line = line[2:]
            if line.startswith("unicycle ") or line.startswith("python -m unicycle_env.train."):
                out.append(line)
    return out


CASES = [(f"{page.relative_to(ROOT)}:{k}", line) for page in PAGES
         for k, line in enumerate(command_lines(page.read_text(encoding="utf-8")))]


class _Parsed(Exception):
    pass


def test_the_pages_have_command_lines():
    assert len(CASES) >= 20, CASES  # the collector is not vacuous


def test_the_collector_joins_continuations_and_drops_comments():
    text = "```sh\nunicycle eval --episodes 2 \\\n   --out x   # a comment\nmake test\n```\n"
    assert command_lines(text) == ["unicycle eval --episodes 2 --out x"]


@pytest.mark.parametrize("where, line", CASES, ids=[c[0] for c in CASES])
def test_each_command_line_of_the_docs_parses(where, line, monkeypatch, capsys):
    words = shlex.split(line)
    if words[0] == "python":  # python -m unicycle_env.train.NAME ...
        words = ["unicycle", words[2].rsplit(".", 1)[1], *words[3:]]
    assert words[1] in cli.COMMANDS, f"{where}: no command {words[1]!r}"
    original = argparse.ArgumentParser.parse_args

    def parse_then_stop(self, args=None, namespace=None):
        ns = original(self, args, namespace)
        raise _Parsed(ns)

    monkeypatch.setattr(argparse.ArgumentParser, "parse_args", parse_then_stop)
    try:
        code = cli.main(words[1:])
    except _Parsed:
        return
    except SystemExit as exc:
        code = exc.code
    err = capsys.readouterr().err
    pytest.fail(f"{where}: `{line}` did not parse (exit {code}): {err[-500:]}")
