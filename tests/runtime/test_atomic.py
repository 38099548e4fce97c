"""``fv_runtime.atomic``: every failure path keeps a complete copy of the output, old or new.

Failures are injected by replacing ``os.rename`` / ``os.replace`` / ``shutil.rmtree`` with
wrappers that raise at chosen calls; each test then checks what is on disk, file by file."""

import errno
import logging
import os
import shutil
from pathlib import Path

import pytest

from fv_runtime.atomic import staged_directory, write_bytes_atomic, write_text_atomic


def tree(root: Path) -> dict[str, str]:
    """Every file under ``root`` (hidden ones too) -> its text, by path relative to ``root``."""
    return {p.relative_to(root).as_posix(): p.read_text() for p in sorted(root.rglob("*")) if p.is_file()}


def fail_at(monkeypatch, name: str, calls: set[int], exc_type=OSError) -> list:
    """Make the ``calls``-th calls (1-based) of ``os.<name>`` raise ``exc_type``; returns the list
    of the arguments of every call."""
    real = getattr(os, name)
    seen = []

    def wrapper(*args, **kwargs):
        seen.append(args)
        if len(seen) in calls:
            if exc_type is OSError:
                raise OSError(errno.EIO, f"injected failure of {name} call {len(seen)}")
            raise exc_type(f"injected {exc_type.__name__}")
        return real(*args, **kwargs)

    monkeypatch.setattr(os, name, wrapper)
    return seen


@pytest.fixture
def root(tmp_path):
    """An empty parent folder for ``out``; listing it shows any hidden leftover."""
    d = tmp_path / "root"
    d.mkdir()
    return d


def old_output(root: Path) -> Path:
    out = root / "out"
    (out / "sub").mkdir(parents=True)
    (out / "a.txt").write_text("old a")
    (out / "sub" / "b.txt").write_text("old b")
    return out


def write_new(stage: Path) -> None:
    (stage / "a.txt").write_text("new a")
    (stage / "c.txt").write_text("new c")


NEW = {"a.txt": "new a", "c.txt": "new c"}
OLD = {"a.txt": "old a", "sub/b.txt": "old b"}


# ---------------------------------------------------------------- staged_directory, happy paths
def test_new_folder(root):
    with staged_directory(root / "deeper" / "out") as stage:
        assert stage.parent == root / "deeper" and stage.name.startswith(".out.")
        write_new(stage)
    assert tree(root) == {f"deeper/out/{k}": v for k, v in NEW.items()}
    assert os.listdir(root / "deeper") == ["out"]


def test_replaces_an_existing_folder(root):
    old_output(root)
    with staged_directory(root / "out") as stage:
        assert stage.name != "out" and not any(stage.iterdir())
        write_new(stage)
    assert tree(root / "out") == NEW
    assert os.listdir(root) == ["out"]


def test_folder_has_the_usual_permissions(root):
    mask = os.umask(0o022)
    try:
        with staged_directory(root / "out") as stage:
            write_new(stage)
    finally:
        os.umask(mask)
    assert (root / "out").stat().st_mode & 0o777 == 0o755


# ---------------------------------------------------------------- staged_directory, failures
@pytest.mark.parametrize("existing", [False, True])
def test_error_in_the_block_leaves_final_as_it_was(root, existing):
    if existing:
        old_output(root)
    with pytest.raises(ValueError, match="half done"):
        with staged_directory(root / "out") as stage:
            (stage / "a.txt").write_text("partial")
            raise ValueError("half done")
    assert tree(root) == ({f"out/{k}": v for k, v in OLD.items()} if existing else {})
    assert os.listdir(root) == (["out"] if existing else [])


@pytest.mark.parametrize("existing", [False, True])
def test_first_rename_fails(root, monkeypatch, existing):
    if existing:
        old_output(root)
    fail_at(monkeypatch, "rename", {1})
    with pytest.raises(OSError, match="injected failure of rename call 1"):
        with staged_directory(root / "out") as stage:
            write_new(stage)
    assert tree(root) == ({f"out/{k}": v for k, v in OLD.items()} if existing else {})
    assert os.listdir(root) == (["out"] if existing else [])


@pytest.mark.parametrize("exc_type", [OSError, KeyboardInterrupt])
def test_second_rename_fails_puts_the_old_folder_back(root, monkeypatch, exc_type):
    old_output(root)
    calls = fail_at(monkeypatch, "rename", {2}, exc_type)
    with pytest.raises(exc_type, match="injected"):
        with staged_directory(root / "out") as stage:
            write_new(stage)
    assert tree(root / "out") == OLD
    assert os.listdir(root) == ["out"]  # neither the new content nor a hidden old copy is left
    assert len(calls) == 3  # out -> hidden, stage -> out (fails), hidden -> out


