"""One output folder per run: a lock, a manifest of the run's own files, an INCOMPLETE marker.

Every command that writes a folder of results (simulate, sweep, reproduce, fatjax-tune,
fatjax-identify) and bench's JSON wraps its work, after its input is checked, in

    with run_dir(out, "--out", command="fatjax sweep ..."):
        ...  # every fatjax.util.io.atomic_* write below `out` is recorded

which promises:

- two runs into one folder at once: the second is refused with one line (OutputError, exit 2)
  naming the lock file `.fatjax.lock` and the holder's pid; a lock left by a process that no
  longer exists on this host is taken over;
- nothing stale: the folder's manifest `.fatjax-manifest.json` lists the files the last run
  wrote; when a new run ends, the files of the previous manifest that it did not write again
  are removed (only those: files the user put there are never touched), so an old sweep's
  figures do not sit beside the new sweep's;
- a run refused for its input (a ConfigError) or interrupted (Ctrl-C) before it wrote anything
  leaves the folder as it found it (a folder it created is removed, an earlier run's INCOMPLETE
  stays: that run is still unfinished), Ctrl-C while it claims the folder included;
- a run that ends early (an exception, Ctrl-C) leaves `INCOMPLETE`, a text file that says when
  the run started, what it was and which files it did finish; a killed run (a signal that cannot
  be caught) leaves it saying that it ran, without the list; a completed run removes it.
"""

from __future__ import annotations

import contextlib
import datetime
import json
import os
import socket
from collections.abc import Iterator
from pathlib import Path

from fatjax.util.io import OutputError, add_write_hook, atomic_write_text, remove_write_hook
from fatjax.util.schema import ConfigError

__all__ = ["INCOMPLETE", "LOCK", "MANIFEST", "RunDir", "abandon_all", "run_dir"]

LOCK = ".fatjax.lock"
MANIFEST = ".fatjax-manifest.json"
INCOMPLETE = "INCOMPLETE"
_OWN = (LOCK, MANIFEST, INCOMPLETE)
_ACTIVE: list[RunDir] = []  # entered and not yet left: what a hard exit (Ctrl-C, fatjax.util.interrupt) must settle


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, another user's
        return True
    return True


