"""DeepCAD's own decoding of predicted vectors (``cadrecon.cad.deepcad_decoding``) for evaluation:
the same decisions as DeepCAD's ``evaluate_ae_cd.py`` on its fuzz fixtures, the documented
divergences from the strict decoder, and a seeded property test."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from cadrecon.cad.constants import CMD_ARGS_MASK, EXT_IDX, PAD_VAL, ROW_WIDTH
from cadrecon.cad.deepcad_decoding import build_prediction, deepcad_geometry
from cadrecon.cad.errors import CadError
from cadrecon.cad.kernel import shape_volume
from cadrecon.cad.pool import WorkerPool
from cadrecon.cad.sequence import vector_geometry
from cadrecon.eval.deepcad import evaluate_results
from cadrecon.metrics.reconstruction import CONVERT_FAILED, CREATE_FAILED

REFERENCE_IDS = ("00000007", "00000061", "00000070", "00000073", "00000126", "00000131", "00000172")


def reference_vec(fixtures: Path, shape_id: str) -> np.ndarray:
    return np.load(fixtures / "reference" / "vec" / f"{shape_id}.npy")


@pytest.fixture()
def pc_root(deepcad_fixtures: Path, tmp_path: Path) -> Path:
    root = tmp_path / "pc_cad" / "0000"
    root.mkdir(parents=True)
    for ply in sorted((deepcad_fixtures / "reference" / "pc_gt").glob("*.ply")):
        (root / ply.name).symlink_to(ply)
    return root.parent


@pytest.mark.slow
def test_invalid_decisions_equal_deepcads_on_its_fuzz_folder(deepcad_fixtures: Path, pc_root: Path) -> None:
    folder = deepcad_fixtures / "fuzz"
    expected = json.loads((folder / "decisions.json").read_text())
    report = evaluate_results(folder, pc_root, workers=2, progress=False)
    assert report["n"] == len(expected) == 400 and report["decoding"] == "deepcad"
    decided = {shape_id: "ok" for shape_id, cd in report["chamfer"].items() if cd is not None}
    for shape_id, reason in report["invalid_shapes"].items():
        decided[shape_id] = next(o for o in (CREATE_FAILED, CONVERT_FAILED) if reason.startswith(o))
    assert decided == expected
    assert report["n_invalid"] == sum(v != "ok" for v in expected.values())
    # the strict decoder rejects more of the same files: the gap issue #13 is about
    strict = evaluate_results(folder, pc_root, workers=2, progress=False, strict=True)
    assert strict["decoding"] == "strict" and strict["n_invalid"] > report["n_invalid"]


def _program_61(fixtures: Path) -> np.ndarray:
    """SOL, 4 lines, an arc (row 4: alpha 64, f 0), a line, Ext (row 6), EOS."""
    return reference_vec(fixtures, "00000061")


def _two_extrusions(fixtures: Path, second_operation: int) -> np.ndarray:
    """Program 61, then a copy of its block moved along z and cut with ``second_operation``."""
    vec = _program_61(fixtures)
    block = vec[:-1].copy()
    block[-1, 11] += 2  # pz: half way up the first extrusion (e1 = 133, 5 codes)
    block[-1, 15] = second_operation
    return np.concatenate([vec[:-1], block, vec[-1:]])


def _volume(vec: np.ndarray) -> float:
    return shape_volume(build_prediction(vec).shape)


@pytest.mark.parametrize("case", ["arc flag 7", "first operation 9", "extent type 5", "command 9 after the last Ext"])
def test_codes_the_strict_decoder_rejects_build_as_deepcad_reads_them(deepcad_fixtures: Path, case: str) -> None:
    vec = _program_61(deepcad_fixtures)
    same_as = vec.copy()
    changed = vec.copy()
    if case == "arc flag 7":  # Arc.from_vector tests clock_sign == 0: any other value is the ccw branch
        changed[4, 4], same_as[4, 4] = 7, 1
    elif case == "first operation 9":  # create_CAD never looks at the first extrusion's operation
        changed[6, 15] = 9
    elif case == "extent type 5":  # create_by_extrude: neither Symmetric nor TwoSides is one-sided
        changed[6, 16] = 5
    else:  # CADSequence.from_vector reads blocks up to the last Ext only
        changed[7, 0] = 9
    with pytest.raises(CadError):
        vector_geometry(changed)
    assert _volume(changed) == pytest.approx(_volume(same_as), rel=1e-9)


def test_a_later_extrusion_with_no_known_operation_is_built_and_left_out(deepcad_fixtures: Path) -> None:
    one = _program_61(deepcad_fixtures)
    cut = _volume(_two_extrusions(deepcad_fixtures, 2))
    assert cut < _volume(one)  # the second extrusion overlaps the first
    assert _volume(_two_extrusions(deepcad_fixtures, 7)) == pytest.approx(_volume(one), rel=1e-9)


def test_zero_length_arc_is_a_skipped_line_and_no_ext_row_fails(deepcad_fixtures: Path) -> None:
    vec = _program_61(deepcad_fixtures)
    # Arc row ending where it starts (the line before ends at (138, 223)): DeepCAD's Arc.from_vector
    # returns None, construct_curve_from_vector makes it a zero-length line, the wire skips it
    degenerate = np.concatenate([vec[:4], [[1, 138, 223, 64, 0] + [PAD_VAL] * 12], vec[4:]])
    assert _volume(degenerate) == pytest.approx(_volume(vec), rel=1e-9)
    with pytest.raises(CadError, match="no Ext row"):
        deepcad_geometry(vec[vec[:, 0] != EXT_IDX])
    with pytest.raises(CadError, match="not SOL"):
        deepcad_geometry(vec[1:])


# ------------------------------------------------------------------ property test
def _random_argmax_like(rng: np.random.Generator, length: int) -> np.ndarray:
    """Like an untrained model's argmax output: any command 0..5, any code 0..255 where the
    command uses the argument, -1 elsewhere."""
    commands = rng.integers(0, 6, size=length)
    vec = np.full((length, ROW_WIDTH), PAD_VAL, dtype=np.int64)
    vec[:, 0] = commands
    codes = rng.integers(0, 256, size=(length, ROW_WIDTH - 1))
    used = CMD_ARGS_MASK[commands].astype(bool)
    vec[:, 1:][used] = codes[used]
    return vec


def _perturbed(rng: np.random.Generator, vec: np.ndarray) -> np.ndarray:
    """One entry of a reference program replaced by a random code (a command 0..5 in column 0)."""
    vec = vec.copy()
    row, column = rng.integers(0, len(vec) - 1), rng.integers(0, ROW_WIDTH)
    vec[row, column] = rng.integers(0, 6) if column == 0 else rng.integers(-1, 256)
    return vec


def _property_vectors(fixtures: Path, n_random: int = 150, n_perturbed: int = 150, seed: int = 13):
    rng = np.random.default_rng(seed)
    vectors = [_random_argmax_like(rng, int(rng.integers(4, 61))) for _ in range(n_random)]
    references = [reference_vec(fixtures, shape_id) for shape_id in REFERENCE_IDS]
    vectors += [_perturbed(rng, references[k % len(references)]) for k in range(n_perturbed)]
    return vectors


def _both_decodings(task):
    """(DeepCAD outcome, its volume, strict outcome, its volume); outcome "ok" or "failed"."""
    _, vec = task
    outcomes = []
    for strict in (False, True):
        try:
            built = build_prediction(vec, strict)
        except CadError:
            outcomes += ["failed", None]
            continue
        outcomes += ["ok", shape_volume(built.shape) if not built.shape.IsNull() else None]
    return tuple(outcomes)


def _same_geometry(a, b) -> bool:
    if type(a) is not type(b):
        return False
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(_same_geometry(x, y) for x, y in zip(a, b))
    if hasattr(a, "__dataclass_fields__"):
        return all(_same_geometry(getattr(a, f), getattr(b, f)) for f in a.__dataclass_fields__)
    return bool(np.array_equal(np.asarray(a), np.asarray(b)))


def test_property_deepcad_decoding_fails_only_as_invalid_and_agrees_with_the_strict_decoder(
        deepcad_fixtures: Path) -> None:
    vectors = _property_vectors(deepcad_fixtures)
    # decoding alone: a CadError (create_CAD failed) or geometry, nothing else
    strict_accepted = []
    for k, vec in enumerate(vectors):
        try:
            lenient = deepcad_geometry(vec)
        except CadError:
            lenient = None
        try:
            strict = vector_geometry(vec)
        except CadError:
            continue
        assert lenient is not None and _same_geometry(lenient, strict), k
        strict_accepted.append(k)
    assert len(strict_accepted) >= 60  # the perturbed programs mostly stay in range
    # building: in the worker pool, so a hang would be a timeout and a crash a dead worker
    with WorkerPool(workers=2, timeout_s=30.0) as pool:
        results = list(pool.imap_unordered(_both_decodings, [(str(k), v) for k, v in enumerate(vectors)]))
    assert len(results) == len(vectors)
    assert all(r.ok for r in results), [(r.index, r.status, r.reason) for r in results if not r.ok]
    for r in results:
        lenient_outcome, lenient_volume, strict_outcome, strict_volume = r.value
        if r.index in strict_accepted and strict_outcome == "ok":
            assert lenient_outcome == "ok" and lenient_volume == pytest.approx(strict_volume, rel=1e-9, abs=1e-12)
