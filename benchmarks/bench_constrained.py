"""Constrained decoding: speed, validity against plain argmax, and recovery of corrupted programs.

    python benchmarks/bench_constrained.py [--samples 200] [--build 30] [--out benchmarks/results/constrained.md]

* speed: ms per program (60 positions) for several beam sizes, random logits N(0, 1);
* validity: share of programs that ``grammar_violations`` finds nothing in, argmax vs constrained, on
  random logits at three scales;
* recovery: logits whose clean argmax is one of the 7 DeepCAD reference programs (margin 3 on
  the right command and codes) plus N(0, sigma) noise, so that argmax decoding is often invalid;
  the share of exact recoveries and of valid outputs per decoder;
* build: random-logit programs through the representation (``CADSequence.from_vector``) and the
  kernel: how many decode, build a valid solid, build an invalid one, or fail in the kernel.
"""

from __future__ import annotations

import argparse
import collections
import datetime
import platform
import time
from pathlib import Path

import numpy as np

from cadrecon.cad.constants import MAX_TOTAL_LEN
from cadrecon.cad.constrained import argmax_decode, constrained_decode, grammar_violations, truncate_at_eos

FIXTURES = Path(__file__).resolve().parents[2] / "shared" / "fixtures" / "deepcad" / "reference" / "vec"


def random_logits(rng: np.random.Generator, scale: float) -> tuple[np.ndarray, np.ndarray]:
    return rng.normal(size=(MAX_TOTAL_LEN, 6)) * scale, rng.normal(size=(MAX_TOTAL_LEN, 16, 256)) * scale


def noisy_logits(program: np.ndarray, rng: np.random.Generator, sigma: float, margin: float = 3.0):
    cmd, args = random_logits(rng, sigma)
    rows = np.arange(len(program))
    cmd[rows, program[:, 0]] += margin
    r, k = np.nonzero(program[:, 1:] >= 0)
    args[r, k, program[:, 1:][r, k]] += margin
    return cmd, args


def valid(vec: np.ndarray) -> bool:
    return not grammar_violations(vec)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--samples", type=int, default=200)
    parser.add_argument("--build", type=int, default=30)
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/constrained.md"))
    opts = parser.parse_args()
    machine = platform.processor() or platform.machine()
    lines = [f"# Constrained decoding ({datetime.date.today()}, {platform.node()}, {machine})",
             "", f"`python benchmarks/bench_constrained.py --samples {opts.samples} --build {opts.build}`", ""]

    rng = np.random.default_rng(0)
    lines += ["## Speed (random logits, 60 positions)", "", "| beam | ms/program | mean rows |", "|---|---|---|"]
    batch = [random_logits(rng, 1.0) for _ in range(max(10, opts.samples // 10))]
    for beam in (1, 4, 8):
        start = time.perf_counter()
        lengths = [len(constrained_decode(c, a, beam_size=beam)) for c, a in batch]
        ms = (time.perf_counter() - start) / len(batch) * 1e3
        lines.append(f"| {beam} | {ms:.1f} | {np.mean(lengths):.1f} |")

    lines += ["", "## Validity on random logits", "", "| logit scale | argmax valid | constrained valid (beam 4) |",
              "|---|---|---|"]
    for scale in (0.1, 1.0, 10.0):
        argmax_ok = constrained_ok = 0
        for _ in range(opts.samples):
            c, a = random_logits(rng, scale)
            argmax_ok += valid(truncate_at_eos(argmax_decode(c, a)))
            constrained_ok += valid(constrained_decode(c, a, beam_size=4))
        lines.append(f"| {scale} | {argmax_ok / opts.samples:.1%} | {constrained_ok / opts.samples:.1%} |")

    programs = [np.load(p) for p in sorted(FIXTURES.glob("*.npy"))]
    lines += ["", "## Recovery of noisy reference programs (margin 3, noise sigma)", "",
              "| sigma | argmax valid | argmax exact (commands) | beam 1 exact (commands) "
              "| beam 8 exact (commands) | constrained valid |", "|---|---|---|---|---|---|"]
    for sigma in (0.6, 0.8, 1.0):
        counts = collections.Counter()
        for i in range(opts.samples):
            program = programs[i % len(programs)]
            c, a = noisy_logits(program, rng, sigma)
            plain = truncate_at_eos(argmax_decode(c, a))
            counts["argmax valid"] += valid(plain)
            for name, out in [("argmax", plain)] + [(f"beam {b}", constrained_decode(c, a, beam_size=b))
                                                    for b in (1, 8)]:
                counts[f"{name} exact"] += np.array_equal(out, program)
                counts[f"{name} commands"] += np.array_equal(out[:, 0], program[:, 0])
                counts["constrained valid"] += (name != "argmax") * valid(out) / 2
        n = opts.samples
        share = {k: f"{v / n:.1%}" for k, v in counts.items()}
        cells = [share["argmax valid"]] + [f"{share[f'{d} exact']} ({share[f'{d} commands']})"
                                           for d in ("argmax", "beam 1", "beam 8")] + [share["constrained valid"]]
        lines.append(f"| {sigma} | " + " | ".join(cells) + " |")

    from cadrecon.cad.errors import CadError
    from cadrecon.cad.kernel import KernelError, build_solid
    from cadrecon.cad.sequence import CADSequence

    outcomes = collections.Counter()
    start = time.perf_counter()
    for _ in range(opts.build):
        c, a = random_logits(rng, 1.0)
        decoded = (("argmax", truncate_at_eos(argmax_decode(c, a))), ("constrained", constrained_decode(c, a, 4)))
        for name, vec in decoded:
            try:
                geometry = CADSequence.from_vector(vec).to_geometry()
            except CadError as exc:
                outcomes[name, f"not a program ({type(exc).__name__})"] += 1
                continue
            try:
                outcomes[name, "valid solid" if build_solid(geometry).ok else "built, invalid solid"] += 1
            except KernelError:
                outcomes[name, "kernel error"] += 1
    lines += ["", f"## Build outcomes on random logits ({opts.build} programs each, "
              f"{time.perf_counter() - start:.0f} s)", "", "| decoder | outcome | count |", "|---|---|---|"]
    lines += [f"| {d} | {o} | {n} |" for (d, o), n in sorted(outcomes.items())]
    opts.out.parent.mkdir(parents=True, exist_ok=True)
    opts.out.write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
