"""Reading shards (docs/formats.md §4) through webdataset: URLs -> checked samples -> ``ModelSample``.

Where the shards are (``data.root``, see :func:`shard_location`): a local folder, a ``file:``
URL, an ``http(s)://`` URL or a ``pipe:`` command, each either a base (``NAME.tar`` and
``manifest.json`` are appended to it) or a brace pattern naming shards
(``https://host/shards/train-{000000..000099}.tar``, the manifest beside them). A local shard is
opened as a file, HTTP goes through ``curl`` with bounded timeouts (a stalled or dead server is an
error naming the URL, never a hang), anything else through webdataset's ``gopen``; each is read by
webdataset's ``group_by_keys`` stage over the members :mod:`cadrecon.data.tar_stream` parses
from the tar headers (webdataset's own ``tarfile``-based stage costs 30 us per member, a
millisecond per 41-member sample); members are decoded by a webdataset ``Decoder`` whose PNG
handler is the project's fast path.

Kept exact, on top of the library:

* **Integrity.** ``manifest.json`` records every shard's sample count and SHA-256. A tar cut at a
  member boundary reads without any tar error, so each shard is checked against its count; a
  local shard's SHA-256 is checked the first time a process (and its loader workers) opens it
  (``verify_checksums``). Every array of a sample is checked (dtype, shape, finite, command and
  argument codes in range), a member appearing twice in a sample is an error, and any failure
  raises :class:`ShardError` naming the shard (and the sample). In lenient mode the damaged part
  is skipped instead (a bad sample, or the rest of a bad shard) and the shard is recorded in a
  :class:`ShardFlags` shared by all loader workers of the process.
* **Division between DDP ranks x loader workers ("readers").** Evaluation must see every
  sample exactly once whatever the shard sizes: every reader scans all shards of the split and
  keeps the samples whose running index falls in its slot (``index % readers == reader``).
  Scanning a tar costs a fraction of decoding a sample, and only the kept samples are decoded.
  Training must give every rank the same number of batches (an uneven rank blocks DDP's
  all-reduce forever) and distinct data: each epoch all readers permute the shards the same
  way (seeded by the epoch) and deal them round-robin, so readers own disjoint shards and a
  reader's shards change from epoch to epoch; with fewer shards than readers, samples are
  dealt instead. Each reader cycles through its part endlessly and the stream cuts a fixed
  number of batches per epoch (:class:`cadrecon.data.datamodule.TrainStream`).
"""

from __future__ import annotations

import dataclasses
import io
import json
import logging
import multiprocessing
import os
import re
import struct
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from isal import isal_zlib
from webdataset import autodecode, tariterators

from cadrecon.cad.constants import ARGS_DIM, EOS_IDX, MAX_TOTAL_LEN, N_COMMANDS, PAD_VAL, ROW_WIDTH
from cadrecon.data.batch import ModelSample
from cadrecon.data.build import file_sha256
from cadrecon.data.remote import (  # noqa: F401 - re-exported: the reader's errors and options
    CURL_FAILURES,
    PipeStalled,
    RemoteOptions,
    ShardError,
    _close,
    _local_path,
    _stream_failure,
    open_url,
    read_url,
)
from cadrecon.data.tar_stream import tar_members
from cadrecon.io import load_npy

log = logging.getLogger(__name__)

MANIFEST = "manifest.json"
ARRAY_MEMBERS = ("cad.npy", "intrinsics.npy", "extrinsics.npy", "points.npy")
DEPTH_SUFFIX = ".depth.png"
# Shard names are pasted into URLs and ``pipe:`` shell commands: nothing but these characters.
SHARD_NAME = re.compile(r"[A-Za-z0-9_-][A-Za-z0-9_.-]*")


@dataclass(frozen=True)
class ReaderSlot:
    """Which part of a stream one (rank, worker) reader takes."""

    index: int = 0
    count: int = 1


