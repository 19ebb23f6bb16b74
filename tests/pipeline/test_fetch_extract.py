"""Safe extraction: zip-slip, links, devices and bombs are refused, and nothing stays behind."""

from __future__ import annotations

import io
import stat
import tarfile
import zipfile
from pathlib import Path

import pytest

from pipeline.fetch.extract import Limits, UnsafeArchiveError, extract


def write_zip(path: Path, members: dict[str, bytes], attrs: dict[str, int] | None = None) -> Path:
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as zf:
        for name, data in members.items():
            info = zipfile.ZipInfo(name)
            info.compress_type = zipfile.ZIP_DEFLATED
            if attrs and name in attrs:
                info.external_attr = attrs[name] << 16
            zf.writestr(info, data)
    return path


def write_tar(path: Path, members: list[tarfile.TarInfo], data: dict[str, bytes]) -> Path:
    with tarfile.open(path, "w:gz") as tf:
        for info in members:
            payload = data.get(info.name)
            if payload is not None:
                info.size = len(payload)
            tf.addfile(info, io.BytesIO(payload) if payload is not None else None)
    return path


def tar_member(name: str, kind: bytes = tarfile.REGTYPE, link: str = "") -> tarfile.TarInfo:
    info = tarfile.TarInfo(name)
    info.type, info.linkname = kind, link
    return info


@pytest.fixture
def target(tmp_path) -> Path:
    """A staging folder to extract into, in a folder holding a file that must stay alone."""
    out = tmp_path / "out"
    out.mkdir()
    (out / "kept.txt").write_text("before")
    return out / "staging"


def _unchanged(target: Path, tmp_path: Path) -> None:
    assert sorted(p.name for p in target.parent.iterdir()) == ["kept.txt"]  # staging removed
    assert (target.parent / "kept.txt").read_text() == "before"
    assert not (tmp_path / "evil.txt").exists()


def test_zip_and_tar_extract_into_a_fresh_folder(tmp_path, target):
    write_zip(tmp_path / "a.zip", {"rel/a.csv": b"1,2\n", "rel/sub/": b"", "top.txt": b"t"})
    target.mkdir()
    (target / "stale.txt").write_text("left by a killed run")
    assert extract(tmp_path / "a.zip", "zip", target, "toy/a") == 2
    assert sorted(str(p.relative_to(target)) for p in target.rglob("*")) == [
        "rel", "rel/a.csv", "rel/sub", "top.txt",
    ]  # fmt: skip
    info = [tar_member("rel/b.csv"), tar_member("feats/v.npy")]
    write_tar(tmp_path / "b.tar.gz", info, {"rel/b.csv": b"3,4\n", "feats/v.npy": b"x" * 10})
    other = target.parent / "other"
    assert extract(tmp_path / "b.tar.gz", "tar", other, "toy/b") == 2
    assert (other / "rel" / "b.csv").read_bytes() == b"3,4\n"
    assert (other / "feats" / "v.npy").read_bytes() == b"x" * 10


@pytest.mark.parametrize(
    ("members", "problem"),
    [
        ({"a": b"1", "a/b": b"2"}, "member 'a' is both a file and a folder"),
        ({"a/": b"", "a": b"1"}, "member 'a' is both a file and a folder"),
    ],
)
def test_a_path_that_is_two_things_is_refused(tmp_path, target, members, problem):
    archive = write_zip(tmp_path / "two.zip", members)
    with pytest.raises(UnsafeArchiveError, match=problem):
        extract(archive, "zip", target, "toy/a")
    _unchanged(target, tmp_path)


def test_a_file_twice_is_refused(tmp_path, target):
    info = [tar_member("a.txt"), tar_member("./a.txt")]
    with tarfile.open(tmp_path / "twice.tar", "w") as tf:
        for member, data in zip(info, (b"shown", b"hidden"), strict=True):
            member.size = len(data)
            tf.addfile(member, io.BytesIO(data))
    with pytest.raises(UnsafeArchiveError, match="member 'a.txt' appears twice"):
        extract(tmp_path / "twice.tar", "tar", target, "toy/a")
    _unchanged(target, tmp_path)


@pytest.mark.parametrize("name", ["../evil.txt", "rel/../../evil.txt", "/tmp/evil.txt", "C:/x"])
def test_zip_slip_is_refused(tmp_path, target, name):
    archive = write_zip(tmp_path / "slip.zip", {"fine.txt": b"ok", name: b"pwned"})
    with pytest.raises(UnsafeArchiveError, match=r"toy/a: member .* points outside the target"):
        extract(archive, "zip", target, "toy/a")
    _unchanged(target, tmp_path)


