"""The tar stage of the shard reader yields exactly what webdataset's tarfile-based stage yields,
for every tar format ``tarfile`` writes, and refuses damaged streams with TarStreamError."""

from __future__ import annotations

import io
import tarfile

import numpy as np
import pytest
from webdataset import tariterators

from cadrecon.data.tar_stream import TarStreamError, tar_members


def _archive(fmt: int) -> bytes:
    buffer = io.BytesIO()
    rng = np.random.default_rng(0)
    with tarfile.open(fileobj=buffer, mode="w", format=fmt) as tar:
        def add(name: str, data: bytes, kind=tarfile.REGTYPE, link: str = "") -> None:
            info = tarfile.TarInfo(name)
            info.type, info.linkname = kind, link
            info.size = len(data) if kind == tarfile.REGTYPE else 0
            tar.addfile(info, io.BytesIO(data) if kind == tarfile.REGTYPE else None)

        add("000001.cad.npy", rng.bytes(1000))
        add("000001.000.png", b"")  # empty member: no data blocks
        add("000001.meta.json", b"x" * 512)  # exactly one block: no padding
        add("folder", b"", tarfile.DIRTYPE)
        add("000002.link.png", b"", tarfile.SYMTYPE, "000001.000.png")
        add("__meta__.json", b"{}")  # webdataset's metadata convention: skipped by both
        add("d" * 60 + "/" + "e" * 60 + ".bin", rng.bytes(3000))  # needs the ustar prefix field
        add("000003." + "long" * 40 + ".npy", rng.bytes(700))  # > 155 + 100: pax / GNU long name
        add("000004.ümlaut.json", "é".encode())  # non-ASCII name: a pax record in PAX_FORMAT
    return buffer.getvalue()


FORMATS = {"ustar": tarfile.USTAR_FORMAT, "gnu": tarfile.GNU_FORMAT, "pax": tarfile.PAX_FORMAT}


@pytest.mark.parametrize("fmt", sorted(FORMATS))
def test_members_equal_webdatasets_tar_stage(fmt: str) -> None:
    if fmt == "ustar":  # ustar cannot hold the long or non-ASCII names
        buffer = io.BytesIO()
        with tarfile.open(fileobj=buffer, mode="w", format=tarfile.USTAR_FORMAT) as tar:
            for name, data in (("a.cad.npy", b"1" * 5), ("p" * 80 + "/" + "q" * 90 + ".png", b"2" * 600)):
                info = tarfile.TarInfo(name)
                info.size = len(data)
                tar.addfile(info, io.BytesIO(data))
        archive = buffer.getvalue()
    else:
        archive = _archive(FORMATS[fmt])
    ours = [(m["fname"], m["data"]) for m in tar_members(io.BytesIO(archive), "u")]
    theirs = [(m["fname"], m["data"]) for m in tariterators.tar_file_iterator(io.BytesIO(archive))]
    assert ours == theirs and len(ours) >= 2


def test_base256_size_and_cut_streams() -> None:
    archive = bytearray(_archive(tarfile.PAX_FORMAT))
    members = list(tar_members(io.BytesIO(bytes(archive)), "u"))
    # a cut at a member boundary ends the archive, as tarfile's stream mode ends it
    first_end = 512 + 1024  # header + 1000 bytes padded
    assert [m["fname"] for m in tar_members(io.BytesIO(bytes(archive[:first_end])), "u")] == [members[0]["fname"]]
    with pytest.raises(TarStreamError, match="cut short"):
        list(tar_members(io.BytesIO(bytes(archive[:first_end - 100])), "u"))
    with pytest.raises(TarStreamError, match="header at byte 0 is cut short"):
        list(tar_members(io.BytesIO(bytes(archive[:100])), "u"))
    # the first member's size written base-256 (as GNU tar does past 8 GiB) reads the same
    header = bytearray(archive[:512])
    header[124:136] = b"\x80" + (1000).to_bytes(11, "big")
    header[148:156] = b"        "
    header[148:156] = f"{sum(header):06o}\0 ".encode()
    archive[:512] = header
    assert next(tar_members(io.BytesIO(bytes(archive)), "u"))["data"] == members[0]["data"]


def test_damaged_headers_are_refused_naming_the_offset() -> None:
    archive = bytearray(_archive(tarfile.PAX_FORMAT))
    archive[1536 + 10] ^= 0xFF  # a byte of the second member's header
    with pytest.raises(TarStreamError, match="bad checksum in the member header at byte 1536"):
        list(tar_members(io.BytesIO(bytes(archive)), "u"))


def test_random_damage_raises_only_tar_stream_errors() -> None:
    archive = _archive(tarfile.PAX_FORMAT)
    rng = np.random.default_rng(1)
    for _ in range(300):
        damaged = bytearray(archive[:int(rng.integers(0, len(archive)))])
        for position in rng.integers(0, max(1, len(damaged)), size=int(rng.integers(0, 4))):
            if damaged:
                damaged[position] = int(rng.integers(0, 256))
        try:
            for member in tar_members(io.BytesIO(bytes(damaged)), "u"):
                assert isinstance(member["fname"], str) and isinstance(member["data"], bytes)
        except TarStreamError:
            pass


def test_a_damaged_pax_record_is_refused() -> None:
    buffer = io.BytesIO()
    with tarfile.open(fileobj=buffer, mode="w", format=tarfile.PAX_FORMAT) as tar:
        info = tarfile.TarInfo("000001.ü.npy")
        info.size = 3
        tar.addfile(info, io.BytesIO(b"abc"))
    archive = buffer.getvalue()
    assert [m["data"] for m in tar_members(io.BytesIO(archive), "u")] == [b"abc"]
    # the pax payload is not checksummed: a size record with garbage, or an impossible size
    for size in (b"9x", b"99999999999999"):
        record = b"size=" + size + b"\n"
        line = str(len(record) + 3).encode() + b" " + record
        damaged = bytearray(archive)
        damaged[512:512 + len(line)] = line
        header = bytearray(damaged[:512])  # keep the pax header's own size valid
        header[124:136] = f"{len(line):011o}\0".encode()
        header[148:156] = b"        "
        header[148:156] = f"{sum(header):06o}\0 ".encode()
        damaged[:512] = header
        with pytest.raises(TarStreamError):
            list(tar_members(io.BytesIO(bytes(damaged)), "u"))


class _Trickle(io.RawIOBase):
    """A raw stream that returns at most 7 bytes per read, as a pipe or socket may."""

    def __init__(self, data: bytes) -> None:
        self.data, self.position = data, 0

    def readable(self) -> bool:
        return True

    def read(self, size: int = -1) -> bytes:
        size = 7 if size < 0 else min(size, 7)
        chunk = self.data[self.position:self.position + size]
        self.position += len(chunk)
        return chunk


def test_short_reads_of_a_raw_stream_are_completed() -> None:
    archive = _archive(tarfile.PAX_FORMAT)
    whole = [(m["fname"], m["data"]) for m in tar_members(io.BytesIO(archive), "u")]
    assert [(m["fname"], m["data"]) for m in tar_members(_Trickle(archive), "u")] == whole