def distributed_rank_world() -> tuple[int, int]:
    """(rank, world size) of this process: torch.distributed's, else the launcher's environment."""
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return int(os.environ.get("RANK", 0)), int(os.environ.get("WORLD_SIZE", 1))


def current_reader_slot(rank: int = 0, world: int = 1) -> ReaderSlot:
    """The slot of (``rank`` of ``world``, this loader worker) among all ranks x workers.

    The rank is given, not looked up: a loader worker is a child of its rank's process, where
    torch.distributed's state is not to be relied on (and the launcher's RANK variable need not
    be set), so the stream records its rank where it is made, in the rank's own process.
    """
    from torch.utils.data import get_worker_info

    info = get_worker_info()
    worker, workers = (info.id, info.num_workers) if info is not None else (0, 1)
    return ReaderSlot(index=rank * workers + worker, count=world * workers)


# ------------------------------------------------------------------------------ opening
# ------------------------------------------------------------------------------ location
@dataclass(frozen=True)
class ShardLocation:
    """Where the shards of one dataset are: shard ``NAME`` is ``prefix + NAME + ".tar" + suffix``,
    the manifest is ``prefix + "manifest.json" + suffix``.

    ``selected``: the shard names a brace pattern lists (None: every shard of the manifest).
    ``local_dir``: the folder of local shards (None for remote ones).
    """

    root: str
    prefix: str
    suffix: str = ""
    selected: frozenset | None = None
    local_dir: Path | None = None

    def url(self, name: str) -> str:
        return f"{self.prefix}{name}.tar{self.suffix}"

    @property
    def manifest_url(self) -> str:
        return f"{self.prefix}{MANIFEST}{self.suffix}"


def shard_location(root: str | Path) -> ShardLocation:
    """Parse ``data.root``: a folder/base URL, or a brace pattern of shard URLs.

    In a pattern (``.../train-{000000..000009}.tar``, or ``pipe:aws s3 cp s3://b/{a,b}.tar -``)
    every expansion names its shard by the last ``NAME.tar`` in it; the manifest is found by
    putting ``manifest.json`` in that place.
    """
    import braceexpand

    root = str(root)
    if ".tar" not in root:
        base = root.rstrip("/") if root.rstrip("/") else root
        local = _local_path(base)
        return ShardLocation(root, prefix=base + "/" if local is None else f"{local}/",
                             local_dir=local)
    names, places = set(), set()
    for url in braceexpand.braceexpand(root):
        found = list(re.finditer(r"([A-Za-z0-9_.-]+)\.tar", url))
        if not found:
            raise ShardError(f"{url} (from the pattern {root}) names no NAME.tar shard")
        match = found[-1]
        name = match.group(1)
        if not SHARD_NAME.fullmatch(name):
            raise ShardError(f"{url}: {name!r} is not a shard name")
        names.add(name)
        places.add((url[:match.start()], url[match.end():]))
    if len(places) != 1:
        raise ShardError(f"the shards of {root} are not in one place (the manifest must lie beside them)")
    prefix, suffix = places.pop()
    local = _local_path(prefix + MANIFEST + suffix)
    return ShardLocation(root, prefix, suffix, frozenset(names), local.parent if local is not None else None)


