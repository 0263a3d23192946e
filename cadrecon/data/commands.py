"""``cadrecon data ...``: build the benchmark's shards, merge the manifests of a parted build."""

from __future__ import annotations

import argparse
from typing import Any, Dict, List, Optional

SOURCE_NAMES = ("synth", "deepcad")


def build(source: str, out: str, n: Optional[int] = None, preset: Optional[str] = None,
          root: Optional[str] = None, split_file: Optional[str] = None, seed: int = 0, views: int = 36,
          size: int = 224, renderer: str = "egl", shard_size: int = 256, workers: int = 2,
          timeout: float = 120.0, parts: int = 1, part: int = 0, png_compression: int = 6,
          split_fractions: Optional[List[float]] = None, points_tessellation: str = "protocol",
          depth: bool = False, progress: bool = True) -> Dict[str, Any]:
    """Benchmark shards of a source -> OUT/{split}-{index:06d}.tar + OUT/manifest.json.

    Every model gets VIEWS renders at SIZE x SIZE along a hand-held orbit, its program and 8096
    GT surface points, all seeded by SEED and the model's id; with --depth also each view's
    camera-z depth map (16-bit PNG, scale in meta.json), for ``cadrecon pretrain``. Resumable: rerun the same command
    after an interruption; finished shards are kept. With PARTS > 1 this builds part PART only
    and writes OUT/manifest.part-PART.json (join them with ``cadrecon data merge``).
    """
    from cadrecon.data.build import BuildSettings, build_shards
    from cadrecon.data.sources import build_source

    splitting: Dict[str, Any] = {} if split_fractions is None else {"split_fractions": tuple(split_fractions)}
    if source == "synth":
        if n is None:
            raise ValueError("--source synth needs -n (the number of models)")
        if root is not None or split_file is not None:
            raise ValueError("--root and --split-file are options of --source deepcad")
        kwargs: Dict[str, Any] = {"n": n, "seed": seed, **splitting}
        if preset is not None:
            kwargs["preset"] = preset
        model_source = build_source("synth", **kwargs)
    elif source == "deepcad":
        if root is None:
            raise ValueError("--source deepcad needs --root (a cad_json or cad_vec folder)")
        if n is not None or preset is not None:
            raise ValueError("-n and --preset are options of --source synth")
        if split_file is not None and split_fractions is not None:
            raise ValueError("--split-fractions and --split-file exclude each other")
        model_source = build_source("deepcad", root=root, split_file=split_file, **splitting)
    else:
        raise ValueError(f"unknown source {source!r}; known: {', '.join(SOURCE_NAMES)}")
    settings = BuildSettings(views=views, size=size, renderer=renderer, shard_size=shard_size, seed=seed,
                             points_tessellation=points_tessellation, png_compression=png_compression,
                             depth=depth)
    return build_shards(model_source, out, settings, workers=workers, timeout_s=timeout, parts=parts,
                        part=part, progress=progress)


def merge(folders: List[str], out: Optional[str] = None, verify: bool = False) -> Dict[str, Any]:
    """Join the part manifests (manifest.part-I.json) of FOLDERS into OUT/manifest.json.

    Fails, naming what is wrong, on a missing or duplicated part or shard, or parts of different
    builds. Shards of folders other than OUT are linked (or copied) into OUT.
    """
    from cadrecon.data.build import merge_manifests

    return merge_manifests(folders, out, verify=verify)


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add this group's commands to ``cadrecon data``."""
    from cadrecon.render.renderers import RENDERERS  # numpy only: GL and embree load on first render

    parser = subparsers.add_parser("build", help="benchmark shards + manifest.json (resumable)",
                                   description=build.__doc__)
    parser.add_argument("--source", required=True, choices=SOURCE_NAMES, help="where the models come from")
    parser.add_argument("-o", "--out", required=True, help="output folder")
    parser.add_argument("-n", type=int, default=None, help="synth: number of models")
    parser.add_argument("--preset", default=None, help="synth: generator preset")
    parser.add_argument("--root", default=None, help="deepcad: cad_json (or cad_vec) folder, searched recursively")
    parser.add_argument("--split-file", dest="split_file", default=None,
                        help="deepcad: train_val_test_split.json (default: 90/5/5 by a hash of the id)")
    parser.add_argument("--split-fractions", dest="split_fractions", type=float, nargs=3, default=None,
                        metavar=("TRAIN", "VAL", "TEST"),
                        help="train/validation/test shares of the hash split (default: 0.9 0.05 0.05)")
    parser.add_argument("--seed", type=int, default=0,
                        help="seed of programs, trajectories, points (default: %(default)s)")
    parser.add_argument("--views", type=int, default=36, help="frames per model (default: %(default)s)")
    parser.add_argument("--size", type=int, default=224, help="image side in pixels (default: %(default)s)")
    parser.add_argument("--renderer", default="egl", choices=RENDERERS.names(),
                        help="egl falls back to raycast where EGL is missing (default: %(default)s)")
    parser.add_argument("--shard-size", dest="shard_size", type=int, default=256,
                        help="models per shard (default: %(default)s)")
    parser.add_argument("--workers", type=int, default=2, help="worker processes (default: %(default)s)")
    parser.add_argument("--timeout", type=float, default=120.0, help="seconds per model (default: %(default)s)")
    parser.add_argument("--parts", type=int, default=1, help="split the build into this many parts (default: 1)")
    parser.add_argument("--part", type=int, default=0, help="the part to build, 0..PARTS-1 (default: 0)")
    parser.add_argument("--points-tessellation", dest="points_tessellation", default="protocol",
                        choices=("protocol", "fine"),
                        help="GT points on DeepCAD's evaluation tessellation, or on the exact surface "
                             "(default: %(default)s)")
    parser.add_argument("--png-compression", dest="png_compression", type=int, default=6,
                        help="zlib level of the PNG frames, 0-9 (default: %(default)s)")
    parser.add_argument("--depth", action="store_true",
                        help="also store each view's depth map (000.depth.png ..., for cadrecon pretrain)")
    parser.add_argument("--no-progress", dest="progress", action="store_false", help="no progress bar")
    parser.set_defaults(run=build)

    parser = subparsers.add_parser("merge", help="join part manifests into manifest.json",
                                   description=merge.__doc__)
    parser.add_argument("folders", nargs="+", help="folders holding manifest.part-I.json files and their shards")
    parser.add_argument("-o", "--out", default=None, help="output folder (default: the one folder given)")
    parser.add_argument("--verify", action="store_true", help="also check every shard's SHA-256")
    parser.set_defaults(run=merge)