def test_failed_restore_keeps_the_old_folder_and_says_where(root, monkeypatch, caplog):
    old_output(root)
    fail_at(monkeypatch, "rename", {2, 3})
    with pytest.raises(OSError, match="injected failure of rename call 2"):
        with staged_directory(root / "out") as stage:
            write_new(stage)
    [hidden] = os.listdir(root)
    assert hidden.startswith(".out.old") and tree(root / hidden) == OLD
    assert f"{root / hidden}" in caplog.text and "out" not in os.listdir(root)


def _rmtree_failing_on_old(real):
    def rmtree(path, ignore_errors=False, *args, **kwargs):
        if ".old" in Path(path).name:
            if ignore_errors:
                return None
            raise PermissionError(errno.EACCES, "injected: permission denied", str(path))
        return real(path, ignore_errors, *args, **kwargs)
    return rmtree


def test_failed_cleanup_of_the_old_folder_is_not_fatal(root, monkeypatch, caplog):
    old_output(root)
    monkeypatch.setattr(shutil, "rmtree", _rmtree_failing_on_old(shutil.rmtree))
    caplog.set_level(logging.WARNING)
    with staged_directory(root / "out") as stage:
        write_new(stage)
    assert tree(root / "out") == NEW
    [hidden] = [n for n in os.listdir(root) if n != "out"]
    assert hidden.startswith(".out.old") and tree(root / hidden) == OLD
    warnings = [r for r in caplog.records if r.levelno == logging.WARNING and "injected: permission" in r.message]
    assert len(warnings) == 1 and str(root / hidden) in warnings[0].message


@pytest.mark.parametrize("existing", [False, True])
@pytest.mark.parametrize("leftover", [".out.old", ".out.old-0123456789abcdef0123456789abcdef"])
def test_leftover_of_an_interrupted_replace_is_never_deleted(root, caplog, existing, leftover):
    """An earlier run died between its two renames: its hidden folder may be the only copy."""
    (root / leftover).mkdir()
    (root / leftover / "keep.txt").write_text("only copy")
    if existing:
        old_output(root)
    caplog.set_level(logging.WARNING)
    with staged_directory(root / "out") as stage:
        write_new(stage)
    with staged_directory(root / "out") as stage:  # a second replace keeps it too
        write_new(stage)
    assert tree(root / "out") == NEW
    assert sorted(os.listdir(root)) == sorted([leftover, "out"])
    assert tree(root / leftover) == {"keep.txt": "only copy"}
    # with ``out`` missing the leftover may be the only copy: the user is told where it is, once
    warned = [r for r in caplog.records if str(root / leftover) in r.message]
    assert len(warned) == (0 if existing else 1)


# ---------------------------------------------------------------- single files
WRITERS = [(write_text_atomic, "new text", Path.read_text), (write_bytes_atomic, b"new \x00 bytes", Path.read_bytes)]


@pytest.mark.parametrize("write, data, read", WRITERS)
def test_file_is_written_with_the_usual_permissions(root, write, data, read):
    mask = os.umask(0o027)
    try:
        write(root / "f", data)
    finally:
        os.umask(mask)
    assert read(root / "f") == data
    assert (root / "f").stat().st_mode & 0o777 == 0o640
    assert os.listdir(root) == ["f"]


@pytest.mark.parametrize("write, data, read", WRITERS)
def test_file_replace_failure_keeps_the_old_file(root, monkeypatch, write, data, read):
    (root / "f").write_text("old")
    fail_at(monkeypatch, "replace", {1})
    with pytest.raises(OSError, match="injected failure of replace"):
        write(root / "f", data)
    assert (root / "f").read_text() == "old"
    assert os.listdir(root) == ["f"]


def test_file_write_failure_keeps_the_old_file(root):
    (root / "f").write_text("old")
    with pytest.raises(UnicodeEncodeError):
        write_text_atomic(root / "f", "a lone surrogate \ud800 cannot be UTF-8")
    assert (root / "f").read_text() == "old"
    assert os.listdir(root) == ["f"]


@pytest.mark.parametrize("write, data, read", WRITERS)
def test_failed_cleanup_does_not_hide_the_error(root, monkeypatch, write, data, read):
    (root / "f").write_text("old")
    fail_at(monkeypatch, "replace", {1})
    fail_at(monkeypatch, "unlink", {1})
    with pytest.raises(OSError, match="injected failure of replace"):
        write(root / "f", data)
    assert (root / "f").read_text() == "old"