# ------------------------------------------------------------------------------ manifest
def read_manifest(root: str | Path | ShardLocation, remote: RemoteOptions = RemoteOptions()) -> dict[str, Any]:
    """The ``manifest.json`` written by ``cadrecon data build`` (or merge), checked for shape."""
    location = root if isinstance(root, ShardLocation) else shard_location(root)
    where = location.manifest_url
    if location.local_dir is not None:
        path = location.local_dir / MANIFEST
        if not path.is_file():
            if not location.local_dir.is_dir():
                raise FileNotFoundError(f"shard folder not found: {location.local_dir}")
            raise FileNotFoundError(f"{path} missing: is {location.local_dir} a shard folder built by "
                                    "`cadrecon data build` (a parted build needs `cadrecon data merge` first)?")
        try:
            data = path.read_bytes()
        except OSError as error:
            raise ShardError(f"cannot read {path}: {error}") from error
        where = str(path)
    else:
        data = read_url(where, remote)
    try:
        manifest = json.loads(data)
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise ShardError(f"cannot read {where}: {error}") from error
    if not isinstance(manifest, dict) or not isinstance(manifest.get("shards"), dict) \
            or not isinstance(manifest.get("counts"), dict):
        raise ShardError(f"{where} is not a shard manifest (no 'counts'/'shards')")
    for name, entry in manifest["shards"].items():
        if not SHARD_NAME.fullmatch(name):
            raise ShardError(f"{where}: {name!r} is not a shard name (letters, digits, '_', '-', '.')")
        if not (isinstance(entry, dict) and isinstance(entry.get("split"), str)
                and isinstance(entry.get("samples"), int) and entry["samples"] >= 0
                and isinstance(entry.get("sha256", ""), str)):
            raise ShardError(f"{where}: shard {name!r} has no valid 'split', 'samples' (and 'sha256')")
    return manifest


@dataclass(frozen=True)
class SplitShards:
    """The shards of one split: URL, the sample count the manifest records, its SHA-256, and
    the local file to verify it against (None for remote shards)."""

    split: str
    urls: tuple[str, ...]
    expected: tuple[int, ...]
    sha256: tuple[str | None, ...] = ()
    local_paths: tuple[Path | None, ...] = ()

    @property
    def total(self) -> int:
        return sum(self.expected)

    @classmethod
    def from_manifest(cls, root: str | Path, split: str, remote: RemoteOptions = RemoteOptions()) -> SplitShards:
        """The split's non-empty shards, in name order; a listed local shard that is not on disk
        (or a pattern's shard the manifest does not list) is an error: a half-copied dataset
        should not train silently on less."""
        location = shard_location(root)
        manifest = read_manifest(location, remote)
        if location.selected is not None:
            unlisted = sorted(location.selected - set(manifest["shards"]))
            if unlisted:
                raise ShardError(f"{location.manifest_url} does not list the shards {unlisted} of {root}")
        entries = sorted((name, entry) for name, entry in manifest["shards"].items()
                         if entry["split"] == split and (location.selected is None or name in location.selected))
        urls, expected, sha256, local = [], [], [], []
        for name, entry in entries:
            path = location.local_dir / f"{name}.tar" if location.local_dir is not None else None
            if path is not None and not path.is_file():
                raise ShardError(f"shard {path} is listed in {location.local_dir / MANIFEST} but missing")
            if entry["samples"] > 0:  # a shard whose every model failed holds no sample
                urls.append(str(path) if path is not None else location.url(name))
                expected.append(entry["samples"])
                sha256.append(entry.get("sha256"))
                local.append(path)
        return cls(split, tuple(urls), tuple(expected), tuple(sha256), tuple(local))


# ------------------------------------------------------------------------------ flags
class ShardFlags:
    """One shared byte per shard (set once, never cleared), seen by every loader worker of a
    process: the shards skipped as damaged (lenient mode), or those whose checksum was verified.
    Each rank keeps its own."""

    def __init__(self, shards: Sequence[str]) -> None:
        self.shards = [str(s) for s in shards]
        # Shared memory that DataLoader workers inherit (fork) or receive at start (spawn).
        self._flags = multiprocessing.Array("b", max(1, len(self.shards)), lock=False)

    def mark(self, index: int) -> None:
        self._flags[index] = 1

    def __contains__(self, index: int) -> bool:
        return bool(self._flags[index])

    @property
    def names(self) -> list[str]:
        return [name for i, name in enumerate(self.shards) if self._flags[i]]

    @property
    def count(self) -> int:
        return len(self.names)


