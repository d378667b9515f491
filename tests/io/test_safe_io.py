"""mmctl._io: the one safe reader and atomic writer."""


from __future__ import annotations

import os

import pytest

from mmctl import _io
from mmctl._io import UnsafeFileError, atomic_open, check_regular, read_bytes, write_text


def test_write_replaces_the_file_atomically_and_leaves_no_temporary(tmp_path):
    target = tmp_path / "summary.csv"
    write_text(target, "old\n")
    with pytest.raises(RuntimeError), atomic_open(target) as fh:
        fh.write("half")
        raise RuntimeError("killed mid-write")
    assert target.read_text() == "old\n"
    write_text(target, "new\n")
    assert target.read_text() == "new\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["summary.csv"]


def test_a_symlink_planted_at_the_temporary_name_is_not_followed(tmp_path, monkeypatch):
    """The temporary is created with O_EXCL | O_NOFOLLOW: a link planted under its name makes
    the write fail; the file the link points to is untouched."""
    victim = tmp_path / "victim"
    victim.write_text("precious")
    out = tmp_path / "out"
    out.mkdir()
    monkeypatch.setattr(_io.secrets, "token_hex", lambda n: "feedbeef")
    planted = out / f"stats.csv.tmp-{os.getpid()}-feedbeef"
    planted.symlink_to(victim)
    with pytest.raises(OSError):
        write_text(out / "stats.csv", "a,b\n")
    assert victim.read_text() == "precious"
    assert not (out / "stats.csv").exists()


def test_a_symlink_at_the_target_is_refused(tmp_path):
    victim = tmp_path / "victim"
    victim.write_text("precious")
    link = tmp_path / "fig1.png"
    link.symlink_to(victim)
    with pytest.raises(UnsafeFileError) as info:
        write_text(link, "x")
    assert info.value.problem == "link" and "symbolic link" in str(info.value)
    assert victim.read_text() == "precious" and link.is_symlink()


@pytest.mark.parametrize("make, problem", [
    (lambda p: os.mkfifo(p), "not regular"),
    (lambda p: p.symlink_to("/dev/zero"), "not regular"),
    (lambda p: p.mkdir(), "not regular"),
    (lambda p: p.write_bytes(b"x" * 101), "too large"),
    (lambda p: None, "missing"),
])
def test_the_reader_refuses_what_is_not_a_small_regular_file(tmp_path, make, problem):
    """A FIFO would block the reader, /dev/zero never ends: both are refused before opening."""
    path = tmp_path / "sweep.yaml"
    make(path)
    with pytest.raises(UnsafeFileError) as info:
        read_bytes(path, 100)
    assert info.value.problem == problem
    with pytest.raises(UnsafeFileError):
        check_regular(path, 100)


def test_the_reader_reads_a_regular_file_within_the_cap(tmp_path):
    path = tmp_path / "summary.json"
    path.write_bytes(b"{}" * 50)
    assert read_bytes(path, 100) == b"{}" * 50
    assert check_regular(path, 100).st_size == 100
