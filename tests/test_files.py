"""The one atomic writer behind run outputs, meshes and fit reports."""

import os
import stat

import pytest

from jaxerode._files import atomic_write


def _write(text):
    def w(tmp):
        with open(tmp, "w") as f:
            f.write(text)

    return w


def test_atomic_write_replaces_whole_files_with_ordinary_permissions(tmp_path):
    path = tmp_path / "a.json"
    atomic_write(str(path), _write("old"))
    atomic_write(str(path), _write("new"))
    assert path.read_text() == "new"
    umask = os.umask(0)
    os.umask(umask)
    assert stat.S_IMODE(path.stat().st_mode) == 0o666 & ~umask  # not mkstemp's 0600
    assert sorted(os.listdir(tmp_path)) == ["a.json"]  # no temporary file left behind


def test_atomic_write_keeps_the_old_file_when_the_writer_fails(tmp_path):
    path = tmp_path / "a.txt"
    atomic_write(str(path), _write("old"))

    def broken(tmp):
        with open(tmp, "w") as f:
            f.write("ha")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError, match="disk full"):
        atomic_write(str(path), broken)
    assert path.read_text() == "old"
    assert sorted(os.listdir(tmp_path)) == ["a.txt"]


def test_atomic_write_folders(tmp_path):
    missing = tmp_path / "no" / "such"
    with pytest.raises(ValueError, match=r"folder .*no/such' does not exist"):
        atomic_write(str(missing / "x.txt"), _write("x"))
    atomic_write(str(missing / "x.txt"), _write("x"), make_dirs=True)
    assert (missing / "x.txt").read_text() == "x"
