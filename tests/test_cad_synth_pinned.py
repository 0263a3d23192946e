"""The synthetic programs are pinned: refactoring the generator must not change one of them.

The digests were computed before ``cadrecon/cad/synth.py`` was split into a package; any change to
a drawn program (a constant, the order of random draws, a rounding) changes them. A change that is
meant to alter the distribution updates them in the same commit, and says so: the quickstart
preset's digests changed when it became canonical (its bases no longer turned or flipped).
"""

from __future__ import annotations

import hashlib

import numpy as np
import pytest

from cadrecon.cad.synth import PRESETS, generate_program, synthesize

# sha256 over programs 0..39 of each (preset, seed): every vector's int64 bytes, its feature names
# and its number of draws. 40 programs per stream reach every feature kind (round trims are rare).
PINNED = {
    ("default", 0): "c77415b4c3433126fedd74e9a875242b7d8d97a65491eee39c8fbf658185a8ba",
    ("default", 7): "4a4a08b63dad5a8a21f6c5cde9daf54dd4135ef78ff03a87bc7d3775aa0f8718",
    ("default", 2026): "4887d9b16c6c57f6283bb6a19da7c61a9155f853315c496103ce1f992ce33b61",
    ("quickstart", 0): "e994281d66488f22dc9b26e70f95bb767f5a05b502603cab726aa9c2cfb636f0",
    ("quickstart", 7): "b61e1db5f39eb2dca33a3d1d9c04f8f86a9549d88b57ec58a2bdc75edc4e75e3",
    ("quickstart", 2026): "ea5b642c6b552f2457f9c8dd4001dc29c1d3e4eaa920819f1f8df778b344b8e8",
}
PROGRAMS_PER_STREAM = 40
GENERATOR_PINNED = "feeef161220b9c0e7673ffa38970acaa2e49342d0689279251ed3fd0bb93b24e"


def test_every_preset_is_pinned():
    assert {preset for preset, _ in PINNED} == set(PRESETS)


@pytest.mark.parametrize("preset, seed", sorted(PINNED))
def test_programs_of_a_seed_and_preset_are_unchanged(preset, seed):
    digest = hashlib.sha256()
    for index in range(PROGRAMS_PER_STREAM):
        program = synthesize(index, seed, PRESETS[preset])
        digest.update(program.vector.astype("<i8").tobytes())
        digest.update(repr((program.features, program.attempts)).encode())
    assert digest.hexdigest() == PINNED[(preset, seed)]


def test_programs_drawn_from_a_generator_are_unchanged():
    rng = np.random.default_rng(11)
    digest = hashlib.sha256()
    for _ in range(8):
        digest.update(generate_program(rng).to_vector().astype("<i8").tobytes())
    assert digest.hexdigest() == GENERATOR_PINNED
