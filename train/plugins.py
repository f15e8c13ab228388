"""Extensions on the command line: ``--plugin`` files and modules, ``--shield`` and
``--condition(s)`` lists.

A researcher's filter, scenario, sensing condition or metric is one file that registers itself
(:func:`unicycle_env.safety.register_filter`, :func:`unicycle_env.scenarios.register_scenario`,
:func:`unicycle_env.scenarios.register_condition`,
:func:`unicycle_env.train.metrics.register_metric`).
``unicycle eval|compare|certify|train --plugin my_filter.py`` imports it before the options
are checked, so its names are valid there; ``--plugin`` takes a file path or a dotted module
name, repeated or comma-separated. The
environment variable ``UNICYCLE_PLUGINS`` (comma-separated) is read too, so worker processes
started by a command see the same plugins.
"""

from __future__ import annotations

import hashlib
import importlib
import importlib.util
import os
import sys
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from unicycle_env.safety.base import SHIELD_ALIASES, filter_names
from unicycle_env.scenarios.conditions import DEFAULT_CONDITION, condition_names

__all__ = ["plugin_field", "load_plugins", "parse_shields", "parse_conditions",
           "canonical_plugins", "plugin_fingerprints", "changed_plugins", "plugin_path",
           "SHIELD_HELP", "CONDITION_HELP", "PLUGIN_HELP", "ENV_VAR"]

ENV_VAR = "UNICYCLE_PLUGINS"

SHIELD_HELP = ("safety filter(s), a comma list of registered names (none, avoidance, "
               "cbf-qp, cbf-qp-robust, or a --plugin's; 'on' = avoidance, 'off' = none, "
               "'both' = avoidance,none)")

CONDITION_HELP = (f"sensing condition(s) of unicycle_env.scenarios.conditions "
                  f"({DEFAULT_CONDITION}: the scenario as written; "
                  f"{', '.join(n for n in condition_names() if n != DEFAULT_CONDITION)} or a "
                  "--plugin's)")

PLUGIN_HELP = ("comma-separated files (path.py) or modules that register safety filters, "
               f"scenarios or metrics, imported before the options are checked (also ${ENV_VAR})")


def plugin_field() -> Any:
    """The ``--plugin`` option of a command's options dataclass (recorded with the run's
    options, so a resumed run must load the same plugins)."""
    import dataclasses

    return dataclasses.field(default="", metadata={"help": PLUGIN_HELP,
                                                   "metavar": "FILE_OR_MODULE"})


def _split(items: Iterable[str]) -> list[str]:
    return [p.strip() for item in items for p in str(item).split(",") if p.strip()]


def plugin_path(spec: str) -> Path | None:
    """The file a ``--plugin`` spec names (a path ending in ``.py`` or containing a separator),
    resolved; ``None`` for a module name."""
    if spec.endswith(".py") or os.sep in spec or "/" in spec:
        return Path(spec).expanduser().resolve()
    return None


def canonical_plugins(text: str) -> str:
    """``--plugin``'s value as recorded with a run, ``$UNICYCLE_PLUGINS``' included: files as
    absolute paths (so a resumed run finds them from any folder), modules as given,
    comma-separated, each once."""
    specs = _split([text]) + _split([os.environ.get(ENV_VAR, "")])
    return ",".join(dict.fromkeys(str(plugin_path(p) or p) for p in specs))


_FILES: dict[str, list[str]] = {}
"""Per loaded plugin spec, the source files it brought in: its own and the modules beside it
(or in its package) that it imported. :func:`plugin_fingerprints` hashes them."""


def _new_files(before: set, root: Path) -> list[str]:
    """Files of the modules imported since ``before`` that live under ``root``."""
    out = []
    for name in set(sys.modules) - before:
        f = getattr(sys.modules.get(name), "__file__", None)
        if f and Path(f).resolve().is_relative_to(root):
            out.append(str(Path(f).resolve()))
    return sorted(out)


def _exec_file(path: Path) -> None:
    key = "unicycle_plugin_" + hashlib.sha1(str(path).encode()).hexdigest()[:12]
    if key in sys.modules:
        return
    module_spec = importlib.util.spec_from_file_location(key, path)
    if module_spec is None or module_spec.loader is None:  # (a file without the .py suffix)
        raise ValueError(f"--plugin {str(path)!r}: not a Python file (give a path ending in .py)")
    module = importlib.util.module_from_spec(module_spec)
    sys.modules[key] = module
    sys.path.insert(0, str(path.parent))  # the plugin may import modules beside it
    try:
        module_spec.loader.exec_module(module)
    except BaseException:
        del sys.modules[key]
        raise
    finally:
        sys.path.remove(str(path.parent))


