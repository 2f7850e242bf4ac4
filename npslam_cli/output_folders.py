"""Output folders written atomically: into a temporary folder beside the target, renamed at the end
(`output_folder`, `write_atomic`), one writer at a time (`output_lock`), signals held while it
renames, the temporaries of a killed run cleaned up, and a failed write as a one-line OutputError."""

from __future__ import annotations

import errno
import fcntl
import os
import re
import shutil
import signal
import uuid
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager, suppress
from pathlib import Path

from npslam_cli.errors import OutputBusyError, OutputError, OutputExistsError

# the temporary names beside an output: `.NAME.partial-PID-HEX` (being written), `.NAME.old-PID-HEX` (the
# output --force replaces, removed right after), `.NAME.lock` (held while a process writes NAME)
_TEMP = re.compile(r"\.(?P<name>.+)\.(?:partial|old)-(?P<pid>\d+)-[0-9a-f]{8}")


def check_output(out: Path, inputs: Iterable[Path] = (), force: bool = False) -> None:
    """Refuse an output that is, contains or lies inside an input, one under a file, or (without force) one
    that exists; called before any work so a mistake costs nothing."""
    out = Path(out)
    real = Path(os.path.realpath(out))
    for p in inputs:
        inp = Path(os.path.realpath(p))
        if real == inp:
            named = "" if str(p) == str(out) else f" ({p})"
            raise OutputError(out, f"is also an input{named}: choose another output folder")
        if inp.is_relative_to(real):
            raise OutputError(out, f"contains the input {p}: choose an output folder outside it")
        if real.is_relative_to(inp):
            raise OutputError(out, f"lies inside the input {p}: choose an output folder outside it")
    for parent in real.parents:
        if parent.exists():
            if not parent.is_dir():
                raise OutputError(out, f"{parent} is a file, not a folder: the output cannot go under it")
            break
    if (out.exists() or out.is_symlink()) and not force:
        raise OutputExistsError(out)


# what an OSError while writing says of the output's file system (the hint of its one line)
_WRITE_ERRORS = {errno.ENOSPC: "free some space, or choose an output on another file system",
                 errno.EDQUOT: "free some space, or choose an output on another file system",
                 errno.EROFS: "choose an output on a writable file system"}


_ERRNO_TEXT = re.compile(r"\[errno (\d+)\]", re.IGNORECASE)


def write_failure(out: Path, exc: OSError, setup: bool = False) -> OutputError | None:
    """The OutputError for an OSError met while writing `out` (a full or read-only file system: pyarrow gives
    the errno only in its text), or None for another OSError (a reader's, which says so itself). `setup`:
    creating the output's folder, lock or temporary folder, where every OSError is the output's."""
    code = exc.errno
    if code is None:
        m = _ERRNO_TEXT.search(str(exc))
        code = int(m.group(1)) if m else None
    if code in _WRITE_ERRORS:
        return OutputError(out, f"cannot be written: {os.strerror(code)} ({_WRITE_ERRORS[code]}); nothing was written "
                           "and an earlier output is kept")
    if setup:
        why = os.strerror(code) if code is not None else str(exc)
        return OutputError(out, f"cannot be written: {why} (choose an output where you may write)")
    return None


@contextmanager
def writing(out: Path, setup: bool = False) -> Iterator[None]:
    """OSErrors of writing `out` (see `write_failure`) as the project's OutputError."""
    try:
        yield
    except OSError as exc:
        err = write_failure(out, exc, setup)
        if err is None:
            raise
        raise err from exc


@contextmanager
def output_lock(out: Path) -> Iterator[None]:
    """Hold the output's lock (`.NAME.lock` beside it) for the block: OutputBusyError when another npslam
    process holds it (one writer of an output at a time, also for a sweep's folder that many steps write)."""
    out = Path(out)
    with writing(out, setup=True):
        out.parent.mkdir(parents=True, exist_ok=True)
        fd = _lock(out)
    try:
        yield
    finally:
        _unlock(out, fd)


def _lock(out: Path) -> int | None:
    """An exclusive lock on `.NAME.lock` beside the output (released by the kernel if the process dies);
    OutputBusyError when another process holds it; None where the file system has no locks."""
    path = out.parent / f".{out.name}.lock"
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise OutputBusyError(out) from None
        except OSError:  # no locking here (some network file systems): the final rename still refuses a clash
            os.close(fd)
            return None
        try:  # the holder before us removes the file when it is done: then lock the file that is there now
            if os.fstat(fd).st_ino == os.stat(path).st_ino:
                os.ftruncate(fd, 0)
                os.write(fd, f"{os.getpid()}\n".encode())
                return fd
        except FileNotFoundError:
            pass
        os.close(fd)


