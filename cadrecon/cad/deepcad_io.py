"""DeepCAD's files, read and written as DeepCAD does.

* ``cad_json/<bucket>/<id>.json``: Onshape-derived model -> :class:`CADSequence` (unquantized).
* ``cad_vec/<bucket>/<id>.h5``: dataset ``"vec"``, int64 (N, 17), unpadded, ending with EOS
  (``dataset/json2vec.py``).
* result folders (``test.py``, mode ``rec``): one ``<id>_vec.h5`` per shape with int64 datasets
  ``out_vec`` and ``gt_vec``, both cut before the GT's first EOS.
* ``train_val_test_split.json``: ``{"train": [...], "validation": [...], "test": [...]}`` of ids
  ``"XXXX/XXXXXXXX"``.

Ids are DeepCAD's: ``"0000/00000061"`` (4-digit bucket / 8-digit model); files are named by the
last part.
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Iterator
from pathlib import Path

import h5py
import numpy as np

from cadrecon.cad.constants import ARGS_DIM, EOS_IDX, EOS_VEC, MAX_TOTAL_LEN, N_COMMANDS, PAD_VAL, ROW_WIDTH
from cadrecon.cad.errors import CadError, LimitExceeded, MalformedSource
from cadrecon.cad.sequence import CADSequence, program_rows
from cadrecon.io import load_npy, write_atomic

PathLike = str | os.PathLike

SPLIT_PHASES = ("train", "validation", "test")
RESULT_SUFFIX = "_vec.h5"
_BUCKET = re.compile(r"\d{4}")


# ----------------------------------------------------------------------------------- ids
def deepcad_id(path: PathLike) -> str:
    """``.../cad_json/0000/00000061.json`` -> ``"0000/00000061"``; a file outside a 4-digit bucket
    folder -> its stem."""
    path = Path(path)
    stem = path.name.split(".")[0]
    return f"{path.parent.name}/{stem}" if _BUCKET.fullmatch(path.parent.name) else stem


def id_file_name(data_id: str) -> str:
    """The last part of an id, which names its files (``"0000/00000061"`` -> ``"00000061"``)."""
    return data_id.split("/")[-1]


# ------------------------------------------------------------------------------ vectors
def pad_vector(vec: np.ndarray, length: int = MAX_TOTAL_LEN) -> np.ndarray:
    """Append EOS rows up to ``length`` (DeepCAD pads at load time, ``cad_dataset.py``)."""
    vec = np.asarray(vec)
    if len(vec) > length:
        raise LimitExceeded("MAX_TOTAL_LEN", len(vec), length, "vector to pad")
    padding = np.repeat(EOS_VEC[np.newaxis].astype(vec.dtype), length - len(vec), axis=0)
    return np.concatenate([vec, padding], axis=0)


def cut_at_eos(vec: np.ndarray, keep_eos: bool = True) -> np.ndarray:
    """Rows up to the first EOS, with it (the unpadded form) or without (``test.py``'s cut).
    A vector without EOS is returned whole."""
    vec = np.asarray(vec)
    eos = np.flatnonzero(vec[:, 0] == EOS_IDX)
    if not eos.size:
        return vec
    return vec[:eos[0] + 1] if keep_eos else vec[:eos[0]]


# ---------------------------------------------------------------------------- cad_json
def read_cad_json(path: PathLike) -> CADSequence:
    """A ``cad_json`` file as an unquantized sequence; every error names the file."""
    source = str(path)
    try:
        with open(path) as fp:
            data = json.load(fp)
    except OSError as exc:
        raise MalformedSource(f"cannot read: {exc.strerror}", source=source) from exc
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise MalformedSource(f"not JSON: {exc}", source=source) from exc
    except RecursionError as exc:  # json's decoder recurses once per nesting level
        raise MalformedSource("JSON nested too deeply to be a cad_json model", source=source) from exc
    if not isinstance(data, dict):
        raise MalformedSource(f"expected a JSON object, got {type(data).__name__}", source=source)
    return CADSequence.from_dict(data, source=source)


# ----------------------------------------------------------------------------- cad_vec
def _checked_codes(rows: np.ndarray, what: str, source: str) -> np.ndarray:
    """``rows`` (N, 17) int64, or MalformedSource naming the first row with a command outside
    0..N_COMMANDS-1 or an argument outside PAD_VAL..ARGS_DIM-1. Unused arguments are checked too:
    no file written by DeepCAD or cadrecon holds another value, so one is damage, not data."""
    bad = (rows[:, 0] < 0) | (rows[:, 0] >= N_COMMANDS) | ((rows[:, 1:] < PAD_VAL) | (rows[:, 1:] >= ARGS_DIM)).any(1)
    if bad.any():
        row = int(np.flatnonzero(bad)[0])
        raise MalformedSource(f"{what} row {row} holds a code out of range (commands 0..{N_COMMANDS - 1}, arguments "
                              f"{PAD_VAL}..{ARGS_DIM - 1}): {rows[row].tolist()}", source=source)
    return rows


def _read_int_dataset(fp: h5py.File, name: str, source: str, max_rows: int | None = None) -> np.ndarray:
    """An int (N, 17) dataset, its shape and type checked from its header before it is read
    (with ``max_rows``: at most that many rows)."""
    if name not in fp:
        raise MalformedSource(f"no dataset {name!r} (has {sorted(fp.keys())})", source=source)
    dataset = fp[name]
    if not isinstance(dataset, h5py.Dataset):
        raise MalformedSource(f"{name!r} is an HDF5 group, expected an int (N, {ROW_WIDTH}) dataset", source=source)
    shape, dtype = dataset.shape, dataset.dtype
    if shape is None or len(shape) != 2 or shape[1] != ROW_WIDTH or dtype.kind not in "iu":
        raise MalformedSource(f"dataset {name!r} is {dtype} {shape}, expected int (N, {ROW_WIDTH})", source=source)
    if max_rows is not None and shape[0] > max_rows:
        raise MalformedSource(f"dataset {name!r} has {shape[0]} rows; DeepCAD's format holds at most {max_rows} "
                              f"(shape {tuple(shape)})",
                              source=source)
    return _checked_codes(dataset[()].astype(np.int64), f"dataset {name!r}", source)


def _open_h5(path: PathLike) -> h5py.File:
    try:
        return h5py.File(path, "r")
    except OSError as exc:
        raise MalformedSource(f"cannot read as HDF5: {exc}", source=str(path)) from exc


def read_cad_vec(path: PathLike) -> np.ndarray:
    """(N, 17) int64 from a ``cad_vec`` h5 file (dataset ``"vec"``); a file of more rows than
    DeepCAD's format holds (json2vec skips longer models) or another row width is refused from
    its header, before it is read."""
    with _open_h5(path) as fp:
        return _read_int_dataset(fp, "vec", str(path), MAX_TOTAL_LEN)


VECTOR_SUFFIXES = (".npy", ".h5")


def read_vector_file(path: PathLike) -> np.ndarray:
    """The (N, 17) program of a ``.npy`` file or a DeepCAD ``cad_vec`` ``.h5``; MalformedSource
    naming the file otherwise."""
    suffix = Path(path).suffix.lower()
    if suffix == ".h5":
        return read_cad_vec(path)
    if suffix == ".npy":
        try:
            array = load_npy(path)  # its header checked before anything is allocated
        except (OSError, ValueError, EOFError) as exc:  # EOFError: an empty or truncated file
            raise MalformedSource(f"cannot read as .npy: {exc}", source=str(path)) from exc
        try:
            rows = program_rows(array)  # InvalidVector for a shape, dtype or value that is no program
        except CadError as error:
            error.source = str(path)
            raise
        return _checked_codes(rows, "program", str(path))
    raise MalformedSource(f"unknown program file type {suffix!r} (expected .json, {' or '.join(VECTOR_SUFFIXES)})",
                          source=str(path))


def write_cad_vec(path: PathLike, vec: np.ndarray) -> None:
    """Write as json2vec does: dataset ``"vec"``, int64, unpadded; parent folders are created."""
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    with h5py.File(path, "w") as fp:
        fp.create_dataset("vec", data=np.asarray(vec), dtype=np.int64)


# ------------------------------------------------------------------------ result folders
def result_path(folder: PathLike, data_id: str) -> Path:
    return Path(folder) / f"{id_file_name(data_id)}{RESULT_SUFFIX}"


def write_result(folder: PathLike, data_id: str, out_vec: np.ndarray, gt_vec: np.ndarray) -> Path:
    """One shape's result as DeepCAD's ``test.py`` writes it: both vectors cut before the GT's
    first EOS (so predictions past the GT length are dropped)."""
    gt_vec, out_vec = np.asarray(gt_vec), np.asarray(out_vec)
    seq_len = len(cut_at_eos(gt_vec, keep_eos=False))
    path = result_path(folder, data_id)
    path.parent.mkdir(parents=True, exist_ok=True)
    with h5py.File(path, "w") as fp:
        fp.create_dataset("out_vec", data=out_vec[:seq_len], dtype=np.int64)
        fp.create_dataset("gt_vec", data=gt_vec[:seq_len], dtype=np.int64)
    return path


def read_result(path: PathLike) -> tuple[np.ndarray, np.ndarray]:
    """(out_vec, gt_vec) of one ``<id>_vec.h5``."""
    with _open_h5(path) as fp:
        return (_read_int_dataset(fp, "out_vec", str(path), MAX_TOTAL_LEN),
                _read_int_dataset(fp, "gt_vec", str(path), MAX_TOTAL_LEN))


def iter_results(folder: PathLike) -> Iterator[tuple[str, np.ndarray, np.ndarray]]:
    """(id, out_vec, gt_vec) for every ``<id>_vec.h5`` in ``folder``, in ``sorted(os.listdir)``
    order as DeepCAD's evaluation scripts read them; ``id`` is the file name's part before the
    suffix (DeepCAD's bucket is its first 4 characters)."""
    for name in sorted(os.listdir(folder)):
        if name.endswith(RESULT_SUFFIX):
            yield (name[:-len(RESULT_SUFFIX)], *read_result(Path(folder) / name))


# ---------------------------------------------------------------------------- split file
def read_split(path: PathLike) -> dict[str, list[str]]:
    """The three id lists of a split file (extra keys, e.g. statistics, are ignored)."""
    try:
        with open(path) as fp:
            data = json.load(fp)
    except OSError as exc:
        raise MalformedSource(f"cannot read: {exc.strerror}", source=str(path)) from exc
    except json.JSONDecodeError as exc:
        raise MalformedSource(f"not JSON: {exc}", source=str(path)) from exc
    missing = [phase for phase in SPLIT_PHASES if not isinstance(data, dict) or phase not in data]
    if missing:
        raise MalformedSource(f"split file lacks {missing}", source=str(path))
    split = {}
    for phase in SPLIT_PHASES:
        ids = data[phase]
        if not isinstance(ids, list) or not all(isinstance(i, str) for i in ids):
            raise MalformedSource(f"{phase!r} is not a list of id strings", source=str(path))
        split[phase] = ids
    return split


def write_split(path: PathLike, split: dict[str, list[str]]) -> None:
    missing = [phase for phase in SPLIT_PHASES if phase not in split]
    if missing:
        raise ValueError(f"split lacks {missing}")
    write_atomic(path, json.dumps({phase: list(split[phase]) for phase in SPLIT_PHASES}))

