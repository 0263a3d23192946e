"""Reading shards (DESIGN.md §3): tar members -> ``ModelSample``, divided over ranks and workers.

Shards are plain WebDataset tars (``webdataset.WebDataset`` reads them as they are). They are
read here by a small ustar reader (``tarfile`` for archives it does not handle), with two things
kept exact that a generic pipeline does not:

* **Integrity.** ``manifest.json`` records every shard's sample count. A tar cut at a member
  boundary reads without any tar error, so each shard is checked against its count; a sample
  missing a member, a damaged PNG or array, and a tar error all raise :class:`ShardError`
  naming the shard (and the sample). In lenient mode the damaged part is skipped instead, the
  samples read before it are kept, and the shard is recorded in a :class:`SkippedShards` shared
  by all loader workers of the process.
* **Division between DDP ranks x loader workers ("readers").** Evaluation must see every
  sample exactly once whatever the shard sizes: every reader scans all shards of the split and
  keeps the samples whose running index falls in its slot (``index % readers == reader``).
  Scanning a tar costs a tenth of decoding a sample, and only the kept samples are decoded.
  Training must give every rank the same number of batches (an uneven rank blocks DDP's
  all-reduce forever) and distinct data: each epoch all readers permute the shards the same
  way (seeded by the epoch) and deal them round-robin, so readers own
  disjoint shards and a reader's shards change from epoch to epoch; with fewer shards than
  readers, samples are dealt instead. Each reader cycles through its part endlessly and the
  stream cuts a fixed number of batches per epoch (:class:`cadrecon.data.datamodule.TrainStream`).
"""

from __future__ import annotations

import io
import itertools
import json
import logging
import multiprocessing
import os
import struct
import tarfile
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, Iterator, List, Optional, Sequence

import numpy as np

from cadrecon.data.batch import ModelSample

log = logging.getLogger(__name__)

MANIFEST = "manifest.json"
ARRAY_MEMBERS = ("cad.npy", "intrinsics.npy", "extrinsics.npy", "points.npy")


class ShardError(RuntimeError):
    """A shard that cannot be read; the message names the shard (and the sample)."""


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


# ------------------------------------------------------------------------------ manifest
def read_manifest(root: str | Path) -> Dict[str, Any]:
    """The ``manifest.json`` of a shard folder written by ``cadrecon data build`` (or merge)."""
    root = Path(root)
    path = root / MANIFEST
    if not path.is_file():
        if not root.is_dir():
            raise FileNotFoundError(f"shard folder not found: {root}")
        raise FileNotFoundError(f"{path} missing: is {root} a shard folder built by `cadrecon data build` "
                                "(a parted build needs `cadrecon data merge` first)?")
    try:
        manifest = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as error:
        raise ShardError(f"cannot read {path}: {error}") from error
    if not isinstance(manifest, dict) or "counts" not in manifest or "shards" not in manifest:
        raise ShardError(f"{path} is not a shard manifest (no 'counts'/'shards')")
    return manifest


@dataclass(frozen=True)
class SplitShards:
    """The shards of one split with the sample count the manifest records for each."""

    split: str
    paths: tuple[Path, ...]
    expected: tuple[int, ...]

    @property
    def total(self) -> int:
        return sum(self.expected)

    @classmethod
    def from_manifest(cls, root: str | Path, split: str) -> "SplitShards":
        """The split's non-empty shards, in index order; a listed shard that is not on disk is
        an error (a half-copied dataset should not train silently on less)."""
        root = Path(root)
        manifest = read_manifest(root)
        entries = sorted((name, entry) for name, entry in manifest["shards"].items() if entry["split"] == split)
        paths, expected = [], []
        for name, entry in entries:
            path = root / f"{name}.tar"
            if not path.is_file():
                raise ShardError(f"shard {path} is listed in {root / MANIFEST} but missing")
            if entry["samples"] > 0:  # a shard whose every model failed holds no sample
                paths.append(path)
                expected.append(int(entry["samples"]))
        return cls(split, tuple(paths), tuple(expected))


# ------------------------------------------------------------------------------ skipping
class SkippedShards:
    """Lenient mode: the shards found damaged, shared by every loader worker of a process.

    One shared byte per shard (set once, never cleared), so the count is of distinct shards
    however many readers hit the same one; each rank keeps its own.
    """

    def __init__(self, shards: Sequence[Path]) -> None:
        self.shards = [str(s) for s in shards]
        # Shared memory that DataLoader workers inherit (fork) or receive at start (spawn).
        self._flags = multiprocessing.Array("b", max(1, len(self.shards)), lock=False)

    def mark(self, index: int) -> None:
        self._flags[index] = 1

    @property
    def names(self) -> List[str]:
        return [name for i, name in enumerate(self.shards) if self._flags[i]]

    @property
    def count(self) -> int:
        return len(self.names)


# ---------------------------------------------------------------------------- one shard
TAR_BLOCK = 512
_END_OF_ARCHIVE = bytes(TAR_BLOCK)
_REGULAR_FILE = (b"0", b"\0", b"7")
_EXTENDED_HEADERS = (b"x", b"g", b"L", b"K")  # PAX and GNU long-name records


class _NeedsTarfile(Exception):
    """The shard uses a tar feature the fast reader leaves to ``tarfile``."""


def _octal(field: bytes) -> int:
    if field[:1] and field[0] & 0x80:  # base-256 number (GNU, for sizes of 8 GiB and more)
        raise _NeedsTarfile
    return int(field.strip(b" \0") or b"0", 8)


def _fast_tar_members(shard: Path) -> Iterator[tuple[str, bytes]]:
    """(name, data) of the regular files of a ustar archive, read block by block.

    ``tarfile`` spends ~50 us of Python per member, and a sample has 3 + V members, about a
    fifth of the loader's time; this reads the plain ustar headers the builder writes (checksum
    verified) and raises _NeedsTarfile for anything else.
    """
    with open(shard, "rb") as stream:
        while True:
            header = stream.read(TAR_BLOCK)
            if not header or header == _END_OF_ARCHIVE:
                return  # a tar cut at a member boundary ends here too: the sample count catches it
            if len(header) < TAR_BLOCK:
                raise ShardError(f"truncated shard {shard}: a member header is cut short")
            kind = header[156:157]
            if kind in _EXTENDED_HEADERS:
                raise _NeedsTarfile
            try:
                checksum = _octal(header[148:156])
            except ValueError:
                checksum = -1
            if checksum != sum(header[:148]) + sum(header[156:]) + 8 * ord(" "):
                raise ShardError(f"corrupt shard {shard}: bad checksum in the member header at byte "
                                 f"{stream.tell() - TAR_BLOCK}")
            size = _octal(header[124:136])
            name = header[:100].split(b"\0", 1)[0]
            if header[257:262] == b"ustar" and header[345:346] != b"\0":
                name = header[345:500].split(b"\0", 1)[0] + b"/" + name
            data = stream.read(size)
            padding = stream.read(-size % TAR_BLOCK)
            if len(data) < size or len(padding) < -size % TAR_BLOCK:
                raise ShardError(f"truncated shard {shard}: member {name.decode(errors='replace')} is cut short")
            if kind in _REGULAR_FILE:  # directories and links carry no sample data
                yield name.decode("utf-8"), data


def _tarfile_members(shard: Path) -> Iterator[tuple[str, bytes]]:
    with tarfile.open(shard, "r") as tar:
        for member in tar:
            if member.isfile():
                data = tar.extractfile(member).read()
                if len(data) != member.size:
                    raise ShardError(f"truncated shard {shard}: member {member.name} is cut short")
                yield member.name, data


def _tar_members(shard: Path) -> Iterator[tuple[str, bytes]]:
    """Every regular file of the tar in order: the fast reader, or ``tarfile`` where needed."""
    done = 0
    try:
        for member in _fast_tar_members(shard):
            done += 1
            yield member
    except _NeedsTarfile:
        yield from itertools.islice(_tarfile_members(shard), done, None)


def iter_tar_samples(shard: Path, expected: Optional[int] = None) -> Iterator[Dict[str, Any]]:
    """Group the members of one tar into raw samples by key (WebDataset's convention:
    the key is the member name up to its first "."); raises ShardError naming the shard."""
    current: Dict[str, Any] = {}
    seen: set[str] = set()
    count = 0
    try:
        for name, data in _tar_members(shard):
            key, _, suffix = name.partition(".")
            if current and current["__key__"] != key:
                count += 1
                yield current
                current = {}
            if not current:
                if key in seen:
                    raise ShardError(f"shard {shard}: members of sample {key!r} are not contiguous")
                seen.add(key)
                current = {"__key__": key, "__url__": str(shard)}
            current[suffix.lower()] = data
    except (tarfile.TarError, EOFError, OSError, UnicodeDecodeError, ValueError) as error:
        raise ShardError(f"corrupt or truncated shard {shard}: {error}") from error
    if current:
        count += 1
        yield current
    if expected is not None and count != expected:
        raise ShardError(f"truncated or altered shard {shard}: {count} samples, the manifest says {expected}")


def frame_count(raw: Dict[str, Any]) -> int:
    """The number of frames of a raw sample (``000.png`` ... ), checked to be contiguous."""
    frames = sorted(k for k in raw if k.endswith(".png") and k[:-4].isdigit())
    if frames != [f"{i:03d}.png" for i in range(len(frames))] or not frames:
        raise ShardError(f"sample {raw['__url__']}:{raw['__key__']} has frames {frames[:5]}..., "
                         "expected 000.png ... contiguous")
    return len(frames)


PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _inflate_unfiltered_png(data: bytes) -> Optional[np.ndarray]:
    """The pixels of a PNG as the builder writes them (8-bit RGB, not interlaced, every row
    unfiltered), inflated directly: a quarter of Pillow's time. None for any other PNG.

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
    try:
        rows = np.frombuffer(zlib.decompress(b"".join(chunks)), dtype=np.uint8)
    except zlib.error:
        return None
    if rows.size != height * (1 + 3 * width):
        return None
    rows = rows.reshape(height, 1 + 3 * width)
    if rows[:, 0].any():  # a row with a filter: leave it to Pillow
        return None
    return rows[:, 1:].reshape(height, width, 3)


def _decode_png(data: bytes) -> np.ndarray:
    """(H, W, 3) uint8 of one frame."""
    pixels = _inflate_unfiltered_png(data)
    if pixels is not None:
        return pixels
    from PIL import Image

    image = Image.open(io.BytesIO(data))
    return np.asarray(image if image.mode == "RGB" else image.convert("RGB"))


def _decode_depth_png(data: bytes, scale: float) -> np.ndarray:
    """(H, W) float32 camera z of one 16-bit depth PNG (code * scale; 0 stays 0 = background)."""
    from PIL import Image

    image = Image.open(io.BytesIO(data))
    if image.mode not in ("I;16", "I;16B", "I"):
        raise ShardError(f"depth map is a {image.mode} PNG, expected 16-bit grayscale")
    return np.asarray(image).astype(np.float32) * np.float32(scale)


def decode_sample(raw: Dict[str, Any], frames: Optional[Sequence[int]] = None) -> ModelSample:
    """Decode one raw sample, PNG-decoding only the ``frames`` asked for (all by default).
    Raises ShardError naming the shard and sample."""
    where = f"{raw.get('__url__', '?')}:{raw.get('__key__', '?')}"
    try:
        n_frames = frame_count(raw)
        frames = list(range(n_frames)) if frames is None else sorted(frames)
        if frames and not 0 <= frames[0] <= frames[-1] < n_frames:
            raise ShardError(f"sample {where}: frames {frames} asked of {n_frames}")
        decoded = [_decode_png(raw[f"{i:03d}.png"]) for i in frames]
        images = np.stack(decoded) if decoded else np.empty((0, 0, 0, 3), np.uint8)  # (len(frames), H, W, 3)
        arrays = {name: np.load(io.BytesIO(raw[name]), allow_pickle=False) for name in ARRAY_MEMBERS}
        meta = json.loads(raw["meta.json"])
        depths = None
        if "depth" in meta:  # per-view depth maps (``data build --depth``)
            scale = float(meta["depth"]["scale"])
            decoded_depths = [_decode_depth_png(raw[f"{i:03d}.depth.png"], scale) for i in frames]
            depths = np.stack(decoded_depths) if decoded_depths else np.empty((0, 0, 0), np.float32)
    except ShardError:
        raise
    except KeyError as error:
        raise ShardError(f"sample {where} lacks member {error.args[0]!r}") from error
    except Exception as error:  # PIL, numpy and json raise many types for damaged members
        raise ShardError(f"sample {where} cannot be decoded: {type(error).__name__}: {error}") from error
    if arrays["intrinsics.npy"].shape != (n_frames, 3, 3) or arrays["extrinsics.npy"].shape != (n_frames, 3, 4):
        raise ShardError(f"sample {where}: cameras {arrays['intrinsics.npy'].shape}, "
                         f"{arrays['extrinsics.npy'].shape} for {n_frames} frames")
    return ModelSample(id=meta.get("id", raw["__key__"]), images=images,
                       intrinsics=arrays["intrinsics.npy"], extrinsics=arrays["extrinsics.npy"],
                       cad=arrays["cad.npy"].astype(np.int64), points=arrays["points.npy"], meta=meta,
                       frames=frames, depths=depths)


def read_shard(shards: SplitShards, index: int, lenient: bool, skipped: Optional[SkippedShards],
               damaged: Optional[set] = None) -> Iterator[Dict[str, Any]]:
    """The raw samples of shard ``index``. In lenient mode a damaged shard ends early: it is
    recorded in ``skipped`` (and its index added to ``damaged``) instead of raising."""
    try:
        for raw in iter_tar_samples(shards.paths[index], shards.expected[index]):
            raw["__shard__"] = index  # which shard to blame if the sample cannot be decoded
            yield raw
    except ShardError as error:
        if not lenient:
            raise
        log.warning("skipping the rest of a damaged shard: %s", error)
        if skipped is not None:
            skipped.mark(index)
        if damaged is not None:
            damaged.add(index)


# ------------------------------------------------------------------------ whole streams
def iter_eval_samples(shards: SplitShards, slot: ReaderSlot, lenient: bool = False,
                      skipped: Optional[SkippedShards] = None) -> Iterator[Dict[str, Any]]:
    """Every sample of ``shards`` exactly once across all slots (see the module docstring)."""
    index = 0
    for shard_index in range(len(shards.paths)):
        for raw in read_shard(shards, shard_index, lenient, skipped):
            if index % slot.count == slot.index:
                yield raw
            index += 1


def iter_train_samples(shards: SplitShards, slot: ReaderSlot, seed: int, epoch: int, lenient: bool = False,
                       skipped: Optional[SkippedShards] = None) -> Iterator[Dict[str, Any]]:
    """An endless, seeded stream over this slot's part of the training shards in ``epoch``."""
    if not shards.paths:
        raise ShardError(f"no training samples: the manifest lists no non-empty {shards.split} shard")
    # The same permutation on every reader (it depends on the epoch only), then dealt round-robin.
    order = np.random.default_rng([seed, epoch]).permutation(len(shards.paths)).tolist()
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
            for raw in read_shard(shards, shard_index, lenient, skipped, damaged):
                if keep_all or by_shard or position % slot.count == slot.index:
                    produced += 1
                    yield raw
                position += 1
        if produced == 0:
            if keep_all:
                raise ShardError(f"no readable training samples in {[str(p) for p in shards.paths]}")
            # This reader has nothing of its own (fewer samples than readers, or only damaged
            # shards), and a rank without batches would hang DDP: read everything instead.
            log.warning("reader %d of %d has no training samples of its own; reading all %d shards",
                        slot.index, slot.count, len(order))
            keep_all, by_shard, mine = True, False, order
