"""Extensions on the command line: ``--plugin`` files and modules, and ``--shield`` lists.

A researcher's filter, scenario or metric is one file that registers itself
(:func:`safety.register_filter`, :func:`unicycle_env.scenarios.register_scenario`,
:func:`train.metrics.register_metric`). ``unicycle eval|compare|certify|train --plugin
my_filter.py`` imports it before the options are checked, so its names are valid there;
``--plugin`` takes a file path or a dotted module name, repeated or comma-separated. The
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

from safety.base import SHIELD_ALIASES, filter_names

__all__ = ["plugin_field", "load_plugins", "parse_shields", "SHIELD_HELP", "PLUGIN_HELP",
           "ENV_VAR"]

ENV_VAR = "UNICYCLE_PLUGINS"

SHIELD_HELP = ("safety filter(s), a comma list of registered names (none, avoidance, or a "
               "--plugin's; 'on' = avoidance, 'off' = none, 'both' = avoidance,none)")


PLUGIN_HELP = ("comma-separated files (path.py) or modules that register safety filters, "
               f"scenarios or metrics, imported before the options are checked (also ${ENV_VAR})")


def plugin_field():
    """The ``--plugin`` option of a command's options dataclass (recorded with the run's
    options, so a resumed run must load the same plugins)."""
    import dataclasses

    return dataclasses.field(default="", metadata={"help": PLUGIN_HELP,
                                                   "metavar": "FILE_OR_MODULE"})


def _split(items: Iterable[str]) -> list[str]:
    return [p.strip() for item in items for p in str(item).split(",") if p.strip()]


def load_plugins(specs: Iterable[str] = ()) -> list[str]:
    """Import every plugin of ``specs`` and of ``$UNICYCLE_PLUGINS`` (once each) and return
    their names. A path ending in ``.py`` is imported as a file; anything else as a module.

    Raises:
        ValueError: a file that does not exist, a module that cannot be found, or a plugin that
            raised while importing (its error named).
    """
    names = _split(specs) + _split([os.environ.get(ENV_VAR, "")])
    loaded = []
    for spec in dict.fromkeys(names):
        try:
            if spec.endswith(".py") or os.sep in spec or "/" in spec:
                path = Path(spec).expanduser().resolve()
                if not path.is_file():
                    raise ValueError(f"--plugin {spec!r}: no such file")
                key = "unicycle_plugin_" + hashlib.sha1(str(path).encode()).hexdigest()[:12]
                if key not in sys.modules:
                    module_spec = importlib.util.spec_from_file_location(key, path)
                    module = importlib.util.module_from_spec(module_spec)
                    sys.modules[key] = module
                    try:
                        module_spec.loader.exec_module(module)
                    except BaseException:
                        del sys.modules[key]
                        raise
            else:
                importlib.import_module(spec)
        except ValueError:
            raise
        except ModuleNotFoundError as exc:
            raise ValueError(f"--plugin {spec!r}: module not found ({exc})") from None
        except Exception as exc:
            raise ValueError(f"--plugin {spec!r} failed to import: {type(exc).__name__}: "
                             f"{exc}") from None
        loaded.append(spec)
    return loaded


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
