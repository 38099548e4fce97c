"""Writing outputs so that a failure never leaves a half-written file or folder behind, and never
loses the last complete one.

Temporary names are hidden (a leading dot) and lie beside the target, on the same file system,
so that the final step is a rename. Temporary files and folders are created with the process's
umask applied (``0o666`` / ``0o777`` less the umask), like ordinary ``open`` and ``mkdir``;
the umask is never changed, not even for a moment.

These functions guard against errors and interruptions in this process; they do not ``fsync``,
so they promise nothing about a power failure.
"""

from __future__ import annotations

import errno
import logging
import os
import re
import shutil
import uuid
from contextlib import contextmanager
from pathlib import Path
from typing import Callable, Iterator

log = logging.getLogger(__name__)

_BINARY = getattr(os, "O_BINARY", 0)  # Windows: no newline translation
_TRIES = 100


def _create_unique(path: Path, create: Callable[[Path], object], tag: str = "") -> tuple[Path, object]:
    """Call ``create`` (which must fail with :class:`FileExistsError` on an existing name) on a
    new hidden name ``.NAME.<tag><random hex>`` beside ``path`` until it succeeds; returns the
    name and what ``create`` returned."""
    for _ in range(_TRIES):
        name = path.with_name(f".{path.name}.{tag}{uuid.uuid4().hex[:12]}")
        try:
            return name, create(name)
        except FileExistsError:
            continue
    raise FileExistsError(f"no free temporary name beside {path} after {_TRIES} tries")


def _free_name(path: Path, tag: str) -> Path:
    """A hidden name ``.NAME.<tag><random hex>`` beside ``path`` that nothing has now."""
    for _ in range(_TRIES):
        name = path.with_name(f".{path.name}.{tag}{uuid.uuid4().hex[:12]}")
        if not os.path.lexists(name):
            return name
    raise FileExistsError(f"no free temporary name beside {path} after {_TRIES} tries")


def _discard_file(tmp: Path) -> None:
    """Remove the temporary file ``tmp`` if it is there; a failure is logged, not raised (so it
    never hides the error being handled)."""
    try:
        os.unlink(tmp)
    except FileNotFoundError:
        pass
    except OSError as exc:
        log.warning("could not remove the temporary file %s: %s", tmp, exc)


