"""Output files: one atomic writer for every file the toolkit writes, and the checks made before any work starts.

Every output is written to a hidden temporary file in its destination folder and renamed over the destination
when complete, so a reader sees either the old file or the new one, never half of one; a folder of outputs
(:func:`atomic_folder`) is filled under a hidden temporary name and renamed into place the same way. The new file
gets the mode a plain ``open(path, "w")`` would give it (the existing file's mode, else ``0o666`` less the umask),
not the ``0o600`` of a temporary file. Temporaries still open when the process is interrupted (an exception,
SIGINT, or SIGTERM once :func:`install_signal_handlers` ran) are removed.

:func:`check_outputs` refuses, before minutes of computation, an output whose folder is missing or not writable,
that is an existing folder, that repeats another output, or that is one of the run's own inputs.
"""

from __future__ import annotations

import contextlib
import os
import secrets
import shutil
import signal
import stat
import sys
import tempfile
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path

from .errors import InputError

_open_temporaries: set[Path] = set()
_open_folders: set[Path] = set()  # temporary output folders being filled, and replaced folders being removed
NAME_MAX = 255  # bytes in a file name on the usual file systems; a temporary name needs ~12 more than its stem


class WriteError(OSError):
    """An output could not be written (the folder vanished, the disk is full, ...): names the destination."""


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _new_file_mode(path: Path) -> int:
    try:
        return stat.S_IMODE(path.stat().st_mode)
    except OSError:
        return 0o666 & ~_umask()


def destination(path: str | Path) -> Path:
    """The file a write to ``path`` replaces: the target of a symbolic link (written through, as a plain write
    would), else ``path``."""
    path = Path(path)
    return Path(os.path.realpath(path)) if path.is_symlink() else path


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path`` to write to; on success it becomes ``path`` (mode of a plain write).

    On any exception (or interrupt) the temporary file is removed and ``path`` is left as it was. The folder must
    exist (it is not created: a folder removed meanwhile is an error, as for a plain write); a symbolic link is
    written through to its target. OSErrors come out as :class:`WriteError` naming ``path``.

    Example:
        ``with atomic_path("mesh.ply") as temporary: mesh.export(temporary)``
    """
    path = destination(path)
    try:
        prefix = f".{path.stem[:64]}."
        descriptor, name = tempfile.mkstemp(dir=path.parent, prefix=prefix, suffix=path.suffix[:16] or ".tmp")
    except OSError as error:
        raise WriteError(error.errno, error.strerror, str(path)) from None
    os.close(descriptor)
    temporary = Path(name)
    _open_temporaries.add(temporary)
    try:
        try:
            yield temporary
            os.chmod(temporary, _new_file_mode(path))
            os.replace(temporary, path)
        except WriteError:
            raise
        except OSError as error:  # full disk, folder gone, ...: name the destination, not the temporary
            raise WriteError(error.errno, error.strerror, str(path)) from None
    finally:
        _open_temporaries.discard(temporary)
        temporary.unlink(missing_ok=True)


def write_bytes(path: str | Path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically."""
    with atomic_path(path) as temporary:
        temporary.write_bytes(data)


def write_text(path: str | Path, text: str) -> None:
    """Write UTF-8 ``text`` to ``path`` atomically."""
    write_bytes(path, text.encode("utf-8"))


def write_with(path: str | Path, writer: Callable[[Path], object]) -> None:
    """Let ``writer(temporary_path)`` write the file (e.g. a library's export), then move it into place."""
    with atomic_path(path) as temporary:
        writer(temporary)


def remove_temporaries() -> None:
    """Delete every temporary file and folder still being written (called on signals)."""
    for temporary in list(_open_temporaries):
        with contextlib.suppress(OSError):
            temporary.unlink()
        _open_temporaries.discard(temporary)
    for folder in list(_open_folders):
        shutil.rmtree(folder, ignore_errors=True)
        _open_folders.discard(folder)


def _check_place(path: Path, option: str, what: str, longest: int) -> Path:
    """``path`` when its name fits ``longest`` bytes (room for the temporary name beside it) and its folder exists
    and is writable; else InputError naming ``option``."""
    if len(os.fsencode(path.name)) > longest:
        raise InputError(
            f"{option}: the {what} name is {len(os.fsencode(path.name))} bytes long, over the "
            f"{longest} this tool can write atomically; use a shorter name"
        )
    parent = path.parent
    if not parent.is_dir():
        raise InputError(f"{option} {path}: folder {parent} does not exist")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise InputError(f"{option} {path}: folder {parent} is not writable")
    return path


def check_output_folder(path: str | Path, *, overwrite: bool = False, option: str = "--out") -> Path:
    """Check an output folder before any work: its parent exists and is writable, it is not a file, and it does
    not exist yet unless ``overwrite`` (then it is replaced as a whole). A symbolic link is followed (its target
    is the folder written), as for files.

    Returns:
        The folder :func:`atomic_folder` will write.

    Raises:
        InputError: naming ``option``, the path and the fix.
    """
    path = _check_place(destination(path), option, "folder", NAME_MAX - 40)
    if os.path.lexists(path) and not path.is_dir():
        raise InputError(f"{option} {path}: is a file, not a folder; remove it or choose another name")
    if path.is_dir() and not overwrite:
        raise InputError(
            f"{option} {path}: the folder exists; pass --overwrite to replace it (all of its content), "
            "or choose another name"
        )
    return path


