"""Output paths, checked before any work starts.

Every command that writes checks its outputs here first, so that a run never ends in a traceback
after its work is done (a sweep of every point, a bus's statistics), and no output replaces an
input (`hil log export v.mcap --out v.mcap`):

- an output directory (`--out DIR`) must be a directory or not exist yet, and the nearest directory
  that exists must take a new file (it is probed with a temporary file, which is removed);
- an output file (`--out FILE`, `--stats FILE`) must not be a directory, its directory must exist and
  take a new file, and an existing file must open for writing (appending nothing);
- a socket (`hil bus --channel PATH`) needs a directory that exists and takes a new file;
- no output file, nor any file a command writes into an output directory, may be (or resolve to, by a
  link or a relative path) one of the command's inputs.

A failed check raises `OutputError`, which the command line reports as one ``hil: error:`` line
naming the option and the path (exit code 2).
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

SOCKET_PATH_MAX = 107  # sun_path holds 108 bytes with the final NUL (Linux)


class OutputError(ValueError):
    """An output path that cannot be written, or that is an input."""


def _same_file(a: Path, b: Path) -> bool:
    try:
        return os.path.samefile(a, b)
    except OSError:  # one does not exist (yet): compare where they would be
        return Path(os.path.abspath(a)).resolve() == Path(os.path.abspath(b)).resolve()


def _reason(exc: OSError) -> str:
    return exc.strerror or type(exc).__name__


def _probe(directory: Path, option: str, path: Path) -> None:
    """Create and remove a temporary file in `directory`: the one test that every file system,
    permission, read-only mount and /proc answers truthfully (os.access does not, for root)."""
    try:
        fd, name = tempfile.mkstemp(prefix=".hil-write-check-", dir=directory)
    except OSError as exc:
        raise OutputError(f"{option} {path}: cannot create a file in {directory}: {_reason(exc)}") from None
    os.close(fd)
    os.unlink(name)


def _check_not_input(path: Path, option: str, inputs) -> None:
    for source in inputs:
        if source is not None and _same_file(path, Path(source)):
            raise OutputError(f"{option} {path}: this is the input {source}; writing it would destroy it "
                              f"(choose another output path)")


def check_dir(path: Path, option: str = "--out", inputs=(), files=()) -> Path:
    """An output directory: a directory (or one that can be made) that takes new files; `files` are
    the names the command writes into it, none of which may be an input. The directory is not made."""
    path = Path(path)
    if path.exists():
        if not path.is_dir():
            raise OutputError(f"{option} {path}: not a directory")
        existing = path
    else:
        existing = Path(os.path.abspath(path)).parent
        while not existing.exists():
            existing = existing.parent
        if not existing.is_dir():
            raise OutputError(f"{option} {path}: {existing} is not a directory")
    for name in files:
        target = path / name
        if target.is_dir():
            raise OutputError(f"{option} {path}: {target} is a directory, where the file {name} goes")
        _check_not_input(target, option, inputs)
    _probe(existing, option, path)
    return path


def check_file(path: Path, option: str = "--out", inputs=()) -> Path:
    """An output file: not an input, not a directory, in a directory that exists and takes files."""
    path = Path(path)
    _check_not_input(path, option, inputs)
    if path.is_dir():
        raise OutputError(f"{option} {path}: is a directory, not a file")
    parent = Path(os.path.abspath(path)).parent
    if not parent.is_dir():
        raise OutputError(f"{option} {path}: the directory {parent} does not exist")
    if path.exists():
        try:
            with open(path, "ab"):
                pass
        except OSError as exc:
            raise OutputError(f"{option} {path}: cannot write it: {_reason(exc)}") from None
    _probe(parent, option, path)
    return path


def check_socket(path: Path, option: str = "--channel") -> Path:
    """Where a bus's socket is to be made: its directory must exist and take new files."""
    path = Path(path)
    if path.is_dir():
        raise OutputError(f"{option} {path}: is a directory, not a socket path")
    if len(os.fsencode(os.path.abspath(path))) > SOCKET_PATH_MAX:
        raise OutputError(f"{option} {path}: longer than the {SOCKET_PATH_MAX} bytes a Unix socket's path may have")
    parent = Path(os.path.abspath(path)).parent
    if not parent.is_dir():
        raise OutputError(f"{option} {path}: the directory {parent} does not exist")
    _probe(parent, option, path)
    return path