class RunDir:
    """The lock, manifest and marker of one run writing into `path` (see the module docstring)."""

    def __init__(self, path: str | os.PathLike[str], key: str, command: str = "", keep: tuple[str, ...] = ()):
        self.path, self.key, self.command, self.keep = Path(path), key, command, keep
        self.written: list[str] = []
        self.previous: list[str] = []
        self._locked = False
        self._marker: str | None = None  # the INCOMPLETE a previous run left, put back if this one leaves nothing
        self._started = ""

    # -------------------------------------------------------------- lock
    def _lock(self) -> None:
        lock = self.path / LOCK
        me = json.dumps({"pid": os.getpid(), "host": socket.gethostname(), "command": self.command})
        for _ in range(2):
            try:
                fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                try:
                    holder = json.loads(lock.read_text())
                    pid, host = int(holder["pid"]), str(holder["host"])
                except (OSError, ValueError, KeyError, TypeError):
                    pid, host = -1, ""
                if host == socket.gethostname() and pid > 0 and not _alive(pid):
                    with contextlib.suppress(OSError):  # the holder is gone: a stale lock
                        lock.unlink()
                    continue
                who = f"pid {pid} on {host}" if pid > 0 else "an unknown process"
                raise OutputError(f"{self.key}: {str(self.path)!r} is in use by another run ({who}; lock {str(lock)!r}); "
                                  "wait for it, choose another folder, or delete the lock if that run is gone") from None
            with os.fdopen(fd, "w") as fh:
                fh.write(me)
            self._locked = True
            return
        raise OutputError(f"{self.key}: cannot take the lock {str(lock)!r}")

    def _unlock(self) -> None:
        if self._locked:
            with contextlib.suppress(OSError):
                (self.path / LOCK).unlink()
            self._locked = False

    # -------------------------------------------------------------- manifest
    def _note(self, dest: Path) -> None:
        try:
            rel = dest.absolute().relative_to(self.path.absolute())
        except ValueError:
            return
        name = rel.as_posix()
        if name not in _OWN and name not in self.written:
            self.written.append(name)

    def _manifest(self, complete: bool) -> None:
        atomic_write_text(self.path / MANIFEST, json.dumps({"command": self.command, "complete": complete, "files": self.written}, indent=1) + "\n")

    def __enter__(self) -> RunDir:
        self._existed = self.path.exists()
        self.path.mkdir(parents=True, exist_ok=True)
        self._lock()
        _ACTIVE.append(self)  # from the lock on: a hard exit (Ctrl-C) in what follows still settles the folder
        try:
            with contextlib.suppress(OSError, UnicodeDecodeError):
                self._marker = (self.path / INCOMPLETE).read_text()
            with contextlib.suppress(OSError, ValueError, TypeError, AttributeError):
                old = json.loads((self.path / MANIFEST).read_text())
                self.previous = [f for f in old.get("files", []) if isinstance(f, str)]
            started = datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")
            self._started = started
            atomic_write_text(self.path / INCOMPLETE, f"started {started}: {self.command}\nrunning (pid {os.getpid()}); "
                              "if this file remains, the run was killed before it could say which files it finished "
                              f"({MANIFEST}, if any, may be an earlier run's)\n")
            add_write_hook(self._note)
        except BaseException:
            if self in _ACTIVE:
                _ACTIVE.remove(self)
            self._undo()
            raise
        return self

    def __exit__(self, kind: type[BaseException] | None, err: BaseException | None, tb: object) -> None:
        remove_write_hook(self._note)
        if self in _ACTIVE:
            _ACTIVE.remove(self)
        try:
            if kind is not None and issubclass(kind, (ConfigError, KeyboardInterrupt)) and not self.written:
                self._undo()  # refused or interrupted before anything was written: leave the folder as it was
            elif kind is None:
                self._remove_stale()
                self._manifest(True)
                with contextlib.suppress(OSError):
                    (self.path / INCOMPLETE).unlink()
            else:
                why = "interrupted" if issubclass(kind, KeyboardInterrupt) else f"{kind.__name__}: {str(err).splitlines()[0] if str(err) else ''}"
                done = ", ".join(self.written) or "none"
                self._manifest(False)
                atomic_write_text(self.path / INCOMPLETE, f"started {self._started}: {self.command}\nended early ({why}); "
                                  f"finished files: {done}; anything else this command writes is missing or from an earlier run\n")
        finally:
            self._unlock()

    def abandon(self) -> None:
        """Settle the folder at a hard exit (no unwinding): as found if nothing was written, else marked INCOMPLETE."""
        remove_write_hook(self._note)
        if not self.written:
            self._undo()
            return
        self._manifest(False)
        atomic_write_text(self.path / INCOMPLETE, f"started {self._started}: {self.command}\nended early (interrupted); "
                          f"finished files: {', '.join(self.written)}; anything else this command writes is missing or from an earlier run\n")
        self._unlock()

    def _undo(self) -> None:
        """The folder as this run found it: the previous run's INCOMPLETE put back (an earlier run that
        ended early is still unfinished), else none; the lock released; a folder it created removed."""
        with contextlib.suppress(OSError):
            if self._marker is not None:
                atomic_write_text(self.path / INCOMPLETE, self._marker)
            else:
                (self.path / INCOMPLETE).unlink()
        self._unlock()
        if not self._existed:
            with contextlib.suppress(OSError):
                self.path.rmdir()

    def _remove_stale(self) -> None:
        """Delete the previous run's files that this run did not write again (only files the manifest lists)."""
        root = self.path.absolute()
        for name in self.previous:
            if name in self.written or name in _OWN or name in self.keep:
                continue
            p = (self.path / name).absolute()
            if root not in p.parents or ".." in Path(name).parts:  # a manifest cannot send us outside the folder
                continue
            if p.is_file() or p.is_symlink():
                with contextlib.suppress(OSError):
                    p.unlink()


def abandon_all() -> None:
    """Settle every folder still claimed (called by fatjax.util.interrupt before os._exit)."""
    while _ACTIVE:
        _ACTIVE.pop().abandon()


@contextlib.contextmanager
def run_dir(path: str | os.PathLike[str] | None, key: str, command: str = "", keep: tuple[str, ...] = ()) -> Iterator[RunDir | None]:
    """RunDir(path, key, command, keep) as a context; a no-op for path None (a command told not to write).
    keep: names never removed as stale (a checkpoint that a resumed run may not rewrite)."""
    if path is None:
        yield None
        return
    with RunDir(path, key, command, keep) as rd:
        yield rd
