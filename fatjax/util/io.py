"""Output paths checked before any work, and every output file written atomically.

`check_output_dir(path, key)` / `check_output_file(path, key)` run before compiling or
simulating; they raise `OutputError` (a ConfigError: the command line prints one line
naming `key` and exits 2). They create nothing that stays behind: writability is probed
with a temporary file in the nearest existing folder (`os.access` says yes to root even
under /proc or on a read-only mount).

`atomic_write_text`, `atomic_write_bytes`, `atomic_savez` and `atomic_savefig` write a
temporary file in the destination's folder, fsync it and `os.replace` it onto the
destination, so a reader (or a crash, or Ctrl-C) sees the old file or the new one, never
half of one. The destination's folder must exist.
"""

from __future__ import annotations

import contextlib
import math
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

from fatjax.util.schema import ConfigError

__all__ = [
    "OutputError", "add_write_hook", "atomic_savefig", "atomic_savez", "atomic_write_bytes", "atomic_write_text",
    "check_output_dir", "check_output_file", "path_argument", "remove_temporaries", "remove_write_hook",
]


class OutputError(ConfigError):
    """An output path that cannot be written; str(err) is one line naming the option or key."""


def path_argument(text: str) -> Path:
    """argparse `type=` for a path option: an empty string is refused (argparse names the option
    in its one-line error), where `Path("")` would silently mean the current directory."""
    import argparse

    if text.strip() == "":
        raise argparse.ArgumentTypeError("empty path; give a directory or file name")
    return Path(text)


def _as_path(path: str | os.PathLike[str], key: str) -> Path:
    text = os.fspath(path)
    if not isinstance(text, str) or text.strip() == "":
        raise OutputError(f"{key}: empty path; give a directory or file name")
    if "\x00" in text:
        raise OutputError(f"{key}: path contains a NUL character")
    _check_name_lengths(Path(text), key)
    return Path(text)


def _check_name_lengths(p: Path, key: str) -> None:
    """Each component within NAME_MAX and the whole within PATH_MAX (else mkdir or open fail late, with a traceback)."""
    name_max, path_max = 255, 4096
    with contextlib.suppress(OSError, ValueError, AttributeError):
        base = _nearest_existing(p)
        base = base if base.is_dir() else base.parent
        name_max, path_max = os.pathconf(base, "PC_NAME_MAX"), os.pathconf(base, "PC_PATH_MAX")
    for part in p.parts:
        if len(os.fsencode(part)) > name_max:
            raise OutputError(f"{key}: the name {part[:24]!r}... is {len(os.fsencode(part))} bytes long, beyond this file system's {name_max}")
    if len(os.fsencode(str(p.absolute()))) >= path_max:
        raise OutputError(f"{key}: the path is {len(os.fsencode(str(p.absolute())))} bytes long, beyond this file system's {path_max}")


def _nearest_existing(path: Path) -> Path:
    p = path.absolute()
    while not p.exists():
        if p.is_symlink():  # a dangling link: creating through it would go somewhere else
            return p
        p = p.parent
    return p


def _probe_writable(folder: Path, key: str, shown: Path) -> None:
    """Create and remove a temporary file in `folder`; OutputError if that fails."""
    try:
        fd, tmp = tempfile.mkstemp(dir=folder, prefix=".fatjax-probe-")
    except OSError as err:
        raise OutputError(f"{key}: {str(shown)!r} is not writable ({err.strerror or err})") from None
    os.close(fd)
    with contextlib.suppress(OSError):
        os.unlink(tmp)


def _check_folder_chain(path: Path, key: str, shown: Path) -> None:
    """`path` is a directory that exists or can be created: its nearest existing ancestor is a writable directory."""
    base = _nearest_existing(path)
    if not base.is_dir():
        kind = "a dangling link" if base.is_symlink() and not base.exists() else "not a directory"
        raise OutputError(f"{key}: {str(base)!r} is {kind}, so {str(shown)!r} cannot be created")
    _probe_writable(base, key, shown)