# ---------------------------------------------------------------------------- one shard
def iter_shard_samples(url: str, expected: int | None = None,
                       remote: RemoteOptions = RemoteOptions()) -> Iterator[dict[str, Any]]:
    """The raw samples (``{"__key__", "__url__", member suffix: bytes}``) of one shard, grouped
    by webdataset's ``group_by_keys`` from :func:`~cadrecon.data.tar_stream.tar_members`; raises
    ShardError naming the shard when it cannot be opened or read, when a sample's members are
    not contiguous or one appears twice, or when the sample count is not ``expected``.

    A sample is yielded only once it is known to be whole. One that ends before the stream does
    is (the next sample's first member followed it); the last one is held back until the stream
    has ended as it should: the command (curl, a ``pipe:``) exited with success and the count is
    the manifest's. A source that stops at a member boundary (a server that stalls or dies mid-shard,
    curl exiting 28 or 18) would otherwise end the tar quietly and hand on its last, partial
    sample: whether the exit was seen at the end-of-stream read is a race (webdataset's ``Pipe``
    only polls), so the exit status is waited for, never polled, before that sample goes out."""
    try:
        stream = open_url(url, remote)
    except (OSError, ValueError) as error:  # ValueError: a scheme or mode gopen refuses
        raise ShardError(f"cannot open shard {url}: {error}") from error
    ended = False  # the tar stream has ended (end-of-archive blocks, or no more bytes)

    def members() -> Iterator[dict[str, Any]]:
        nonlocal ended
        yield from tar_members(stream, url)
        ended = True

    finished = False

    def finish() -> None:
        """Raise unless the stream ended as a whole shard does (its command's status waited for)."""
        nonlocal finished
        finished = True
        failure = _stream_failure(stream)
        if failure:
            raise ShardError(f"cannot read shard {url}: {failure}")
        if expected is not None and count != expected:
            raise ShardError(f"truncated or altered shard {url}: {count} samples, the manifest says {expected}")

    seen: set[str] = set()
    count = 0
    try:
        for raw in tariterators.group_by_keys(members()):
            key = raw["__key__"]
            if "/" in key:
                raise ShardError(f"shard {url}: member {key!r} is not a sample member (a path)")
            if key in seen:
                raise ShardError(f"shard {url}: members of sample {key!r} are not contiguous")
            seen.add(key)
            count += 1
            if ended:  # the last sample: whole only if the stream ended as it should
                finish()
            yield raw
        if not finished:
            finish()
    except ShardError:
        raise
    except PipeStalled as error:
        raise ShardError(f"cannot read shard {url}: {error}") from error
    except Exception as error:  # tarfile, the pipe and group_by_keys raise many types
        failure = _stream_failure(stream, wait_s=2.0)  # a command that ended the stream early says why
        message = failure or (error.args[0] if error.args else type(error).__name__)
        raise ShardError(f"corrupt or unreadable shard {url}: {message}") from error
    finally:
        _close(stream)


# ------------------------------------------------------------------------------ decoding
def frame_count(raw: dict[str, Any]) -> int:
    """The number of frames of a raw sample (``000.png`` ... ), checked to be contiguous."""
    frames = sorted(k for k in raw if k.endswith(".png") and k[:-4].isdigit())
    if frames != [f"{i:03d}.png" for i in range(len(frames))] or not frames:
        raise ShardError(f"sample {raw['__url__']}:{raw['__key__']} has frames {frames[:5]}..., "
                         "expected 000.png ... contiguous")
    return len(frames)


PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _inflate_unfiltered_png(data: bytes) -> np.ndarray | None:
    """The pixels of a PNG as the builder writes them (8-bit RGB, not interlaced, every row
    unfiltered), inflated directly by ISA-L (zlib's format at 2.4x zlib's speed here) into a buffer
    of the known size: a tenth of Pillow's time. None for any other PNG.

    Damage does not slip through: zlib checks the inflated bytes (Adler-32), a damaged header
    changes the expected size, and a damaged filter byte is not 0; each sends the frame to
    Pillow, which then reports the damage.
    """
    if data[:8] != PNG_SIGNATURE or data[12:16] != b"IHDR":
        return None
    width, height, depth, color, _, _, interlace = struct.unpack(">IIBBBBB", data[16:29])
    if (depth, color, interlace) != (8, 2, 0):
        return None
    chunks, position = [], 33  # after the signature and the 25-byte IHDR chunk
    while position + 8 <= len(data):
        length, kind = struct.unpack(">I4s", data[position:position + 8])
        if kind == b"IEND":
            break
        if kind == b"IDAT":
            chunks.append(data[position + 8:position + 8 + length])
        position += 12 + length
    size = height * (1 + 3 * width)
    try:
        rows = np.frombuffer(isal_zlib.decompress(b"".join(chunks), bufsize=max(1, size)), dtype=np.uint8)
    except isal_zlib.error:
        return None
    if rows.size != size:
        return None
    rows = rows.reshape(height, 1 + 3 * width)
    if rows[:, 0].any():  # a row with a filter: leave it to Pillow
        return None
    return rows[:, 1:].reshape(height, width, 3)


def decode_png_member(key: str, data: bytes) -> np.ndarray | None:
    """webdataset decoder handler of a sample's PNG members (``key`` is ".000.png" etc.):
    a frame -> (H, W, 3) uint8 (the fast path, else Pillow); a depth map -> (H, W) uint16."""
    if not key.endswith(".png"):
        return None
    from PIL import Image

    if key.endswith(DEPTH_SUFFIX):
        image = Image.open(io.BytesIO(data))
        if image.mode not in ("I;16", "I;16B", "I"):
            raise ValueError(f"a depth map must be a 16-bit grayscale PNG, this one is {image.mode}")
        return np.asarray(image).astype(np.uint16)
    pixels = _inflate_unfiltered_png(data)
    if pixels is not None:
        return pixels
    image = Image.open(io.BytesIO(data))
    return np.asarray(image if image.mode == "RGB" else image.convert("RGB"))


def decode_npy_member(key: str, data: bytes) -> np.ndarray | None:
    """webdataset decoder handler of a sample's ``.npy`` members: never unpickling, the header
    checked against the member's size before anything is allocated (:func:`cadrecon.io.load_npy`)."""
    if not key.endswith(".npy"):
        return None
    return load_npy(data)


# PNG frames by the fast path, arrays by the header-checking reader, JSON by webdataset's handler
MEMBER_DECODER = autodecode.Decoder([decode_png_member, decode_npy_member])


def _check_sample_arrays(arrays: dict[str, np.ndarray], n_frames: int, where: str) -> None:
    """Raise ShardError unless every array has the dtype, shape, finite values and code ranges
    docs/formats.md §4 fixes (the model indexes embeddings and losses with the codes)."""
    def bad(name: str, problem: str) -> ShardError:
        return ShardError(f"sample {where}: {name} {problem}")

    cad = arrays["cad.npy"]
    if cad.dtype.kind not in "iu" or cad.ndim != 2 or cad.shape[1] != ROW_WIDTH \
            or not 1 <= len(cad) <= MAX_TOTAL_LEN:
        raise bad("cad.npy", f"is {cad.dtype} {cad.shape}, expected integers (N <= {MAX_TOTAL_LEN}, {ROW_WIDTH})")
    commands, arguments = cad[:, 0].astype(np.int64), cad[:, 1:].astype(np.int64)
    if commands.min() < 0 or commands.max() >= N_COMMANDS:
        raise bad("cad.npy", f"has command code {int(commands[(commands < 0) | (commands >= N_COMMANDS)][0])}, "
                  f"expected 0..{N_COMMANDS - 1}")
    if arguments.min() < PAD_VAL or arguments.max() >= ARGS_DIM:
        outside = arguments[(arguments < PAD_VAL) | (arguments >= ARGS_DIM)]
        raise bad("cad.npy", f"has argument code {int(outside[0])}, expected {PAD_VAL}..{ARGS_DIM - 1}")
    if commands[-1] != EOS_IDX:
        raise bad("cad.npy", "does not end with EOS")
    for name, shape in (("intrinsics.npy", (n_frames, 3, 3)), ("extrinsics.npy", (n_frames, 3, 4))):
        if arrays[name].shape != shape:
            raise bad(name, f"is {arrays[name].shape} for {n_frames} frames, expected {shape}")
    points = arrays["points.npy"]
    if points.ndim != 2 or points.shape[1] != 3 or len(points) == 0:
        raise bad("points.npy", f"is {points.shape}, expected (P, 3)")
    for name in ("intrinsics.npy", "extrinsics.npy", "points.npy"):
        if arrays[name].dtype.kind != "f":
            raise bad(name, f"is {arrays[name].dtype}, expected float32")
        if not np.isfinite(arrays[name]).all():
            raise bad(name, "holds NaN or infinity")