def _unlock(out: Path, fd: int | None) -> None:
    if fd is None:
        return
    with _signals_blocked(), suppress(FileNotFoundError):
        os.unlink(out.parent / f".{out.name}.lock")  # while still holding it, so no one locks a removed file
    os.close(fd)


def _alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    else:
        with suppress(FileNotFoundError):
            path.unlink()


def stale_temporaries(out: Path) -> list[Path]:
    """The `.NAME.partial-*` / `.NAME.old-*` of this output whose process is gone (killed, or lost power)."""
    out = Path(out)
    if not out.parent.is_dir():
        return []
    found = []
    for p in out.parent.iterdir():
        m = _TEMP.fullmatch(p.name)
        if m and m["name"] == out.name and not _alive(int(m["pid"])):
            found.append(p)
    return sorted(found)


@contextmanager
def _signals_blocked() -> Iterator[None]:
    """Hold SIGINT/SIGTERM/SIGHUP back while a temporary folder is removed, so the cleanup runs to its end."""
    sigs = {signal.SIGINT, signal.SIGTERM, signal.SIGHUP}
    old = signal.pthread_sigmask(signal.SIG_BLOCK, sigs)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


def write_atomic(out: Path, inputs: list[Path], force: bool, write: Callable[[Path], None]) -> None:
    """`write(tmp)` a temporary file beside `out`, then move it to `out`: never over an input, never over an
    existing file without `force` (checked before any work and again at the rename, which a hard link makes
    refuse an existing file), nothing left behind on an error or Ctrl-C."""
    check_output(out, inputs, force)
    if out.is_dir():
        raise OutputError(out, "is a folder: give a file name with --out")
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError(out, f"cannot create its folder ({exc.strerror})") from exc
    tmp = out.parent / f".{out.name}.partial-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    try:
        with writing(out, setup=True):  # `write` only writes: every OSError is the output's
            write(tmp)
            if force:
                os.replace(tmp, out)
                return
            try:
                os.link(tmp, out)  # atomic, and fails when out appeared meanwhile
            except FileExistsError:
                raise OutputExistsError(out) from None
            except OSError:  # a file system without hard links
                if out.exists():
                    raise OutputExistsError(out) from None
                os.replace(tmp, out)
    finally:
        with suppress(OSError):  # not there (renamed, or never made: a read-only file system refuses even the unlink)
            tmp.unlink()


@contextmanager
def output_folder(out: Path, force: bool = False, inputs: Iterable[Path] = ()) -> Iterator[Path]:
    """Yield a temporary folder beside `out`; rename it to `out` only when the block succeeds.

    Enter it before the work: it refuses a bad output first (see `check_output`), takes the output's lock
    (a second process writing the same output gets OutputBusyError), and removes what killed writers of
    the same output left behind. The temporary folder goes on any exception, Ctrl-C included (the CLI
    turns SIGTERM and SIGHUP into the same)."""
    out = Path(out)
    inputs = list(inputs)
    check_output(out, inputs, force)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError(out, f"cannot create its folder ({exc.strerror})") from exc
    with writing(out, setup=True):  # a read-only file system fails here, at the lock file
        fd = _lock(out)
    try:
        for p in stale_temporaries(out):
            _remove(p)
        check_output(out, inputs, force)  # again, under the lock: another writer may have finished meanwhile
        tmp = out.parent / f".{out.name}.partial-{os.getpid()}-{uuid.uuid4().hex[:8]}"
        with writing(out, setup=True):
            tmp.mkdir()
        try:
            with writing(out):  # a full disk while the stage writes: one line, and the temporary folder goes
                yield tmp
            if (out.exists() or out.is_symlink()) and not force:
                raise OutputExistsError(out)  # appeared while we worked (a writer that took no lock): keep it, say so
            with _signals_blocked(), writing(out, setup=True):  # no interrupt between moving the old output away and the new one in
                if out.exists() or out.is_symlink():
                    old = out.parent / f".{out.name}.old-{os.getpid()}-{uuid.uuid4().hex[:8]}"
                    os.replace(out, old)
                    os.replace(tmp, out)
                    _remove(old)
                else:
                    os.rename(tmp, out)
        except BaseException:
            with _signals_blocked():
                _remove(tmp)
            raise
    finally:
        _unlock(out, fd)
