"""Write outputs so that a failed run never leaves a partial result.

Every command writes into a temporary folder (or file) beside its final
path, on the same filesystem, and renames it into place only when all of
it is written. An existing output is refused unless ``overwrite`` is set,
and even then it is removed only after the new output is complete.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from ..errors import OutputExistsError


def _refuse_existing(final: Path, overwrite: bool) -> None:
    if (final.exists() or final.is_symlink()) and not overwrite:
        raise OutputExistsError(f"{final} already exists; pass --overwrite to replace it")


def check_output_available(final: Path, *, overwrite: bool) -> None:
    """Raise OutputExistsError now if ``final`` exists and ``overwrite`` is off.

    Commands call this before long work, so that the refusal comes first.
    """
    _refuse_existing(Path(final), overwrite)


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    elif path.exists() or path.is_symlink():
        path.unlink(missing_ok=True)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _replace(staged: Path, final: Path) -> None:
    """Move ``staged`` to ``final``; an old ``final`` goes only once the move succeeded."""
    if not (final.exists() or final.is_symlink()):
        os.rename(staged, final)
        return
    backup = Path(tempfile.mkdtemp(prefix=f".{final.name}.old-", dir=final.parent))
    backup.rmdir()  # only the unique name is wanted
    os.rename(final, backup)
    try:
        os.rename(staged, final)
    except BaseException:
        os.rename(backup, final)
        raise
    _remove(backup)


@contextmanager
def staged_output_dir(final: Path, *, overwrite: bool) -> Iterator[Path]:
    """Yield a temporary folder that becomes ``final`` when the block succeeds.

    Parameters
    ----------
    final : the output folder the user asked for.
    overwrite : replace an existing ``final`` (the ``--overwrite`` flag).

    Raises
    ------
    OutputExistsError
        ``final`` exists and ``overwrite`` is false (nothing is created).

    Notes
    -----
    The temporary folder is created beside ``final`` so that the final
    ``rename`` is atomic. If the block raises, the temporary folder is
    removed and an existing ``final`` is left untouched.
    """
    final = Path(final)
    _refuse_existing(final, overwrite)
    final.parent.mkdir(parents=True, exist_ok=True)
    staged = Path(tempfile.mkdtemp(prefix=f".{final.name}.tmp-", dir=final.parent))
    os.chmod(staged, 0o777 & ~_umask())  # mkdtemp makes it 0700
    try:
        yield staged
        _replace(staged, final)
    except BaseException:
        _remove(staged)
        raise


@contextmanager
def staged_output_file(final: Path, *, overwrite: bool) -> Iterator[Path]:
    """Like :func:`staged_output_dir` for a single file (e.g. a new database).

    Yields a path that does not exist yet, in the folder of ``final``; what
    the block writes there is renamed to ``final`` on success.
    """
    final = Path(final)
    _refuse_existing(final, overwrite)
    if final.is_dir():
        raise OutputExistsError(f"{final} is a folder; give a file name such as {final / 'database.db'}")
    final.parent.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(prefix=f".{final.name}.tmp-", dir=final.parent)
    os.close(fd)
    staged = Path(name)
    staged.unlink()  # writers such as sqlite want to create the file themselves
    try:
        yield staged
        if not staged.exists():
            raise FileNotFoundError(f"nothing was written to {staged}")
        os.chmod(staged, 0o666 & ~_umask())
        _replace(staged, final)
    except BaseException:
        _remove(staged)
        for sidecar in ("-journal", "-wal", "-shm"):
            Path(str(staged) + sidecar).unlink(missing_ok=True)
        raise
