"""Output files and folders of the ``unicycle`` commands.

* Atomic writes: a temporary file in the same folder, then a rename, so a reader sees the old
  file or the new one, never half of one. Files get the mode the user's umask gives (0644
  under umask 022), like any file the user creates.
* Self-checking JSON: every JSON file carries ``"schema_version"`` and ``"sha256"``, the hash
  of a canonical JSON of its other content; :func:`read_json` refuses a file whose content no
  longer matches (edited by hand or damaged).
* Output folders: :func:`validate_out` checks that ``--out`` is, or can be made, a writable
  folder before any work; :func:`claim_out` also refuses a folder holding another run's outputs
  (JSON outputs record the ``"command"`` and ``"args"`` of their run) unless ``overwrite``.
* Checkpoints: :func:`write_checkpoint` / :func:`read_checkpoint` record the run's arguments;
  a checkpoint of other arguments, or one that fails its hash, is an error, never silently
  resumed or dropped.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path

from unicycle_env.agents.runfiles import SCHEMA_VERSION, _plain, content_hash, read_json

__all__ = ["SCHEMA_VERSION", "atomic_write_bytes", "atomic_write_text", "atomic_write_json",
           "policy_fingerprint", "read_json", "content_hash", "validate_out", "claim_out",
           "remove_outputs", "remove_folders", "run_record", "differences", "write_checkpoint",
           "read_checkpoint", "Throttled", "RUN_FILES"]

_MISSING = object()


def _file_mode() -> int:
    """``0o666`` less the process umask (read without changing it for long)."""
    mask = os.umask(0o077)
    os.umask(mask)
    return 0o666 & ~mask


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (a reader sees the old file or the new, never half),
    with the mode the umask gives."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, _file_mode())  # mkstemp creates 0600
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """Write UTF-8 text atomically."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path: str | os.PathLike, obj: dict) -> Path:
    """Write a JSON object atomically, adding ``"schema_version"`` and ``"sha256"``."""
    payload = {"schema_version": SCHEMA_VERSION, **obj}
    payload.pop("sha256", None)
    payload["sha256"] = content_hash(payload)
    return atomic_write_text(path, json.dumps(payload, indent=2, sort_keys=False) + "\n")


# --- output folders --------------------------------------------------------------------------
def _probe(folder: Path) -> None:
    fd, tmp = tempfile.mkstemp(prefix=".write-probe.", suffix=".tmp", dir=folder)
    os.close(fd)
    os.unlink(tmp)


def validate_out(path: str | os.PathLike, flag: str = "--out") -> Path:
    """``path`` as a folder outputs can be written to: it is a writable folder, or it can be
    created (a file is created in it and removed; folders made for the test are removed again).
    ``ValueError`` with one line naming ``flag`` and why otherwise (an empty path too: it
    would write into the current folder unasked)."""
    if not str(path).strip():
        raise ValueError(f"{flag} must name a folder, got an empty path")
    path = Path(path)
    where = f"{flag} {path}"
    try:
        if path.exists():
            if not path.is_dir():
                kind = "a file" if path.is_file() else "a device or other special file"
                raise ValueError(f"{where} is {kind}, not a folder")
            try:
                _probe(path)
            except OSError as exc:
                raise ValueError(f"{where} is not writable: {exc.strerror or exc}") from None
            return path
        if path.is_symlink():
            raise ValueError(f"{where} is a broken symbolic link")
        ancestor = path.parent
        while not ancestor.exists() and ancestor != ancestor.parent:
            ancestor = ancestor.parent
        if ancestor.exists() and not ancestor.is_dir():
            raise ValueError(f"{where} cannot be created: {ancestor} is a file, not a folder")
        made = []
        try:
            for folder in reversed([path, *path.parents]):
                if not folder.exists():
                    folder.mkdir()
                    made.append(folder)
            _probe(path)
        except OSError as exc:
            raise ValueError(f"{where} cannot be created: {exc.strerror or exc}") from None
        finally:
            for folder in reversed(made):
                try:
                    folder.rmdir()
                except OSError:
                    pass
        return path
    except OSError as exc:
        raise ValueError(f"{where}: {exc.strerror or exc}") from None


def run_record(command: str, args: dict) -> dict:
    """The ``"command"`` and ``"args"`` keys every run output and checkpoint records."""
    return {"command": command, "args": _plain(args)}


