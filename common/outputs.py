"""Output paths, checked before anything starts.

Every command that writes a file (a log, figures, exported tables) resolves its output
here first, so a bad path is one clear :class:`~delayfleet.errors.OutputError` (exit
code 2 in the CLI) before a simulation runs or a fleet spawns a single child, never a
traceback at the end.

- :func:`reserve_file` creates the file *exclusively* (``O_CREAT | O_EXCL``): an existing
  file is refused unless ``force``, and two runs can never write the same file.
- :func:`reserve_default_log` picks ``logs/<base>.mcap``, ``logs/<base>-1.mcap``, ... and
  creates the first free one exclusively, so two runs started in the same instant get
  two logs.
- :func:`release_if_empty` removes a reserved file that nothing was written to (a run
  that failed to start leaves no empty log behind).
- :func:`prepare_dir` checks (and makes) an output folder.
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path

from delayfleet.errors import OutputError

__all__ = [
    "check_dir",
    "prepare_dir",
    "release",
    "release_if_empty",
    "reserve_default_log",
    "reserve_file",
]


def _why(exc: OSError) -> str:
    return exc.strerror or type(exc).__name__


_CREATED: set[Path] = set()
"""The folders this process made for a reserved file (a release may remove them again)."""


def _make_parent(path: Path, what: str) -> None:
    parent = path.parent
    for p in (parent, *parent.parents):  # the nearest existing ancestor must be a folder
        if p.exists():
            if not p.is_dir():
                raise OutputError(f"{what} {path}: {p} is a file, not a folder")
            break
    try:
        missing = [q for q in (parent, *parent.parents) if not q.exists()]
        parent.mkdir(parents=True, exist_ok=True)
        _CREATED.update(q.resolve() for q in missing)  # every level made here
    except OSError as exc:
        raise OutputError(
            f"{what} {path}: cannot create the folder {parent}: {_why(exc)}"
        ) from None


def reserve_file(
    path: str | Path, *, force: bool = False, what: str = "--out", force_hint: str = "--force"
) -> Path:
    """Create ``path`` (and its folders) for writing, before anything else happens.

    Parameters
    ----------
    path: the file to write.
    force: allow an existing file (it is kept as it is until the writer replaces it).
    what: how the message names the path (the option that gave it).
    force_hint: how the message names the way to overwrite (the API's ``force=True``).

    Returns
    -------
    The path. Without ``force`` it now exists, empty, created by this call alone.

    Raises
    ------
    OutputError: the path is a folder, exists (without ``force``), or cannot be written.
    """
    p = Path(path)
    if p.is_dir():
        raise OutputError(f"{what} {p} is a folder; give a file name, e.g. {p / 'run.mcap'}")
    _make_parent(p, what)
    flags = os.O_WRONLY | os.O_CREAT | (0 if force else os.O_EXCL)
    try:
        fd = os.open(p, flags, 0o644)
    except FileExistsError:
        raise OutputError(
            f"{what} {p} exists; pass {force_hint} to overwrite it, or choose another name"
        ) from None
    except OSError as exc:
        raise OutputError(f"{what} {p}: cannot write: {_why(exc)}") from None
    os.close(fd)
    return p


def reserve_default_log(base: str, folder: str | Path = "logs") -> Path:
    """``folder/<base>.mcap``, or ``<base>-1.mcap``, ``-2``... : the first name that this
    call could create exclusively (never one that another run holds)."""
    k = 0
    while True:
        name = f"{base}.mcap" if k == 0 else f"{base}-{k}.mcap"
        try:
            return reserve_file(Path(folder) / name, what="log")
        except OutputError:
            if not (Path(folder) / name).exists():
                raise  # not a name clash: the folder itself cannot be written
            k += 1


def release(path: Path) -> None:
    """Remove the reserved file ``path``, and each folder above it that this process made
    for it and that is empty now, innermost first (a failed start left an empty
    ``logs/``, or ``a/b/`` of ``--out a/b/run.mcap``)."""
    with contextlib.suppress(OSError):
        path.unlink(missing_ok=True)
        parent = path.parent.resolve()
        for q in (parent, *parent.parents):
            if q not in _CREATED or any(q.iterdir()):
                break
            q.rmdir()
            _CREATED.discard(q)


def release_if_empty(path: Path) -> None:
    """:func:`release` ``path`` if it is an empty file (reserved, then never written)."""
    with contextlib.suppress(OSError):
        if path.is_file() and path.stat().st_size == 0:
            release(path)


def check_dir(path: str | Path, *, what: str) -> Path:
    """Check, without creating anything, that the folder ``path`` can be made or written
    into (for work that creates it only once it has something to put there).

    Raises
    ------
    OutputError: ``path`` or its nearest existing ancestor is a file, or that ancestor
    cannot be written into.
    """
    p = Path(path)
    for q in (p, *p.parents):  # the nearest existing one
        if q.exists():
            if not q.is_dir():
                where = f"{p} is a file" if q == p else f"{p}: {q} is a file, not a folder"
                raise OutputError(f"{what} {where}; give a folder (it is created if missing)")
            if not os.access(q, os.W_OK | os.X_OK):
                raise OutputError(f"{what} {p}: cannot write into {q}: permission denied")
            break
    return p


def prepare_dir(path: str | Path, *, what: str) -> Path:
    """Make the output folder ``path`` (and its parents) and check it can be written.

    Raises
    ------
    OutputError: ``path`` is an existing file, or the folder cannot be made or written.
    """
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise OutputError(f"{what} {p} is a file; give a folder (it is created if missing)")
    for q in p.parents:
        if q.exists():
            if not q.is_dir():
                raise OutputError(f"{what} {p}: {q} is a file, not a folder")
            break
    try:
        p.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError(f"{what} {p}: cannot create the folder: {_why(exc)}") from None
    if not os.access(p, os.W_OK | os.X_OK):
        raise OutputError(f"{what} {p}: cannot write into the folder: permission denied")
    return p
