"""Bounded reads and atomic writes (hil.core.files): what the tools' loaders and outputs
stand on. Devices, FIFOs, sockets and directories are refused by name without blocking
or reading past the cap; a full disk (a 1 MiB tmpfs mounted here, where root allows)
leaves no file and no temporary behind."""

from __future__ import annotations

import os
import socket
import time
from pathlib import Path

import pytest

from hil.core import files
from hil.core.files import FileRefused, OutputFailed


def test_a_regular_file_is_read_whole(tmp_path: Path) -> None:
    p = tmp_path / "a.toml"
    p.write_bytes(b"x = 1\n")
    assert files.read_bytes(p, "config") == b"x = 1\n"
    assert files.read_text(p, "config") == "x = 1\n"
    assert files.check_regular(p, "config") == 6


@pytest.mark.parametrize("target,what", [
    ("/dev/zero", "a character device"), ("/dev/null", "a character device"),
    ("DIR", "a directory"), ("FIFO", "a FIFO"), ("SOCKET", "a socket")])
def test_what_is_not_a_regular_file_is_refused_by_name_without_blocking(
        tmp_path: Path, target: str, what: str) -> None:
    if target == "DIR":
        path = tmp_path
    elif target == "FIFO":
        path = tmp_path / "f"
        os.mkfifo(path)
    elif target == "SOCKET":
        path = tmp_path / "s.sock"
        srv = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        srv.bind(str(path))
    else:
        path = Path(target)
    t0 = time.monotonic()
    for read in (files.read_bytes, files.read_text, files.open_regular):
        with pytest.raises(FileRefused, match=f"{path}: is {what}, not a regular file"):
            read(path, "config")
    assert time.monotonic() - t0 < 2.0  # nothing waited on a writer that never comes
    if target == "SOCKET":
        srv.close()


def test_a_symlink_is_judged_by_what_it_points_to(tmp_path: Path) -> None:
    link = tmp_path / "sidecar.json"
    link.symlink_to("/dev/zero")
    with pytest.raises(FileRefused, match="character device"):
        files.read_text(link, "sidecar")
    good = tmp_path / "good.json"
    good.write_text("{}")
    link2 = tmp_path / "l2.json"
    link2.symlink_to(good)
    assert files.read_text(link2, "sidecar") == "{}"


def test_a_file_past_its_cap_is_refused_before_it_is_read(tmp_path: Path) -> None:
    p = tmp_path / "big.toml"
    p.write_bytes(b"#" * 5000)
    with pytest.raises(FileRefused, match="5000 bytes is larger than the 4096-byte cap on config"):
        files.read_bytes(p, "config", cap=4096)
    assert len(files.read_bytes(p, "config", cap=5000)) == 5000


def test_not_utf8_and_missing_files_are_one_line(tmp_path: Path) -> None:
    p = tmp_path / "latin.toml"
    p.write_bytes(b"a = '\xe9'\n")
    with pytest.raises(FileRefused, match=r"not UTF-8 text \(byte 5\)"):
        files.read_text(p, "config")
    with pytest.raises(FileRefused, match="config file not found"):
        files.read_text(tmp_path / "absent.toml", "config")
    with pytest.raises(KeyError):
        files.read_text(p, "no-such-kind")


def test_write_atomic_replaces_whole_and_leaves_no_temporary(tmp_path: Path) -> None:
    p = tmp_path / "out.json"
    p.write_text("old")
    files.write_atomic(p, '{"new": 1}\n')
    assert p.read_text() == '{"new": 1}\n' and os.listdir(tmp_path) == ["out.json"]
    assert (p.stat().st_mode & 0o777) == 0o644


def test_a_failure_inside_an_atomic_output_keeps_the_old_file(tmp_path: Path) -> None:
    p = tmp_path / "rec.npz"
    p.write_bytes(b"the previous recording")
    with pytest.raises(RuntimeError), files.atomic_output(p) as fh:
        fh.write(b"half of a new one")
        raise RuntimeError("the writer died")
    assert p.read_bytes() == b"the previous recording" and os.listdir(tmp_path) == ["rec.npz"]


@pytest.mark.parametrize("where", ["dir", "file-parent", "missing-parent"])
def test_an_output_that_cannot_be_made_names_itself(tmp_path: Path, where: str) -> None:
    if where == "dir":
        p = tmp_path
    elif where == "file-parent":
        (tmp_path / "afile").write_text("x")
        p = tmp_path / "afile" / "out.json"
    else:
        p = tmp_path / "no" / "out.json"
    with pytest.raises(OutputFailed, match=f"{p}: not written"):
        files.write_atomic(p, "{}")


@pytest.mark.rt  # mounts a tmpfs (a subprocess)
def test_a_full_disk_leaves_neither_a_torn_file_nor_a_temporary(small_disk: Path) -> None:
    p = small_disk / "summary.json"
    p.write_text("the last good summary")
    with pytest.raises(OutputFailed, match="the disk is full"):
        files.write_atomic(p, b"x" * (2 << 20))
    assert p.read_text() == "the last good summary"
    assert sorted(os.listdir(small_disk)) == ["summary.json"]


def test_an_output_may_not_overwrite_its_input(tmp_path: Path) -> None:
    src = tmp_path / "in.npz"
    src.write_bytes(b"data")
    link = tmp_path / "link.npz"
    link.symlink_to(src)
    for out in (src, link):
        with pytest.raises(FileRefused, match="must not overwrite what it was made from"):
            files.refuse_clobber(out, [src])
    files.refuse_clobber(tmp_path / "new.npz", [src])  # a new file is fine
