"""The members of a tar stream, as webdataset's tar stage yields them, parsed from their headers.

webdataset's ``tar_file_iterator`` reads members through ``tarfile``'s stream mode, about 30 us
of Python per member (``TarInfo`` parsing, a 10 KiB-block buffer), and a shard sample has 41
members (36 views, four arrays, meta.json): a millisecond per sample, a fifth of the loader's
time. :func:`tar_members` yields the same ``{"fname", "data", "__url__"}`` dicts straight from
the 512-byte headers, so the rest of webdataset's pipeline (``group_by_keys``, the decoder) is
unchanged: POSIX ustar headers (checksum verified, the ``prefix`` field joined to the name),
pax extended headers (``path`` and ``size`` records, what ``tarfile.PAX_FORMAT`` writes for long
names or large members), GNU long names and base-256 sizes. Anything that is not a regular file
(directories, links, devices) carries no sample data and is skipped, as webdataset skips it;
so are webdataset's ``__*__`` metadata members. A damaged stream raises :class:`TarStreamError`
naming the byte offset.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from typing import Any, BinaryIO

TAR_BLOCK = 512
_END_OF_ARCHIVE = bytes(TAR_BLOCK)
_REGULAR_FILE = (b"0", b"\0", b"7")  # "7": contiguous file, a regular file to every reader
_PAX_HEADER, _PAX_GLOBAL, _GNU_LONG_NAME, _GNU_LONG_LINK = b"x", b"g", b"L", b"K"
_SKIP_META = re.compile(r"__[^/]*__($|/)")  # webdataset's tar_file_iterator skips these too
# A size beyond this is a damaged header rather than a member (a sample member is megabytes):
# refused before reading, so that a flipped digit never asks for terabytes of memory.
MAX_MEMBER_BYTES = 1 << 32


class TarStreamError(ValueError):
    """The stream is not a readable tar archive (bad checksum, cut short, malformed record)."""


def _number(field: bytes, what: str, offset: int) -> int:
    if field[:1] and field[0] & 0x80:  # base-256 (GNU / star, for values past the octal field's reach)
        return int.from_bytes(field[1:], "big")
    try:
        return int(field.strip(b" \0") or b"0", 8)
    except ValueError:
        raise TarStreamError(f"the {what} of the member header at byte {offset} is not a number") from None


def _pax_size(value: str, offset: int) -> int:
    if not value.isdigit():
        raise TarStreamError(f"the pax size {value!r} of the member at byte {offset} is not a number")
    return int(value)


def _read(stream: BinaryIO, size: int) -> bytes:
    """Up to ``size`` bytes, fewer only at the end of the stream: a buffered file returns them in
    one call, a raw pipe or socket may need several."""
    data = stream.read(size)
    if len(data) == size or not data:
        return data
    parts = [data]
    missing = size - len(data)
    while missing:
        more = stream.read(missing)
        if not more:
            break
        parts.append(more)
        missing -= len(more)
    return b"".join(parts)


def _read_exact(stream: BinaryIO, size: int, what: str, offset: int) -> bytes:
    data = _read(stream, size)
    if len(data) < size:
        raise TarStreamError(f"{what} at byte {offset} is cut short ({len(data)} of {size} bytes)")
    return data


def _pax_records(payload: bytes, offset: int) -> dict[str, str]:
    """``"%d %s=%s\\n"`` records of a pax extended header (POSIX.1-2001)."""
    records: dict[str, str] = {}
    position = 0
    while position < len(payload) and payload[position:position + 1] != b"\0":
        space = payload.find(b" ", position)
        try:
            length = int(payload[position:space])
        except ValueError:
            raise TarStreamError(f"malformed pax header at byte {offset}") from None
        record = payload[space + 1:position + length]
        if length <= 0 or not record.endswith(b"\n") or b"=" not in record:
            raise TarStreamError(f"malformed pax header at byte {offset}")
        keyword, value = record[:-1].split(b"=", 1)
        records[keyword.decode("utf-8")] = value.decode("utf-8", "surrogateescape")
        position += length
    return records


def tar_members(stream: BinaryIO, url: str) -> Iterator[dict[str, Any]]:
    """``{"fname": str, "data": bytes, "__url__": url}`` for each regular file of the tar
    ``stream``, in archive order. A stream that ends at a member boundary (without the two zero
    blocks) ends the iteration, as ``tarfile`` does: the shard's sample count catches a cut."""
    offset = 0
    extended: dict[str, str] = {}  # pax / GNU records for the next member
    while True:
        header = _read(stream, TAR_BLOCK)
        if not header or header == _END_OF_ARCHIVE:
            return
        if len(header) < TAR_BLOCK:
            raise TarStreamError(f"the member header at byte {offset} is cut short")
        checksum = _number(header[148:156], "checksum", offset)
        if checksum != sum(header[:148]) + sum(header[156:]) + 8 * ord(" "):
            raise TarStreamError(f"bad checksum in the member header at byte {offset}")
        kind = header[156:157]
        size = _number(header[124:136], "size", offset)
        if kind not in (_PAX_HEADER, _PAX_GLOBAL) and "size" in extended:
            size = _pax_size(extended["size"], offset)
        if not 0 <= size <= MAX_MEMBER_BYTES:
            raise TarStreamError(f"the member header at byte {offset} gives an impossible size {size}")
        data_offset = offset + TAR_BLOCK
        data = _read_exact(stream, size, "member data", data_offset)
        _read_exact(stream, -size % TAR_BLOCK, "member padding", data_offset + size)
        offset = data_offset + size + (-size % TAR_BLOCK)
        if kind == _PAX_HEADER:
            extended.update(_pax_records(data, data_offset))
            continue
        if kind == _GNU_LONG_NAME:
            extended["path"] = data.split(b"\0", 1)[0].decode("utf-8", "surrogateescape")
            continue
        if kind in (_PAX_GLOBAL, _GNU_LONG_LINK):  # archive-wide defaults, link targets: no member names
            continue
        name = extended.get("path")
        extended = {}
        if name is None:
            name = header[:100].split(b"\0", 1)[0].decode("utf-8", "surrogateescape")
            if header[257:262] == b"ustar" and header[345:346] != b"\0":
                name = header[345:500].split(b"\0", 1)[0].decode("utf-8", "surrogateescape") + "/" + name
        if kind in _REGULAR_FILE and not _SKIP_META.match(name):
            yield {"fname": name, "data": data, "__url__": url}