def write_bytes_atomic(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file in the same directory.

    On success ``path`` holds exactly ``data`` (mode ``0o666`` less the umask). On any error or
    interruption ``path`` is left as it was (absent, or its earlier content), the temporary file
    is removed and the error is raised.
    """
    path = Path(path)
    tmp, fd = _create_unique(path, lambda p: os.open(p, os.O_WRONLY | os.O_CREAT | os.O_EXCL | _BINARY, 0o666))
    try:
        try:
            fh = os.fdopen(fd, "wb")
        except BaseException:
            os.close(fd)
            raise
        with fh:
            fh.write(data)
        os.replace(tmp, path)
    except BaseException:
        _discard_file(tmp)
        raise


def write_text_atomic(path: Path, text: str) -> None:
    """Write ``text`` as UTF-8 (newlines as given) to ``path``, with the guarantees of
    :func:`write_bytes_atomic`; text that cannot be encoded raises before anything is written."""
    write_bytes_atomic(path, text.encode("utf-8"))


def _leftovers(final: Path) -> list[Path]:
    """Folders ``.NAME.old`` / ``.NAME.old-<hex>`` beside ``final``: earlier versions that a
    replace moved aside and did not remove (it was interrupted, or the removal failed)."""
    pattern = re.compile(re.escape(f".{final.name}.old") + r"(-[0-9a-f]+)?")
    try:
        names = os.listdir(final.parent)
    except OSError:
        return []
    return sorted(final.parent / n for n in names if pattern.fullmatch(n))


def _stage_tag() -> str:
    """The start of this process's staging-folder names: ``tmp-<pid>-``."""
    return f"tmp-{os.getpid()}-"


def _process_gone(pid: int) -> bool:
    """Whether no process ``pid`` runs on this machine (POSIX; elsewhere: never known)."""
    if os.name != "posix" or pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    except OSError:  # it exists, owned by another user
        return False
    return False


def _remove_stale_stages(final: Path) -> None:
    """Remove the staging folders ``.NAME.tmp-<pid>-<hex>`` beside ``final`` whose process no
    longer runs: a writer killed (SIGKILL, a power cut) before it could clean up. Folders of
    running processes -- a concurrent writer of the same output -- are left alone."""
    pattern = re.compile(re.escape(f".{final.name}.tmp-") + r"(\d+)-[0-9a-f]+")
    try:
        names = os.listdir(final.parent)
    except OSError:
        return
    for name in names:
        m = pattern.fullmatch(name)
        if m and _process_gone(int(m.group(1))):
            log.info("removing %s, the unfinished output of process %s, which ended without cleaning up",
                     final.parent / name, m.group(1))
            shutil.rmtree(final.parent / name, ignore_errors=True)


def _remove(path: Path) -> None:
    """Remove the folder (or file, or link) ``path``."""
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    else:
        os.unlink(path)


#: what ``rename(tmp, final)`` fails with when another process put its folder at ``final`` first
_TAKEN = {errno.EEXIST, errno.ENOTEMPTY, errno.ENOTDIR}


def _swap_in(tmp: Path, final: Path) -> None:
    """Move the complete folder ``tmp`` to ``final``, replacing what is there.

    Another process may replace ``final`` at the same time (two ``fit`` runs into one folder):
    each rename is atomic, and a rename that finds ``final`` taken again (or already moved away)
    is retried, so the last complete version wins and ``final`` is never a mix.

    Raises only when the new version did not take ``final``'s place: the old version is then
    moved back to ``final`` (should that fail too, it stays at its hidden name, logged as an
    error). Once the new version is at ``final``, a failure to remove the old one is logged,
    not raised.
    """
    moved: list[Path] = []  # the versions this call moved aside, oldest first
    try:
        for _ in range(_TRIES):
            if os.path.lexists(final):
                old = _free_name(final, "old-")
                try:
                    os.rename(final, old)
                except FileNotFoundError:  # another process moved it away meanwhile
                    continue
                moved.append(old)
            try:
                os.rename(tmp, final)
                break
            except OSError as exc:
                if exc.errno not in _TAKEN:
                    raise
                log.debug("%s was taken by another writer meanwhile; replacing it again", final)
        else:
            raise FileExistsError(f"{final} was replaced by other writers {_TRIES} times while this one tried")
    except BaseException:
        if moved and not os.path.lexists(final):
            last = moved.pop()  # the newest earlier version goes back (or stays, if that fails)
            try:
                os.rename(last, final)
            except OSError as exc:
                log.error("%s could not be put back after a failed replace (%s); its earlier version is "
                          "kept at %s (rename it to %s to restore it)", final, exc, last, final.name)
        for old in moved:  # versions that another writer's complete folder had already replaced
            _remove_quietly(final, old)
        raise
    for old in moved:
        _remove_quietly(final, old)


def _remove_quietly(final: Path, old: Path) -> None:
    """Remove the earlier version ``old`` of ``final``; a failure is logged, not raised."""
    try:
        _remove(old)
    except OSError as exc:
        log.warning("%s: replaced, but its earlier version could not be removed from %s: %s", final, old, exc)


@contextmanager
def staged_directory(final: Path) -> Iterator[Path]:
    """Yield a fresh empty hidden directory beside ``final``; when the block ends without an
    error, it becomes ``final``.

    Guarantees, on every path:

    - on an error or interruption (in the block or while moving into place) the temporary
      directory is removed, the error is raised and ``final`` holds what it held before;
    - an existing ``final`` is replaced only by the complete new content: it is first renamed to
      a new unique name ``.NAME.old-<hex>``, the new folder renamed to ``final``, then the old one
      removed; if the second rename fails, the old folder is renamed back to ``final`` (should
      even that fail, it stays at its hidden name, which is logged as an error);
    - if removing the replaced old folder fails, the new content is in place and only a warning
      is logged: the old folder stays at its hidden name;
    - the staging folder is ``.NAME.tmp-<pid>-<hex>``: hidden, so never taken for an output (a
      folder listing, ``fit``'s inputs and ``ls`` skip it). A process killed outright (SIGKILL)
      leaves it behind; the next ``staged_directory`` of the same ``final`` removes those whose
      process no longer runs (POSIX; on other systems they stay, to be deleted by hand);
    - two processes staging the same ``final`` at once end with one of their complete folders
      at ``final`` (the last to finish), never a mix (:func:`_swap_in`);
    - a ``.NAME.old`` or ``.NAME.old-<hex>`` left by an earlier process (one that died between
      its two renames, when it may be the only copy of that version) is never deleted. When
      ``final`` is missing and such a folder is there, a warning names it. It is not moved back
      automatically: it cannot be told apart from the folder of a concurrent replace caught
      between its renames, and it is older than the output being written. To recover it, rename
      it back to ``NAME`` (``mv .NAME.old-<hex> NAME``) while ``NAME`` is missing.
    """
    final = Path(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    if not os.path.lexists(final):
        for left in _leftovers(final):
            log.warning("%s does not exist, but %s holds an earlier version that an interrupted replace "
                        "moved aside; it is kept (rename it to %s to restore it, or delete it)",
                        final, left, final.name)
    _remove_stale_stages(final)
    tmp, _ = _create_unique(final, lambda p: os.mkdir(p, 0o777), _stage_tag())
    try:
        yield tmp
        _swap_in(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