def load_plugins(specs: Iterable[str] = ()) -> list[str]:
    """Import every plugin of ``specs`` and of ``$UNICYCLE_PLUGINS`` (once each) and return
    their names. A path ending in ``.py`` (or containing a separator) is imported as a file,
    with its folder on ``sys.path`` while it runs (it may import modules beside it); anything
    else as a module, found on ``sys.path`` or in the current folder.

    Raises:
        ValueError: a file that does not exist, a module that cannot be found, or a plugin that
            raised while importing (its error named).
    """
    names = _split(specs) + _split([os.environ.get(ENV_VAR, "")])
    loaded = []
    for spec in dict.fromkeys(names):
        path = plugin_path(spec)
        if path is not None and not path.is_file():
            raise ValueError(f"--plugin {spec!r}: no such file"
                             + (" (a folder: give the .py file)" if path.is_dir() else ""))
        before = set(sys.modules)
        try:
            if path is not None:
                _exec_file(path)
                _FILES.setdefault(spec, sorted({str(path), *_new_files(before, path.parent)}))
            else:
                if importlib.util.find_spec(spec.split(".")[0]) is None and "" not in sys.path:
                    sys.path.insert(0, os.getcwd())  # as python -m: the current folder
                if importlib.util.find_spec(spec.split(".")[0]) is None:
                    raise ValueError(f"--plugin {spec!r}: no module of that name (give a "
                                     "file as path.py, or a module on the Python path)")
                module = importlib.import_module(spec)
                f = getattr(module, "__file__", None)
                if f and spec not in _FILES:
                    root = Path(f).resolve().parent
                    _FILES[spec] = sorted({str(Path(f).resolve()), *_new_files(before, root)})
        except ValueError as exc:
            if str(exc).startswith("--plugin "):
                raise
            raise ValueError(f"--plugin {spec!r} failed to import: {exc}") from None
        except (Exception, SystemExit) as exc:
            raise ValueError(f"--plugin {spec!r} failed to import: {type(exc).__name__}: "
                             f"{exc}") from None
        loaded.append(spec)
    return loaded


def plugin_fingerprints(text: str) -> dict[str, str]:
    """``{file: sha256}`` of the source files the plugins of ``text`` and of
    ``$UNICYCLE_PLUGINS`` brought in (loaded first if they are not): each file plugin, each
    module plugin's file, and the modules beside them that they imported. A run records them,
    so that a resume with an edited plugin is refused (as a policy's ``policy_sha256``)."""
    specs = list(dict.fromkeys(_split([text]) + _split([os.environ.get(ENV_VAR, "")])))
    load_plugins(specs)
    files = sorted({f for s in specs for f in _FILES.get(s, [])})
    return {f: hashlib.sha256(Path(f).read_bytes()).hexdigest() for f in files}


def changed_plugins(recorded: dict[str, str]) -> list[str]:
    """The files of a run's ``plugin_sha256`` that are missing or differ now (read, not
    executed)."""
    out = []
    for f, h in recorded.items():
        p = Path(f)
        if not p.is_file() or hashlib.sha256(p.read_bytes()).hexdigest() != h:
            out.append(f)
    return out


def parse_shields(text: str, *, single: bool = False) -> list[str]:
    """The filter names of a ``--shield`` value: a comma list of registered names, with the
    aliases ``on`` (avoidance), ``off`` (none) and ``both`` (avoidance,none); duplicates are
    dropped, the order kept. ``single=True`` allows one filter only (``train``).

    Raises:
        ValueError: an empty list, an unknown name (listing the registered ones), or several
            filters where one is allowed.
    """
    parts = _split([text])
    names: list[str] = []
    for p in parts:
        names += ["avoidance", "none"] if p == "both" else [SHIELD_ALIASES.get(p, p)]
    names = list(dict.fromkeys(names))
    known = filter_names()
    unknown = [n for n in names if n not in known]
    if not names or unknown:
        raise ValueError(f"--shield {text!r}: unknown safety filter(s) {unknown or [text]}; "
                         f"registered: {', '.join(known)} (aliases on, off, both; a "
                         "--plugin file can register more)")
    if single and len(names) != 1:
        raise ValueError(f"--shield takes one filter here, got {', '.join(names)}")
    return names


def parse_conditions(text: str, *, flag: str = "--conditions", single: bool = False
                     ) -> list[str]:
    """The sensing condition names of a ``--conditions`` (or, ``single=True``, ``--condition``)
    value: a comma list of registered names (:func:`unicycle_env.scenarios.condition_names`),
    ``all`` for every registered one; duplicates are dropped, the order kept.

    Raises:
        ValueError: an empty list, an unknown name (listing the registered ones), or several
            conditions (``all`` included) where one is allowed.
    """
    known = condition_names()
    names: list[str] = []
    for p in _split([text]):
        names += list(known) if p == "all" else [p]
    names = list(dict.fromkeys(names))
    unknown = [n for n in names if n not in known]
    if not names or unknown:
        raise ValueError(f"{flag} {text!r}: unknown sensing condition(s) "
                         f"{', '.join(unknown) or repr(text)}; registered: {', '.join(known)}"
                         f"{'' if single else ' (all = every one)'}; a --plugin file can "
                         "register more")
    if single and len(names) != 1:
        raise ValueError(f"{flag} takes one sensing condition, got {', '.join(names)}")
    return names