def depth_scale(meta: dict[str, Any], where: str) -> float:
    """World units per depth count from ``meta.json``'s ``{"depth": {"encoding": "png16", "scale"}}``."""
    depth = meta.get("depth")
    if not isinstance(depth, dict) or depth.get("encoding") != "png16":
        raise ShardError(f"sample {where}: has depth maps but meta.json records no "
                         '{"depth": {"encoding": "png16", "scale": ...}}')
    scale = depth.get("scale")
    if isinstance(scale, bool) or not isinstance(scale, (int, float)) or not np.isfinite(scale) or scale <= 0:
        raise ShardError(f"sample {where}: meta.json depth scale {scale!r} is not a positive number")
    return float(scale)


def _check_same_size(pictures: list[np.ndarray], frames: Sequence[int], suffix: str, where: str) -> None:
    """Every frame (or depth map) of a sample has the first one's size; ShardError naming the
    shard, the sample and the first member of another size otherwise."""
    for index, picture in zip(frames, pictures):
        if picture.shape[:2] != pictures[0].shape[:2]:
            (h0, w0), (h, w) = pictures[0].shape[:2], picture.shape[:2]
            raise ShardError(f"sample {where}: member {index:03d}{suffix} is {w}x{h} pixels, "
                             f"member {frames[0]:03d}{suffix} {w0}x{h0}: the frames of a sample must have one size")


def decode_sample(raw: dict[str, Any], frames: Sequence[int] | None = None, depth: bool = True) -> ModelSample:
    """Decode one raw sample, PNG-decoding only the ``frames`` asked for (all by default), and
    their depth maps when the sample has them (and ``depth``). Every array is checked; raises
    ShardError naming the shard and sample."""
    where = f"{raw.get('__url__', '?')}:{raw.get('__key__', '?')}"
    n_frames = frame_count(raw)
    frames = list(range(n_frames)) if frames is None else sorted(frames)
    if frames and not 0 <= frames[0] <= frames[-1] < n_frames:
        raise ShardError(f"sample {where}: frames {frames} asked of {n_frames}")
    has_depth = any(k.endswith(DEPTH_SUFFIX) for k in raw)
    wanted = [*ARRAY_MEMBERS, "meta.json", *(f"{i:03d}.png" for i in frames)]
    if has_depth and depth:
        wanted += [f"{i:03d}{DEPTH_SUFFIX}" for i in frames]
    try:
        decoded = MEMBER_DECODER({name: raw[name] for name in wanted})
    except KeyError as error:
        raise ShardError(f"sample {where} lacks member {error.args[0]!r}") from error
    except autodecode.DecodingError as error:  # PIL, numpy and json raise many types for damaged members
        cause = error.__cause__
        raise ShardError(f"sample {where} cannot be decoded: member {error.k}: "
                         f"{type(cause).__name__}: {cause}") from error
    meta = decoded["meta.json"]
    if not isinstance(meta, dict):
        raise ShardError(f"sample {where}: meta.json is not an object")
    _check_sample_arrays(decoded, n_frames, where)
    images = [decoded[f"{i:03d}.png"] for i in frames]
    _check_same_size(images, frames, ".png", where)
    images = np.stack(images) if images else np.empty((0, 0, 0, 3), np.uint8)  # (len(frames), H, W, 3)
    depths = None
    if has_depth and depth:
        scale = depth_scale(meta, where)
        maps = [decoded[f"{i:03d}{DEPTH_SUFFIX}"] for i in frames]
        if any(m.shape != image.shape[:2] for m, image in zip(maps, images)):
            raise ShardError(f"sample {where}: depth maps {maps[0].shape} do not match frames {images.shape[1:3]}")
        depths = np.stack(maps).astype(np.float32) * np.float32(scale)  # (len(frames), H, W), 0 = background
    return ModelSample(id=meta.get("id", raw["__key__"]), images=images,
                       intrinsics=decoded["intrinsics.npy"], extrinsics=decoded["extrinsics.npy"],
                       cad=decoded["cad.npy"].astype(np.int64), points=decoded["points.npy"], meta=meta,
                       frames=frames, depths=depths)


def decode_depths(raw: dict[str, Any], frames: Sequence[int]) -> np.ndarray | None:
    """(len(frames), H, W) float32 depth of ``frames`` in world units (0 = background), None for
    a sample without depth maps; for a sample decoded without them (``decode_sample(depth=False)``)."""
    if not any(k.endswith(DEPTH_SUFFIX) for k in raw):
        return None
    where = f"{raw.get('__url__', '?')}:{raw.get('__key__', '?')}"
    meta = json.loads(raw["meta.json"])
    scale = depth_scale(meta, where)
    try:
        decoded = MEMBER_DECODER({f"{i:03d}{DEPTH_SUFFIX}": raw[f"{i:03d}{DEPTH_SUFFIX}"] for i in frames})
    except KeyError as error:
        raise ShardError(f"sample {where} lacks member {error.args[0]!r}") from error
    except autodecode.DecodingError as error:
        raise ShardError(f"sample {where} cannot be decoded: member {error.k}: {error.__cause__}") from error
    maps = [decoded[f"{i:03d}{DEPTH_SUFFIX}"] for i in frames]
    _check_same_size(maps, frames, DEPTH_SUFFIX, where)
    return np.stack(maps).astype(np.float32) * np.float32(scale)


# ------------------------------------------------------------------------ whole streams
@dataclass
class ShardReader:
    """The shards of one split as a loader reads them: counts and (local) checksums checked,
    damaged shards skipped in lenient mode. Picklable, so loader workers get a copy whose
    flags stay shared."""

    shards: SplitShards
    lenient: bool = False
    verify_checksums: bool = True
    remote: RemoteOptions = RemoteOptions()
    skipped: ShardFlags = field(init=False)
    verified: ShardFlags = field(init=False)

    def __post_init__(self) -> None:
        self.skipped = ShardFlags(self.shards.urls)
        self.verified = ShardFlags(self.shards.urls)

    def _verify(self, index: int) -> None:
        """Check a local shard's SHA-256 against the manifest, the first time it is opened."""
        path = self.shards.local_paths[index] if self.shards.local_paths else None
        expected = self.shards.sha256[index] if self.shards.sha256 else None
        if not self.verify_checksums or path is None or not expected or index in self.verified:
            return
        try:
            actual = file_sha256(path)
        except OSError as error:
            raise ShardError(f"cannot read shard {path}: {error}") from error
        if actual != expected:
            raise ShardError(f"shard {path} does not match its SHA-256 in the manifest (altered or damaged)")
        self.verified.mark(index)

    def read(self, index: int, damaged: set | None = None) -> Iterator[dict[str, Any]]:
        """The raw samples of shard ``index``. In lenient mode a damaged shard ends early: it is
        recorded in ``skipped`` (and its index added to ``damaged``) instead of raising."""
        try:
            self._verify(index)
            for raw in iter_shard_samples(self.shards.urls[index], self.shards.expected[index], self.remote):
                raw["__shard__"] = index  # which shard to blame if the sample cannot be decoded
                yield raw
        except ShardError as error:
            if not self.lenient:
                raise
            log.warning("skipping the rest of a damaged shard: %s", error)
            self.skipped.mark(index)
            if damaged is not None:
                damaged.add(index)

    def decode(self, raw: dict[str, Any], frames: Sequence[int] | None = None,
               depth: bool = True) -> ModelSample | None:
        """:func:`decode_sample`, or in lenient mode None for a damaged sample (its shard recorded)."""
        try:
            return decode_sample(raw, frames, depth)
        except ShardError:
            if not self.lenient:
                raise
            self.skipped.mark(raw["__shard__"])
            return None

    def keep_frames(self, raw: dict[str, Any], sample: ModelSample, frames: Sequence[int]) -> ModelSample | None:
        """``sample`` reduced to ``frames`` with their depth maps when the shard has them (an
        evaluation decodes every frame for its view policy, then the depth of the chosen ones);
        in lenient mode None for a damaged depth map."""
        frames = sorted(frames)
        try:
            depths = decode_depths(raw, frames)
        except ShardError:
            if not self.lenient:
                raise
            self.skipped.mark(raw["__shard__"])
            return None
        rows = [sample.frames.index(f) for f in frames]
        return dataclasses.replace(sample, images=sample.images[rows], frames=frames, depths=depths)

    def eval_samples(self, slot: ReaderSlot = ReaderSlot()) -> Iterator[dict[str, Any]]:
        """Every sample of the split exactly once across all slots (see the module docstring)."""
        index = 0
        for shard_index in range(len(self.shards.urls)):
            for raw in self.read(shard_index):
                if index % slot.count == slot.index:
                    yield raw
                index += 1

    def train_samples(self, slot: ReaderSlot, seed: int, epoch: int) -> Iterator[dict[str, Any]]:
        """An endless, seeded stream over this slot's part of the training shards in ``epoch``."""
        n_shards = len(self.shards.urls)
        if not n_shards:
            raise ShardError(f"no training samples: the manifest lists no non-empty {self.shards.split} shard")
        # The same permutation on every reader (it depends on the epoch only), then dealt round-robin.
        order = np.random.default_rng([seed, epoch]).permutation(n_shards).tolist()
        by_shard = len(order) >= slot.count
        mine = order[slot.index::slot.count] if by_shard else order
        keep_all = False
        damaged: set[int] = set()  # lenient mode: damaged shards are not read again by this reader
        rng = np.random.default_rng([seed, epoch, slot.index])
        while True:
            produced = 0
            position = 0  # running sample index over the cycle, by which samples are dealt
            # Dealing samples needs the same order on every reader; dealing shards does not.
            cycle = [mine[i] for i in rng.permutation(len(mine))] if by_shard else mine
            for shard_index in cycle:
                if shard_index in damaged:
                    continue
                for raw in self.read(shard_index, damaged):
                    if keep_all or by_shard or position % slot.count == slot.index:
                        produced += 1
                        yield raw
                    position += 1
            if produced == 0:
                if keep_all:
                    raise ShardError(f"no readable training samples in {list(self.shards.urls)}")
                # This reader has nothing of its own (fewer samples than readers, or only damaged
                # shards), and a rank without batches would hang DDP: read everything instead.
                log.warning("reader %d of %d has no training samples of its own; reading all %d shards",
                            slot.index, slot.count, len(order))
                keep_all, by_shard, mine = True, False, order


def iter_split_samples(root: str | Path, split: str) -> Iterator[dict[str, Any]]:
    """Every raw sample of ``split`` in shard order (counts and checksums checked)."""
    return ShardReader(SplitShards.from_manifest(root, split)).eval_samples()