def _replace_folder(temporary: Path, path: Path, overwrite: bool, option: str) -> None:
    """Rename the finished ``temporary`` folder to ``path``; an existing ``path`` (with ``overwrite``) is renamed
    aside first, put back if the rename in fails, and removed once the new folder is in place."""
    if not os.path.lexists(path):
        os.rename(temporary, path)
        return
    check_output_folder(path, overwrite=overwrite, option=option)  # it appeared meanwhile, or became a file
    aside = path.parent / f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.old"
    os.rename(path, aside)
    try:
        os.rename(temporary, path)
    except BaseException:
        os.rename(aside, path)
        raise
    _open_folders.add(aside)
    try:
        shutil.rmtree(aside, ignore_errors=True)
    finally:
        _open_folders.discard(aside)


@contextlib.contextmanager
def atomic_folder(path: str | Path, *, overwrite: bool = False, option: str = "--out") -> Iterator[Path]:
    """Yield a new, empty temporary folder beside ``path`` to fill; on success it becomes ``path``.

    The temporary folder is hidden and carries the process id (``.NAME.PID.XXXXXXXX.tmp``), in ``path``'s parent
    so the final step is a rename. With ``overwrite`` an existing folder is renamed aside, the new one renamed
    in, and the old one removed: a reader finds the old folder or the whole new one (for the instant between
    the two renames, none), never a half-written one. On any exception (KeyboardInterrupt and SystemExit
    included; SIGTERM once :func:`install_signal_handlers` ran) the temporary folder is removed and ``path`` is
    left as it was. The folder gets the mode of a plain ``mkdir`` (``0o777`` less the umask).

    Raises:
        InputError: what :func:`check_output_folder` refuses (checked on entry, and again before the rename).
        WriteError: the folder could not be created, filled or renamed (OSErrors inside the block too), naming
            ``path``.

    Example:
        ``with atomic_folder("scene", overwrite=True) as folder: write_text(folder / "a.txt", "...")``
    """
    path = check_output_folder(path, overwrite=overwrite, option=option)
    try:
        temporary = Path(tempfile.mkdtemp(dir=path.parent, prefix=f".{path.name}.{os.getpid()}.", suffix=".tmp"))
    except OSError as error:
        raise WriteError(error.errno, error.strerror, str(path)) from None
    _open_folders.add(temporary)
    try:
        try:
            os.chmod(temporary, 0o777 & ~_umask())
            yield temporary
            _replace_folder(temporary, path, overwrite, option)
        except WriteError:
            raise
        except OSError as error:  # full disk, parent gone, ...: name the destination, not the temporary
            raise WriteError(error.errno, error.strerror, str(path)) from None
    finally:
        _open_folders.discard(temporary)
        shutil.rmtree(temporary, ignore_errors=True)


def install_signal_handlers() -> None:
    """Turn SIGTERM (and SIGHUP) into ``SystemExit(128 + signal)`` so ``finally`` blocks run and no temporary file
    is left behind; SIGINT already raises KeyboardInterrupt. Call once, from the main thread (the CLI does)."""

    def terminate(number, _frame):
        remove_temporaries()
        raise SystemExit(128 + number)

    for name in ("SIGTERM", "SIGHUP"):
        if hasattr(signal, name):
            signal.signal(getattr(signal, name), terminate)


def _same_file(a: Path, b: Path) -> bool:
    try:
        return a.resolve() == b.resolve() or (a.exists() and b.exists() and os.path.samefile(a, b))
    except OSError:
        return False


def check_output(path: str | Path, allowed: Iterable[str], option: str = "--out") -> Path:
    """Check one output file before any work: known extension, an existing writable folder, not a folder itself.

    Raises:
        InputError: naming ``option``, the path and the fix.
    """
    path = Path(path)
    allowed = tuple(allowed)
    if path.suffix.lower() not in allowed:
        raise InputError(
            f"{option} {path}: unknown extension {path.suffix or '(none)'!r}, expected one of {', '.join(allowed)}"
        )
    if path.is_dir():
        raise InputError(f"{option} {path}: is a folder; give a file name inside it")
    path = _check_place(destination(path), option, "file", NAME_MAX - 12)
    if path.is_file() and not os.access(path, os.W_OK):
        raise InputError(f"{option} {path}: the file exists and is read-only; remove it or choose another name")
    return path


def check_outputs(outputs: dict[str, Path | None], inputs: Iterable[str | Path] = ()) -> None:
    """Check several outputs (option name -> path, None = not asked for): each one valid (:func:`check_output` was
    called on it), no two the same file, and none of them one of the run's ``inputs`` (images, masks, camera
    files: writing there would destroy the data the run reads).

    Raises:
        InputError: naming the option and the clash.
    """
    given = [(option, Path(path)) for option, path in outputs.items() if path is not None]
    for index, (option, path) in enumerate(given):
        for other_option, other in given[:index]:
            if _same_file(path, other):
                raise InputError(f"{option} and {other_option} name the same file {path}")
    input_paths = [Path(p) for p in inputs]
    for option, path in given:
        for source in input_paths:
            if _same_file(path, source):
                raise InputError(f"{option} {path} is one of this run's inputs; writing it would destroy the input")


def report_write_error(verb: str, error: OSError) -> int:
    """One line for a failed write (full disk, permissions changed meanwhile, ...); returns the exit status 1."""
    where = f" {error.filename}" if error.filename else ""
    print(f"ibmgpu {verb}: error: cannot write{where}: {error.strerror or error}", file=sys.stderr)
    return 1
