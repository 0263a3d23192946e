"""Seeded synthetic sketch-and-extrude programs shaped like DeepCAD's data, each checked to build.

One program is drawn, encoded and checked like this::

    design      a base body (a profile with holes, extruded one-sided, symmetric or two-sided)
                and features placed on its faces: bosses (join / new body), through holes, hole
                patterns, pockets, notches (cut), extensions on the base plane (join), trims
                (intersect); in continuous coordinates, as sketch planes, profiles and extents
    encode      Extrude objects -> CADSequence.normalized().quantized().to_vector(), the
                representation's own json2vec path (canonical curve and loop order included)
    check       decode the vector, require it to re-encode to itself, build it step by step with
                the kernel: every extrusion valid, one solid after every boolean, each extrusion
                changing the volume the way its boolean should (a join adds, a cut or an
                intersect removes), the final solid BRepCheck-valid and filling DeepCAD's
                normalized frame (``check_buildable``)

A draw that fails its check is redrawn from the next attempt's seed, so a program depends on
(seed, index) alone: ``np.random.default_rng([seed, index, attempt])``, whatever the number of
workers.

Coordinates. The design works in the frame the kernel will use: a sketch plane is chosen as a
JSON-style frame (normal, x axis), encoded to DeepCAD's angle codes and decoded back, so DeepCAD's
quirks are part of the design, not a surprise at build time (a normal with x < 0 comes back
turned by arctan, a normal of -z or a gamma of pi is clipped to code 255 and tilted by 1.4
degrees). Lengths are in normalized units, where one position code is ``TICK`` = 1/128. When the
base frame decodes to world axes ("exact"), the design is made so that normalization is the
identity (the largest |coordinate| is exactly 0.75) and every plane level and extent is a whole
number of ticks: a sketch on a face then lies exactly on that face after quantization. In-plane
positions go through the 256-level sketch canvas and move by up to a tick, so features keep a
clearance of a few ticks from edges and from each other, and a sketch plane that cannot be exact
(a side face, a rotated base frame) is offset by a slack: a join starts inside the body, a cut
outside it.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import numpy as np

from cadrecon.cad.errors import CadError
from cadrecon.cad.sequence import CADSequence
from cadrecon.cad.synth.check import (
    EXTREME_TOLERANCE,
    MIN_BODY_VOLUME,
    MIN_FEATURE_VOLUME,
    ProgramCheck,
    check_buildable,
)
from cadrecon.cad.synth.config import (
    AXIS_FRAMES,
    BOOLEAN_CODES,
    EXTENT_CODES,
    PLANE_CHOICES,
    PRESETS,
    ProgramRejected,
    SynthConfig,
)
from cadrecon.cad.synth.designer import Designer
from cadrecon.cad.synth.encode import encode_design
from cadrecon.cad.synth.frames import Frame
from cadrecon.cad.synth.geometry import HALF_CUBE, MAX_EXTENT, TICK, Box, Shape2D, Side
from cadrecon.cad.synth.outlines import OUTLINES

__all__ = [
    "AXIS_FRAMES", "BOOLEAN_CODES", "EXTENT_CODES", "EXTREME_TOLERANCE", "HALF_CUBE", "MAX_EXTENT", "MIN_BODY_VOLUME",
    "MIN_FEATURE_VOLUME", "OUTLINES", "PLANE_CHOICES", "PRESETS", "TICK", "Box", "Entropy", "Frame", "ProgramCheck",
    "ProgramRejected", "Shape2D", "Side", "SynthConfig", "SynthProgram", "check_buildable", "draw_program",
    "generate_program", "generate_programs", "program_id", "synthesize", "synthesize_many",
]


Entropy = int | Sequence[int]


def program_id(seed: int, index: int) -> str:
    """``synth/SSSS_IIIIIIII``: the last part (file names) is unique across seeds and indices."""
    return f"synth/{seed:04d}_{index:08d}"


@dataclass
class SynthProgram:
    """One accepted program: ``features`` names what each extrusion is (base, boss, hole, ...);
    ``rejections`` the reasons of the draws before it (``attempts`` = len(rejections) + 1)."""

    id: str
    vector: np.ndarray
    features: list[str]
    attempts: int
    rejections: list[str]


def draw_program(rng: np.random.Generator, config: SynthConfig) -> tuple[np.ndarray, list[str]]:
    """One draw: design, encode and check -> (vector, feature names); ProgramRejected (or
    another CadError from the representation) when the draw is not a valid program."""
    designer = Designer(rng, config)
    steps = designer.draw()
    vec = encode_design(steps, designer.base)
    check_buildable(vec)
    return vec, [step.feature for step in steps]


def _attempt_rng(entropy: Entropy, attempt: int) -> np.random.Generator:
    base = [entropy] if isinstance(entropy, (int, np.integer)) else list(entropy)
    return np.random.default_rng([*(int(e) for e in base), attempt])


def _draw_attempt(entropy: Entropy, attempt: int, config: SynthConfig) -> tuple[np.ndarray | None, list[str], str]:
    """(vector, features, "") for an accepted draw, (None, [], reason) for a rejected one."""
    from cadrecon.cad.kernel import KernelError

    try:
        vec, features = draw_program(_attempt_rng(entropy, attempt), config)
    except (CadError, KernelError) as error:
        return None, [], f"{type(error).__name__}: {error.reason}"
    return vec, features, ""


def _synthesize(entropy: Entropy, config: SynthConfig, data_id: str) -> SynthProgram:
    rejections: list[str] = []
    for attempt in range(config.max_attempts):
        vec, features, reason = _draw_attempt(entropy, attempt, config)
        if vec is not None:
            return SynthProgram(data_id, vec, features, attempt + 1, rejections)
        rejections.append(reason)
    raise ProgramRejected(f"no valid program in {config.max_attempts} draws; last: {rejections[-1]}", source=data_id)


def generate_program(seed: Entropy | np.random.Generator = 0, config: SynthConfig | None = None) -> CADSequence:
    """One checked program as a quantized CADSequence (``to_vector()`` gives its vector).

    ``seed``: an int or a sequence of ints (draw ``k`` uses ``default_rng([*seed, k])``), or a
    Generator (draws continue from its state).
    """
    config = config or SynthConfig()
    if isinstance(seed, np.random.Generator):
        from cadrecon.cad.kernel import KernelError

        reason = ""
        for _ in range(config.max_attempts):
            try:
                return CADSequence.from_vector(draw_program(seed, config)[0])
            except (CadError, KernelError) as error:
                reason = error.reason
        raise ProgramRejected(f"no valid program in {config.max_attempts} draws; last: {reason}")
    return CADSequence.from_vector(_synthesize(seed, config, "").vector)


def synthesize(index: int, seed: int = 0, config: SynthConfig | None = None) -> SynthProgram:
    """Program ``index`` of the stream of ``seed``: the same whatever else is generated."""
    return _synthesize((seed, index), config or SynthConfig(), program_id(seed, index))


@dataclass(frozen=True)
class _AttemptTask:
    """Pool task: (index, attempt) -> (vector or None, features, rejection reason)."""

    seed: int
    config: SynthConfig

    def __call__(self, task: tuple[int, int]) -> tuple[np.ndarray | None, list[str], str]:
        index, attempt = task
        return _draw_attempt((self.seed, index), attempt, self.config)


def synthesize_many(n: int, seed: int = 0, config: SynthConfig | None = None, workers: int = 1, start: int = 0,
                    timeout_s: float = 120.0, batch: int = 256) -> Iterator[SynthProgram]:
    """Programs ``start .. start + n - 1`` of the stream of ``seed``, in index order.

    With ``workers > 1`` draws run in a :class:`cadrecon.cad.pool.WorkerPool`, a batch of indices
    at a time, one draw per task; a draw that hangs past ``timeout_s`` or crashes its worker
    counts as rejected, so OpenCASCADE failures cost one draw. Results do not depend on
    ``workers`` (only a draw that crashes or hangs OpenCASCADE, which one process does not
    survive, would make a difference).
    """
    config = config or SynthConfig()
    if n < 0 or start < 0 or seed < 0:
        raise ValueError(f"n, start and seed must be >= 0, got {n}, {start}, {seed}")
    indices = range(start, start + n)
    if workers <= 1:
        for index in indices:
            yield synthesize(index, seed, config)
        return
    from cadrecon.cad.pool import WorkerPool

    task = _AttemptTask(seed, config)
    with WorkerPool(workers=workers, timeout_s=timeout_s) as pool:
        for first in range(0, n, batch):
            pending = {index: 0 for index in indices[first:first + batch]}
            rejections: dict[int, list[str]] = {index: [] for index in pending}
            done: dict[int, SynthProgram] = {}
            while pending:
                tasks = sorted(pending.items())
                for result in pool.imap_unordered(task, tasks):
                    index, attempt = tasks[result.index]
                    if result.ok and result.value[0] is not None:
                        vec, features, _ = result.value
                        done[index] = SynthProgram(program_id(seed, index), vec, features, attempt + 1,
                                                   rejections[index])
                        del pending[index]
                        continue
                    if result.status == "failed":  # the draw raised something else: a bug, not a rejection
                        raise RuntimeError(f"{program_id(seed, index)} draw {attempt}: {result.reason}")
                    reason = result.value[2] if result.ok else f"{result.status}: {result.reason}"
                    rejections[index].append(reason)
                    if attempt + 1 >= config.max_attempts:
                        raise ProgramRejected(f"no valid program in {config.max_attempts} draws; last: {reason}",
                                              source=program_id(seed, index))
                    pending[index] = attempt + 1
            for index in sorted(done):
                yield done[index]


def generate_programs(n: int, seed: int = 0, config: SynthConfig | None = None, workers: int = 1,
                      start: int = 0) -> Iterator[tuple[str, np.ndarray]]:
    """(id, vector) of programs ``start .. start + n - 1`` of the stream of ``seed``, in order;
    vectors are int64 (N, 17), unpadded, ending with EOS, like DeepCAD's ``cad_vec``."""
    for program in synthesize_many(n, seed, config, workers, start):
        yield program.id, program.vector