def test_tar_slip_is_refused(tmp_path, target):
    archive = write_tar(
        tmp_path / "slip.tar.gz", [tar_member("../evil.txt")], {"../evil.txt": b"x"}
    )
    with pytest.raises(UnsafeArchiveError, match="zip-slip"):
        extract(archive, "tar", target, "toy/a")
    _unchanged(target, tmp_path)


def test_zip_symlink_is_refused(tmp_path, target):
    archive = write_zip(
        tmp_path / "link.zip", {"link": b"/etc/passwd"}, attrs={"link": stat.S_IFLNK | 0o777}
    )
    with pytest.raises(UnsafeArchiveError, match="member 'link' is a symlink"):
        extract(archive, "zip", target, "toy/a")
    _unchanged(target, tmp_path)


@pytest.mark.parametrize(
    ("kind", "word"),
    [
        (tarfile.SYMTYPE, "symlink"),
        (tarfile.LNKTYPE, "hardlink"),
        (tarfile.CHRTYPE, "device"),
        (tarfile.BLKTYPE, "device"),
        (tarfile.FIFOTYPE, "FIFO"),
    ],
)
def test_tar_links_and_devices_are_refused(tmp_path, target, kind, word):
    members = [tar_member("ok.txt"), tar_member("bad", kind, link="/etc/passwd")]
    archive = write_tar(tmp_path / "bad.tar.gz", members, {"ok.txt": b"fine"})
    with pytest.raises(UnsafeArchiveError, match=f"member 'bad' is a {word}"):
        extract(archive, "tar", target, "toy/a")
    _unchanged(target, tmp_path)


def test_zip_bomb_is_refused_by_its_ratio(tmp_path, target):
    archive = write_zip(tmp_path / "bomb.zip", {"zeros.bin": bytes(32 << 20)})
    assert archive.stat().st_size < 100_000  # 32 MB of zeros in a few tens of kB
    with pytest.raises(UnsafeArchiveError, match=r"member 'zeros.bin' expands \d+x"):
        extract(archive, "zip", target, "toy/a")
    _unchanged(target, tmp_path)


def test_tar_bomb_is_refused_by_the_archive_ratio(tmp_path, target):
    archive = write_tar(tmp_path / "bomb.tar.gz", [tar_member("z")], {"z": bytes(32 << 20)})
    with pytest.raises(UnsafeArchiveError, match=r"bomb.tar.gz expands \d+x"):
        extract(archive, "tar", target, "toy/a")
    _unchanged(target, tmp_path)


def test_total_size_limit(tmp_path, target):
    data = {f"f{i}.bin": bytes(range(256)) * 40 for i in range(4)}
    archive = write_zip(tmp_path / "big.zip", data)
    with pytest.raises(UnsafeArchiveError, match="would extract 40960 bytes, over the limit 40000"):
        extract(archive, "zip", target, "toy/a", Limits(max_bytes=40_000))
    _unchanged(target, tmp_path)


def test_not_an_archive(tmp_path, target):
    (tmp_path / "x.zip").write_bytes(b"<html>moved</html>")
    with pytest.raises(UnsafeArchiveError, match="x.zip is not a zip archive"):
        extract(tmp_path / "x.zip", "zip", target, "toy/a")
    with pytest.raises(UnsafeArchiveError, match="x.zip is not a tar archive"):
        extract(tmp_path / "x.zip", "tar", target, "toy/a")


@pytest.mark.parametrize("kind", ["zip", "tar"])
def test_a_damaged_member_is_one_line(tmp_path, target, kind):
    data = bytes(range(256)) * 64
    if kind == "zip":
        archive = write_zip(tmp_path / "bad.zip", {"a.bin": data})
    else:
        archive = write_tar(tmp_path / "bad.tar.gz", [tar_member("a.bin")], {"a.bin": data})
    raw = bytearray(archive.read_bytes())
    raw[60] ^= 0xFF  # inside the compressed data
    archive.write_bytes(bytes(raw))
    with pytest.raises(UnsafeArchiveError, match=f"toy/a: {archive.name} is (damaged|not a)"):
        extract(archive, kind, target, "toy/a")
    _unchanged(target, tmp_path)