def check_output_dir(path: str | os.PathLike[str], key: str, files: tuple[str, ...] | list[str] = ()) -> Path:
    """Check that `path` is (or can become) a writable directory, and that none of `files`
    (names inside it that will be written) is a directory. Returns the Path. Creates nothing."""
    p = _as_path(path, key)
    if p.exists() and not p.is_dir():
        raise OutputError(f"{key}: {str(p)!r} exists and is not a directory")
    _check_folder_chain(p, key, p)
    for name in files:
        target = p / name
        _check_name_lengths(target, key)
        if target.is_dir():
            raise OutputError(f"{key}: {str(target)!r} is a directory; it would be overwritten by a file")
        if target.is_symlink() and not target.exists():
            raise OutputError(f"{key}: {str(target)!r} is a dangling link")
    return p


def check_output_file(path: str | os.PathLike[str], key: str, create_parent: bool = True) -> Path:
    """Check that `path` names a file that can be written (its folder exists, or can be created
    when create_parent, and is writable; the path is not a directory). Returns the Path. Creates nothing."""
    p = _as_path(path, key)
    if not create_parent and not p.parent.is_dir():
        raise OutputError(f"{key}: directory {str(p.parent)!r} does not exist")
    if p.is_dir() or os.fspath(path).endswith(os.sep):
        raise OutputError(f"{key}: {str(p)!r} is a directory; give a file name")
    if p.exists() and not p.is_file():
        raise OutputError(f"{key}: {str(p)!r} exists and is not a regular file")
    if p.is_symlink() and not p.exists():
        raise OutputError(f"{key}: {str(p)!r} is a dangling link")
    _check_folder_chain(p.parent, key, p)
    return p


_WRITE_HOOKS: list[Any] = []  # called with each destination written (fatjax.util.rundir's manifests)


def add_write_hook(hook: Any) -> None:
    """Call hook(dest: Path) after every atomic write (fatjax.util.rundir records its run's files)."""
    _WRITE_HOOKS.append(hook)


def remove_write_hook(hook: Any) -> None:
    with contextlib.suppress(ValueError):
        _WRITE_HOOKS.remove(hook)


_ACTIVE_TEMPS: set[str] = set()  # temporaries being written (removed on Ctrl-C: fatjax.util.interrupt)


def remove_temporaries() -> None:
    """Delete the temporary files of atomic writes still in progress (before a hard exit)."""
    for tmp in list(_ACTIVE_TEMPS):
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        _ACTIVE_TEMPS.discard(tmp)


@contextlib.contextmanager
def _atomic(path: str | os.PathLike[str], mode: str) -> Iterator[IO[Any]]:
    dest = Path(path)
    fd, tmp = tempfile.mkstemp(dir=dest.parent, prefix=f".{dest.name}.", suffix=".tmp")
    _ACTIVE_TEMPS.add(tmp)
    try:
        with os.fdopen(fd, mode) as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, 0o666 & ~_UMASK)
        os.replace(tmp, dest)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    finally:
        _ACTIVE_TEMPS.discard(tmp)
    with contextlib.suppress(OSError):  # make the rename itself durable
        dfd = os.open(dest.parent, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
    for hook in list(_WRITE_HOOKS):
        hook(dest)


def _read_umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


_UMASK = _read_umask()  # once, at import: os.umask is process-wide


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> Path:
    with _atomic(path, "wb") as fh:
        fh.write(data)
    return Path(path)


def atomic_write_text(path: str | os.PathLike[str], text: str) -> Path:
    with _atomic(path, "w") as fh:
        fh.write(text)
    return Path(path)


def atomic_savez(path: str | os.PathLike[str], **arrays: Any) -> Path:
    """np.savez_compressed(path, **arrays), atomically; `path` is used as given (no .npz appended)."""
    import numpy as np

    with _atomic(path, "wb") as fh:
        np.savez_compressed(fh, **arrays)
    return Path(path)


def atomic_savefig(fig: Any, path: str | os.PathLike[str], **kwargs: Any) -> Path:
    """fig.savefig(path, **kwargs), atomically; the format comes from the suffix (default png)."""
    kwargs.setdefault("format", Path(path).suffix.lstrip(".").lower() or "png")
    with _atomic(path, "wb") as fh:
        fig.savefig(fh, **kwargs)
    return Path(path)


def json_safe(obj: Any) -> Any:
    """Replace non-finite floats with None (JSON has no inf/NaN)."""
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj
