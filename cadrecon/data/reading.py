"""Reading shards (DESIGN.md §3): tar members -> ``ModelSample``, divided over ranks and workers.

Shards are plain WebDataset tars (``webdataset.WebDataset`` reads them as they are); reading
them here with ``tarfile`` keeps two things exact that a generic pipeline does not:

* **Integrity.** ``manifest.json`` records every shard's sample count. A tar cut at a member
  boundary reads without any tar error, so each shard is checked against its count; a sample
  missing a member, a damaged PNG or array, and a tar error all raise :class:`ShardError`
  naming the shard (and the sample). In lenient mode the damaged part is skipped instead, the
  samples read before it are kept, and the shard is recorded in a :class:`SkippedShards` shared
  by all loader workers of the process.
* **Division between DDP ranks x loader workers ("readers").** Evaluation must see every
  sample exactly once whatever the shard sizes: every reader scans all shards of the split and
  keeps the samples whose running index falls in its slot (``index % readers == reader``).
  Scanning a tar is cheap next to decoding (about 1,400 vs 250 samples/s here), and only the
  kept samples are decoded. Training must give every rank the same number of batches (an
  uneven rank blocks DDP's all-reduce forever) and distinct data: each epoch all readers permute
  the shards the same way (seeded by the epoch) and deal them round-robin, so readers own
  disjoint shards and a reader's shards change from epoch to epoch; with fewer shards than
  readers, samples are dealt instead. Each reader cycles through its part endlessly and the
  stream cuts a fixed number of batches per epoch (:class:`cadrecon.data.datamodule.TrainStream`).
"""

from __future__ import annotations

import io
import json
import logging
import multiprocessing
import os
import tarfile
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
def iter_tar_samples(shard: Path, expected: Optional[int] = None) -> Iterator[Dict[str, Any]]:
    """Group the members of one tar into raw samples by key (WebDataset's convention:
    the key is the member name up to its first "."); raises ShardError naming the shard."""
    current: Dict[str, Any] = {}
    seen: set[str] = set()
    count = 0
    try:
        with tarfile.open(shard, "r") as tar:
            for member in tar:
                if not member.isfile():
                    continue
                key, _, suffix = member.name.partition(".")
                if current and current["__key__"] != key:
                    count += 1
                    yield current
                    current = {}
                if not current:
                    if key in seen:
                        raise ShardError(f"shard {shard}: members of sample {key!r} are not contiguous")
                    seen.add(key)
                    current = {"__key__": key, "__url__": str(shard)}
                data = tar.extractfile(member).read()
                if len(data) != member.size:
                    raise ShardError(f"truncated shard {shard}: member {member.name} is cut short")
                current[suffix.lower()] = data
    except (tarfile.TarError, EOFError, OSError) as error:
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


def decode_sample(raw: Dict[str, Any], frames: Optional[Sequence[int]] = None) -> ModelSample:
    """Decode one raw sample. Only the ``frames`` asked for are PNG-decoded (all by default);
    the images of the others stay white. Raises ShardError naming the shard and sample."""
    from PIL import Image

    where = f"{raw.get('__url__', '?')}:{raw.get('__key__', '?')}"
    try:
        n_frames = frame_count(raw)
        wanted = range(n_frames) if frames is None else frames
        images = None
        for i in wanted:
            image = np.asarray(Image.open(io.BytesIO(raw[f"{i:03d}.png"])).convert("RGB"))
            if images is None:
                images = np.full((n_frames, *image.shape), 255, dtype=np.uint8)
            images[i] = image
        arrays = {name: np.load(io.BytesIO(raw[name]), allow_pickle=False) for name in ARRAY_MEMBERS}
        meta = json.loads(raw["meta.json"])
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
                       cad=arrays["cad.npy"].astype(np.int64), points=arrays["points.npy"], meta=meta)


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
