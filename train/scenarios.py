"""``unicycle scenarios``: every registered scenario with its description, options, defaults
and units.

Fixed scenarios (the paper's five) take no options; a generator's options are given to the
other commands as ``--option NAME=VALUE`` (``unicycle eval --scenario crossing --option
n_agents=6``) and to Python as keywords (``make_scenario("crossing", n_agents=6)``,
``gym.make("unicycle_env/Tracking-v0", scenario="crossing", n_agents=6)``). Names given as
arguments list only those. ``--json`` prints ``{"schema_version", "scenarios": [{"name",
"kind", "description", "options": [{"name", "type", "default", "unit", "help"}],
"renamed"}]}``.

Exit status: 0 with the list, 2 with a one-line reason for an unknown name.
"""

from __future__ import annotations

import json
import sys
import types
import typing
from collections.abc import Sequence

from unicycle_env.scenarios import ScenarioInfo, describe, scenario_names

from ._args import make_parser, run_cli
from .io import SCHEMA_VERSION
from .plugins import PLUGIN_HELP, load_plugins

__all__ = ["type_name", "to_json", "table", "main"]


def type_name(tp: object) -> str:
    """``float``, ``int``, ``tuple[float, float]``, ``float|None``, ...: an option's type as
    text (one word: a union's members are joined by ``|``)."""
    if isinstance(tp, str):
        return tp
    if isinstance(tp, types.UnionType):
        return "|".join("None" if a is type(None) else type_name(a) for a in typing.get_args(tp))
    if isinstance(tp, type) and not typing.get_args(tp):
        return tp.__name__
    return str(tp).replace("typing.", "")


def _json_value(value):
    if isinstance(value, (bool, int, float, str)) or value is None:
        return value
    if isinstance(value, (tuple, list)):
        return [_json_value(v) for v in value]
    return repr(value)


def to_json(infos: Sequence[ScenarioInfo]) -> dict:
    """The ``--json`` document of ``infos``."""
    return {"schema_version": SCHEMA_VERSION,
            "scenarios": [{"name": i.name, "kind": i.kind, "description": i.description,
                           "options": [{"name": o.name, "type": type_name(o.type),
                                        "default": _json_value(o.default), "unit": o.unit,
                                        "help": o.help} for o in i.options],
                           "renamed": dict(i.renamed)} for i in infos]}


def table(infos: Sequence[ScenarioInfo]) -> str:
    """A plain-text listing: one heading line per scenario, its options as a table beneath."""
    blocks = []
    for info in infos:
        lines = [f"{info.name} ({info.kind}): {info.description}"]
        if not info.options:
            lines.append("    no options")
        else:
            rows = [("option", "type", "default", "unit", "help")]
            rows += [(o.name, type_name(o.type), repr(o.default), o.unit, o.help)
                     for o in info.options]
            widths = [max(len(r[c]) for r in rows) for c in range(4)]
            lines += ["    " + "  ".join(r[c].ljust(widths[c]) for c in range(4)) + "  " + r[4]
                      for r in rows]
        lines += [f"    ({old}: renamed, use {new})" for old, new in info.renamed.items()]
        blocks.append("\n".join(lines))
    return "\n\n".join(blocks)


def main(argv: Sequence[str] | None = None, prog: str = "unicycle scenarios") -> int:
    """Entry point of ``unicycle scenarios`` / ``python -m unicycle_env.train.scenarios``."""
    parser = make_parser(prog, __doc__)
    parser.add_argument("names", nargs="*", metavar="NAME",
                        help="scenarios to list (default: every registered one)")
    parser.add_argument("--json", action="store_true", help="print JSON")
    parser.add_argument("--plugin", default="", metavar="FILE_OR_MODULE", help=PLUGIN_HELP)
    args = parser.parse_args(argv)

    def run() -> int:
        load_plugins([args.plugin])
        infos = [describe(n) for n in (args.names or scenario_names())]
        print(json.dumps(to_json(infos), indent=2) if args.json else table(infos))
        return 0

    return run_cli(run)


if __name__ == "__main__":
    sys.exit(main())