_FLAGS = {"scenario_options": "--option", "hyperparameters": "--hp/--config"}


def _flag(key: str) -> str:
    if key.startswith("--"):
        return key
    return _FLAGS.get(key, "--" + key.replace("_", "-"))


def _show(value: object) -> str:
    if value is _MISSING:
        return "(none)"
    if value is None:
        return "(default)"
    if isinstance(value, str):
        return value
    return json.dumps(value)


def differences(saved: dict, current: dict, limit: int = 4) -> str:
    """``"--episodes 4 there, 8 here; ..."``: the options that differ, in a few words (keys
    are option names with underscores, or shown as they are when they start with ``--``)."""
    saved, current = _plain(saved), _plain(current)
    keys = list(current) + [k for k in saved if k not in current]
    diffs = [f"{_flag(k)} {_show(saved.get(k, _MISSING))} "
             f"there, {_show(current.get(k, _MISSING))} here"
             for k in keys if saved.get(k, _MISSING) != current.get(k, _MISSING)]
    if len(diffs) > limit:
        diffs = diffs[:limit] + [f"and {len(diffs) - limit} more"]
    return "; ".join(diffs)


def _existing(out: Path, files: Sequence[str]) -> list[Path]:
    found = []
    for name in files:
        found += sorted(out.glob(name)) if any(c in name for c in "*?[") else [out / name]
    return [p for p in found if p.is_file()]


def remove_outputs(out: str | os.PathLike, files: Sequence[str]) -> list[Path]:
    """Delete the files ``files`` (names or glob patterns relative to ``out``) that exist."""
    gone = _existing(Path(out), files)
    for p in gone:
        p.unlink()
    return gone


def remove_folders(out: str | os.PathLike, names: Sequence[str]) -> None:
    """Delete the sub-folders ``names`` of ``out`` that exist (a symbolic link is unlinked, not
    followed): the folders an ``--overwrite`` replaces (``tb/``, ``trials/``, ...)."""
    for name in names:
        path = Path(out) / name
        if path.is_symlink():
            path.unlink()
        elif path.is_dir():
            shutil.rmtree(path)


RUN_FILES = {"args.json": "train", "run.json": "train", "summary.json": None,
             "checkpoint.json": None, "compare.json": "compare", "certify.json": "certify",
             "filters.json": "certify", "sweep.json": "sweep", "bench.json": "bench",
             "designs.json": "demo"}
"""The files that mark a folder as the run folder of one of the commands (``None``: the file
records which, in its ``"command"``): a command refuses an ``--out`` holding another command's,
``--overwrite`` or not (it deletes only its own outputs)."""


def _refuse_other_commands(out: Path, command: str, files: Sequence[str], flag: str) -> None:
    own = {p.relative_to(out).as_posix() for p in _existing(out, files)}
    for name, owner in RUN_FILES.items():
        path = out / name
        if name in own or not path.is_file():
            continue
        if owner is None:
            try:
                owner = json.loads(path.read_text()).get("command")
            except (OSError, ValueError, AttributeError):
                owner = None
        if owner == command:
            continue
        raise ValueError(f"{flag} {out} holds the outputs of unicycle {owner or 'another run'} "
                         f"({name}), not of unicycle {command}; choose another {flag} "
                         "(--overwrite deletes only the outputs of this command)")


def claim_out(out: str | os.PathLike, *, command: str, args: dict, files: Sequence[str],
              overwrite: bool = False, flag: str = "--out") -> Path:
    """Validate ``out`` (:func:`validate_out`) and make sure it holds no other run's outputs.

    ``files`` are the names (or glob patterns) a run of ``command`` writes into ``out``. The
    JSON ones record ``"command"`` and ``"args"``: outputs of the same command and arguments
    are this run's (to resume or redo); other arguments, a file that fails its checks, or
    outputs of ours that record no arguments are an error naming the folder and the differing
    options, unless ``overwrite``, which deletes them. Call it once every other option is
    checked and before any work.
    """
    out = validate_out(out, flag)
    _refuse_other_commands(out, command, files, flag)
    if overwrite:
        remove_outputs(out, files)
        return out
    present = _existing(out, files)
    hint = f"give --overwrite to replace the outputs in {flag} {out}, or choose another {flag}"
    current = _plain(args)
    recorded = False
    for p in present:
        if p.suffix != ".json":
            continue
        data = read_json(p, f"an output of an earlier run in {flag} {out}; {hint}")
        if "args" not in data:
            continue
        recorded = True
        if data.get("command") != command:
            raise ValueError(f"{flag} {out} holds the outputs of unicycle "
                             f"{data.get('command')} ({p.name}), not of unicycle {command}; "
                             f"{hint}")
        if data["args"] != current:
            raise ValueError(f"{flag} {out} holds the outputs of a run with other options "
                             f"({p.name}: {differences(data['args'], current)}); {hint}")
    if present and not recorded:
        names = ", ".join(str(p.relative_to(out)) for p in present[:3])
        more = f" and {len(present) - 3} more" if len(present) > 3 else ""
        raise ValueError(f"{flag} {out} holds outputs of another run ({names}{more}) that do "
                         f"not record its options; {hint}")
    return out


# --- checkpoints -----------------------------------------------------------------------------
def write_checkpoint(path: str | os.PathLike, command: str, args: dict, state: dict) -> Path:
    """Write a checkpoint of a run of ``command`` with ``args``: ``state`` plus the record and
    the content hash :func:`read_checkpoint` verifies."""
    return atomic_write_json(path, {**run_record(command, args), **state})


class Throttled:
    """A write (a checkpoint's) done at most every so often: :meth:`touch` after each change
    writes when the last write is ``min_interval`` seconds old, or ``share``⁻¹ times as old as
    it took (so writing a large checkpoint costs at most about ``share`` of the run's time);
    :meth:`flush` writes what is pending — call it when the work ends, also on an exception or
    an interrupt (``with`` does). Only a process killed outright loses the changes of its last
    interval, which a resumed run redoes (the same units, the same results)."""

    def __init__(self, write: Callable[[], object], min_interval: float = 1.0,
                 share: float = 0.05) -> None:
        self.write, self.min_interval, self.share = write, min_interval, share
        self.last, self.cost, self.pending = -math.inf, 0.0, False

    def touch(self) -> None:
        """Note a change; write it now if the last write is old enough (class docstring)."""
        self.pending = True
        if time.monotonic() - self.last >= max(self.min_interval, self.cost / self.share):
            self.flush()

    def flush(self) -> None:
        """Write what is pending, if anything."""
        if not self.pending:
            return
        t0 = time.monotonic()
        self.write()
        self.last = time.monotonic()
        self.cost, self.pending = self.last - t0, False

    def __enter__(self) -> Throttled:
        return self

    def __exit__(self, *exc: object) -> None:
        self.flush()


def read_checkpoint(path: str | os.PathLike, command: str, args: dict,
                    required: tuple[str, ...] = ()) -> dict | None:
    """The checkpoint at ``path`` of a run of ``command`` with ``args``, or ``None`` if there is
    none. ``ValueError`` (one line saying which) if it is corrupted, of another schema version,
    edited (its sha256 does not match), or of other arguments."""
    path = Path(path)
    if not path.exists():
        return None
    what = (f"the checkpoint of a unicycle {command} run; give --overwrite or delete it to "
            "start over")
    data = read_json(path, what, ("command", "args", *required))
    if data["command"] != command:
        raise ValueError(f"{path} is a checkpoint of unicycle {data['command']}, not of "
                         f"unicycle {command} ({what})")
    if data["args"] != _plain(args):
        raise ValueError(f"{path} is the checkpoint of a run with other options "
                         f"({differences(data['args'], args)}); {what}")
    return data


def policy_fingerprint(policy: str) -> str | None:
    """sha256 of a policy given as a path (an SB3 model file, or a run folder's ``model.zip``
    and ``normalization.json``, or a BenchMARL run's ``policy.pt``), so that a resumed
    evaluation cannot mix two models saved under one path; ``None`` for a built-in policy
    name."""
    import hashlib

    path = Path(policy)
    if not path.exists():
        return None
    files = [path] if path.is_file() else [path / n for n in ("model.zip", "normalization.json",
                                                               "policy.pt")]
    h = hashlib.sha256()
    for f in files:
        if f.is_file():
            h.update(f.name.encode() + b"\0" + f.read_bytes())
    return h.hexdigest()
