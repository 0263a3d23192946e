"""``cadrecon sweep ablations/X.yaml [Y.yaml ...] -o DIR``: every variant of paper tables, trained and tested.

An ablation file is a base config per scale plus named override sets, and the paper table the
variants fill (its layout: :mod:`cadrecon.eval.tables`)::

    base: {paper: ../configs/full.yaml, quickstart: ../configs/quickstart.yaml}
    table: {title: ..., columns: [...], rows: [{label: ..., variant: max, paper: {...}}, ...]}
    variants:
      max: {train: {model.aggregator: max}}             # trains, then tests
      random_views:                                     # tests another variant's checkpoint
        checkpoint_from: attention
        test: {data.selection: random}
    gallery: attention                                  # whose predictions the report shows

``train`` overrides shape the trained model (and its test); ``test`` overrides only the test.
A key is a dotted config path; its value replaces what is there (``data.selection_kwargs:
{lambda_c: 1.0}`` replaces the whole mapping, ``data.selection_kwargs.lambda_c: 1.0`` one entry).
A file may instead take its variants (and base) from another: ``variants_from: other.yaml``
(the paper's per-primitive table reports other metrics of the lambda table's runs).

Each variant's config is resolved through the LightningCLI parser (so a bad key fails before
anything runs) and written to ``DIR/<variant>/``; see :mod:`cadrecon.eval.runs` for the layout.
Runs are keyed by content: a variant whose training config equals another's (in the files swept
together, or finished in DIR by an earlier sweep) reuses its checkpoint, and one whose test
config equals a finished one reuses its metrics, so sweeping every table into one DIR
(``cadrecon sweep ablations/*.yaml -o DIR``) trains each distinct model once. A finished
variant is skipped; a failed one is recorded and the sweep goes on (the exit status is 1 if
any failed).

Launchers: ``local`` runs ``cadrecon fit`` / ``cadrecon test`` subprocesses one after another;
``print`` writes the configs and prints one command line per variant; ``slurm`` writes a job
array (one task per variant) and a submit script that makes the test-only tasks wait for the
tasks that train their checkpoints. Rerunning the sweep locally afterwards collects the metrics.
A SLURM task asks for ``--nodes N`` (``--nodes`` of the sweep, ``trainer.num_nodes`` of every fit)
x ``--ntasks-per-node`` = the fit's ``trainer.devices``, the layout Lightning's SLURM environment
expects, and runs every ``cadrecon fit`` through ``srun`` (one process per device on every node)
and every ``cadrecon test`` through ``srun`` on one device (``--srun``).
"""

from __future__ import annotations

import argparse
import copy
import functools
import hashlib
import json
import logging
import os
import shlex
import shutil
import subprocess
import sys
import time
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from cadrecon.errors import check_output_dir
from cadrecon.eval.runs import SWEEP_FILE, VariantPaths, read_run_json, variant_dirs
from cadrecon.eval.tables import TableSpec, TableSpecError
from cadrecon.io import DocumentError, read_yaml, write_json_atomic

log = logging.getLogger("cadrecon.sweep")

LAUNCHERS = ("local", "print", "slurm")
VARIANT_KEYS = {"train", "test", "checkpoint_from"}


class AblationError(DocumentError):
    """An ablation file is malformed or a variant's config does not resolve; names file and key."""


# ------------------------------------------------------------------------------ files
@dataclass(frozen=True)
class Variant:
    name: str
    train: dict[str, Any]  # dotted key -> value: what the trained model is
    test: dict[str, Any]  # dotted key -> value: test-time only
    checkpoint_from: str | None = None  # test this variant's checkpoint instead of training

    @property
    def trains(self) -> bool:
        return self.checkpoint_from is None


@dataclass(frozen=True)
class Ablation:
    path: Path
    bases: dict[str, Path]  # scale -> base config
    table: TableSpec
    variants: dict[str, Variant]
    gallery: str | None = None

    @property
    def name(self) -> str:
        return self.path.stem


def _overrides(value: Any, where: str) -> dict[str, Any]:
    if value is None:
        return {}
    if not isinstance(value, Mapping) or not all(isinstance(k, str) and k for k in value):
        raise AblationError(f"{where} must map dotted config keys to values, got {value!r}")
    return dict(value)


def load_ablation(path: str | Path) -> Ablation:
    """Read and check an ablation file (paths in it are relative to the file)."""
    path = Path(path)
    data = read_yaml(path, "ablation file", AblationError)
    unknown = set(data) - {"base", "table", "variants", "variants_from", "gallery"}
    if unknown:
        raise AblationError(f"{path}: unknown top-level keys {sorted(unknown)}")
    if "variants_from" in data:
        if {"base", "variants", "gallery"} & set(data):
            raise AblationError(f"{path}: variants_from takes base, variants and gallery from that file; "
                                "do not give them here too")
        source = load_ablation(path.parent / str(data["variants_from"]))
        bases, variants, gallery = source.bases, source.variants, source.gallery
    else:
        bases = _bases(data.get("base"), path)
        variants = _variants(data.get("variants"), path)
        gallery = data.get("gallery")
    table = TableSpec.from_dict(path.stem, data.get("table"), str(path))
    for variant in table.variants:
        if variant not in variants:
            raise AblationError(f"{path}: table row names variant {variant!r}, which is not defined "
                                f"(variants: {', '.join(variants)})")
    if gallery is not None and gallery not in variants:
        raise AblationError(f"{path}: gallery names variant {gallery!r}, which is not defined")
    return Ablation(path, bases, table, variants, gallery)


def _bases(value: Any, path: Path) -> dict[str, Path]:
    if not isinstance(value, Mapping) or not value:
        raise AblationError(f"{path}: base must map each scale to a config file, e.g. "
                            "{paper: ../configs/full.yaml, quickstart: ../configs/quickstart.yaml}")
    bases = {}
    for scale, config in value.items():
        config_path = (path.parent / str(config)).resolve()
        if not config_path.is_file():
            raise AblationError(f"{path}: base config of scale {scale!r} not found: {config_path}")
        bases[str(scale)] = config_path
    return bases


def _variants(value: Any, path: Path) -> dict[str, Variant]:
    if not isinstance(value, Mapping) or not value:
        raise AblationError(f"{path}: variants must be a non-empty mapping of name -> overrides")
    variants = {}
    for name, entry in value.items():
        entry = {} if entry is None else entry
        where = f"{path}: variant {name!r}"
        if not isinstance(entry, Mapping) or set(entry) - VARIANT_KEYS:
            raise AblationError(f"{where} may have only {sorted(VARIANT_KEYS)}, got {entry!r}")
        if not str(name).replace("_", "").replace("-", "").isalnum():
            raise AblationError(f"{where}: a name is letters, digits, '_' and '-' (it names a folder)")
        source = entry.get("checkpoint_from")
        if source is not None and entry.get("train"):
            raise AblationError(f"{where}: a variant that tests {source!r}'s checkpoint cannot change "
                                "the trained model (train overrides); give test overrides only")
        variants[str(name)] = Variant(str(name), _overrides(entry.get("train"), f"{where}: train"),
                                      _overrides(entry.get("test"), f"{where}: test"),
                                      None if source is None else str(source))
    for variant in variants.values():
        source = variant.checkpoint_from
        if source is not None and (source not in variants or not variants[source].trains):
            raise AblationError(f"{path}: variant {variant.name!r}: checkpoint_from must name a variant "
                                f"that trains, got {source!r}")
    return variants


# --------------------------------------------------------------------------- configs
class ConfigResolver:
    """Resolves configs exactly as ``cadrecon fit -c ...`` would, without building anything.

    Building the parser and reading a base config take seconds; :func:`shared_resolver` keeps
    one per process for scripts that sweep several files.
    """

    def __init__(self) -> None:
        from cadrecon.data.datamodule import ShardDataModule
        from cadrecon.models.module import CadReconModule
        from cadrecon.train import CadReconCLI

        class ParseOnly(CadReconCLI):  # the CLI's parser, with nothing seeded or instantiated
            def _set_seed(self) -> None:
                pass

            def instantiate_classes(self) -> None:
                pass

        with warnings.catch_warnings():  # "args given while sys.argv has arguments": they are the sweep's
            warnings.simplefilter("ignore", UserWarning)
            cli = ParseOnly(CadReconModule, ShardDataModule, args=[], run=False, seed_everything_default=0,
                            parser_kwargs={"exit_on_error": False})
        self.parser = cli.parser
        self._bases: dict[tuple, dict[str, Any]] = {}

    def _base(self, config_files: Sequence[Path]) -> dict[str, Any]:
        key = tuple((str(p), Path(p).stat().st_mtime_ns) for p in config_files)  # an edited file is reread
        if key not in self._bases:
            args = [a for p in config_files for a in ("-c", str(p))]
            self._bases[key] = yaml.safe_load(self.parser.dump(self.parser.parse_args(args)))
        return copy.deepcopy(self._bases[key])

    def resolve(self, config_files: Sequence[Path], overrides: Mapping[str, Any]) -> dict[str, Any]:
        """The full config (every key, defaults filled) of ``config_files`` plus ``overrides``.

        Raises ArgumentError (unknown key, wrong type) or KeyError (a path through a non-mapping).
        """
        config = self._base(config_files)
        for key, value in overrides.items():
            _set_path(config, key, copy.deepcopy(value))
        # parse_object checks every key and type, and fills what a class's defaults add
        return yaml.safe_load(self.parser.dump(self.parser.parse_object(copy.deepcopy(config)), skip_validation=True))


@functools.lru_cache(maxsize=1)
def shared_resolver() -> ConfigResolver:
    return ConfigResolver()


def _set_path(config: dict[str, Any], dotted: str, value: Any) -> None:
    node = config
    *parents, leaf = dotted.split(".")
    for index, part in enumerate(parents):
        child = node.get(part)
        if child is None:
            child = node[part] = {}
        if not isinstance(child, dict):
            raise KeyError(f"{'.'.join(parents[:index + 1])} is {child!r}, not a mapping, so {dotted} cannot be set")
        node = child
    node[leaf] = value


def place(config: dict[str, Any], output_dir: Path, checkpoint_dir: Path) -> dict[str, Any]:
    """``config`` writing everything under ``output_dir`` (trainer root, every logger) and its
    checkpoints into ``checkpoint_dir``."""
    config = copy.deepcopy(config)
    config["trainer"]["default_root_dir"] = str(output_dir)
    loggers = config["trainer"].get("logger")
    for logger in loggers if isinstance(loggers, list) else [loggers]:
        if isinstance(logger, dict) and "save_dir" in (logger.get("init_args") or {}):
            logger["init_args"]["save_dir"] = str(output_dir)
    config.setdefault("checkpoint", {})["dirpath"] = str(checkpoint_dir)
    return config


def fingerprint(config: Mapping[str, Any]) -> str:
    """What a run computes, independent of where it writes: equal fingerprints, equal runs."""
    neutral = place(dict(config), Path("."), Path("."))
    return hashlib.sha256(json.dumps(neutral, sort_keys=True, default=str).encode()).hexdigest()[:16]


def parameter_counts(config: Mapping[str, Any]) -> dict[str, int]:
    """Trainable and total parameters of the config's model, built on the meta device (no
    memory, no weights: the counts do not depend on them)."""
    import torch

    from cadrecon.models.finetune import parameter_counts as count
    from cadrecon.models.module import CadReconModule

    model_args = {**config["model"], "backbone_checkpoint": None}
    with torch.device("meta"):
        model = CadReconModule(**model_args)
    counts = count(model)
    return {"params_trainable": counts["trainable"], "params_total": counts["total"]}


# ------------------------------------------------------------------------------ plan
@dataclass
class Step:
    """One variant of the sweep: what it runs and whose checkpoint it tests."""

    ablation: Ablation  # the (first) file that defines the variant
    variant: Variant
    test_config: dict[str, Any]
    fit_config: dict[str, Any] | None  # None: tests ``source``'s checkpoint
    source: str  # the variant whose checkpoint is tested (itself when it trains)
    note: str = ""

    @property
    def name(self) -> str:
        return self.variant.name

    @property
    def trains(self) -> bool:
        return self.fit_config is not None


@dataclass
class SweepPlan:
    ablations: list[Ablation]
    scale: str
    out: Path
    steps: list[Step] = field(default_factory=list)

    def step(self, name: str) -> Step:
        return next(s for s in self.steps if s.name == name)


def shards_root(shards: str) -> str:
    """``--shards`` as ``data.root``: a local folder made absolute, a URL or ``pipe:`` as given."""
    from cadrecon.data.reading import shard_location

    local = shard_location(shards).local_dir
    return shards if local is None else str(Path(shards).resolve())


def plan_sweep(ablations: Sequence[Ablation], scale: str, out: Path, extra_configs: Sequence[Path] = (),
               shards: str | None = None, only: Sequence[str] | None = None,
               resolver: ConfigResolver | None = None, nodes: int = 1) -> SweepPlan:
    """Resolve every variant's configs: the variants that train (of every file) first, then the
    ones that test their checkpoints. A variant whose training config equals an earlier one's (or
    a finished run's in ``out``) tests that checkpoint instead of training; a name in several
    files must mean the same config. ``only`` keeps those variants and the variants that train
    their checkpoints. ``nodes`` sets ``trainer.num_nodes`` of every training config."""
    ablations = list(ablations)
    resolver = resolver or shared_resolver()
    out = Path(out).resolve()
    for path in extra_configs:
        if not Path(path).is_file():
            raise AblationError(f"config not found: {path}")
    common = {"data.root": shards_root(shards)} if shards else {}
    on_nodes = {"trainer.num_nodes": nodes} if nodes != 1 else {}
    defined = {name for ablation in ablations for name in ablation.variants}
    unknown = [n for n in only or () if n not in defined]
    if unknown:
        raise AblationError(f"--only names unknown variants {unknown} (variants: {', '.join(sorted(defined))})")

    plan = SweepPlan(ablations, scale, out)
    trained_by_fingerprint: dict[str, str] = {}
    planned: dict[str, Step] = {}
    for ablation in ablations:
        if scale not in ablation.bases:
            raise AblationError(f"{ablation.path}: no base config for scale {scale!r} "
                                f"(has {', '.join(ablation.bases)})")
        files = [ablation.bases[scale], *[Path(p).resolve() for p in extra_configs]]

        def resolve(variant: Variant, overrides: Mapping[str, Any]) -> dict[str, Any]:
            try:
                return resolver.resolve(files, {**common, **overrides})
            except Exception as error:  # jsonargparse's ArgumentError, or a path through a scalar
                raise AblationError(f"{ablation.path}: variant {variant.name!r} does not resolve at scale "
                                    f"{scale!r}: {error}") from None

        names = list(ablation.variants)
        if only:
            needed = {n for n in only if n in ablation.variants}
            needed |= {ablation.variants[n].checkpoint_from for n in needed} - {None}
            names = [n for n in names if n in needed]
        variants = [ablation.variants[n] for n in names]
        for variant in [v for v in variants if v.trains] + [v for v in variants if not v.trains]:
            name = variant.name
            if variant.trains:
                fit = place(resolve(variant, {**variant.train, **on_nodes}), out / name, out / name / "checkpoints")
                test = _test_placed(resolve(variant, {**variant.train, **variant.test}), out, name)
                fit_fp = fingerprint(fit)
                finished = _find_finished(out, "fit_fingerprint", fit_fp, exclude=name) if out.is_dir() else None
                if fit_fp in trained_by_fingerprint and trained_by_fingerprint[fit_fp] != name:
                    twin = trained_by_fingerprint[fit_fp]
                    step = Step(ablation, variant, test, None, twin, note=f"same training config as {twin}")
                elif finished is not None:
                    trained_by_fingerprint[fit_fp] = finished.name
                    step = Step(ablation, variant, test, None, finished.name,
                                note=f"same training config as {finished.name} (trained before in {out})")
                else:
                    trained_by_fingerprint[fit_fp] = name
                    step = Step(ablation, variant, test, fit, name)
            else:
                source = ablation.variants[variant.checkpoint_from]
                test = _test_placed(resolve(variant, {**source.train, **variant.test}), out, name)
                # the source may itself test a twin's checkpoint
                step = Step(ablation, variant, test, None, planned[source.name].source)
            if name in planned:
                if fingerprint(planned[name].test_config) != fingerprint(step.test_config):
                    raise AblationError(f"variant {name!r} means different configs in {planned[name].ablation.path} "
                                        f"and {ablation.path}: give one of them another name")
                continue
            planned[name] = step
    plan.steps = [s for s in planned.values() if s.trains] + [s for s in planned.values() if not s.trains]
    return plan


def _test_placed(config: dict[str, Any], out: Path, name: str) -> dict[str, Any]:
    return place(config, out / name / "test", out / name / "checkpoints")


# -------------------------------------------------------------------------- records
def _dump(config: Mapping[str, Any]) -> str:
    return yaml.safe_dump(dict(config), sort_keys=False)


def _record(paths: VariantPaths) -> dict[str, Any]:
    return read_run_json(paths.record) if paths.record.is_file() else {}


def _checkpoint_in(directory: Path) -> Path | None:
    """The checkpoint a finished training leaves: the best by the monitored metric, else the last
    (a run too short to validate has no best)."""
    for name in ("best.ckpt", "last.ckpt"):
        if (directory / name).is_file():
            return directory / name
    return None


def _find_finished(out: Path, key: str, value: str, exclude: str) -> VariantPaths | None:
    """Another variant folder of ``out`` whose record has ``key == value`` and that finished it."""
    for name, paths in variant_dirs(out).items():
        record = _record(paths)
        if name == exclude or record.get(key) != value:
            continue
        if key == "fit_fingerprint" and record.get("checkpoint") and Path(record["checkpoint"]).is_file():
            return paths
        if key == "test_fingerprint" and paths.metrics.is_file():
            return paths
    return None


def _tail(path: Path, lines: int = 25) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-lines:])
    except FileNotFoundError:
        return ""


def rebuild_summary(out: Path, ablations: Sequence[Ablation] = (), scale: str | None = None) -> dict[str, Any]:
    """DIR/sweep.json from the variant folders, keeping the tables of earlier sweeps into DIR."""
    summary_path = out / SWEEP_FILE
    summary = read_run_json(summary_path) if summary_path.is_file() else {"tables": {}}
    for ablation in ablations:
        summary["tables"][ablation.name] = {**ablation.table.to_dict(), "ablation": str(ablation.path.resolve()),
                                            "scale": scale, "gallery": ablation.gallery}
    variants = {}
    for name, paths in variant_dirs(out).items():
        record = _record(paths)
        record["metrics"] = read_run_json(paths.metrics) if paths.metrics.is_file() else None
        variants[name] = record
    summary["variants"] = variants
    write_json_atomic(summary_path, summary, sort_keys=True)
    return summary


# ------------------------------------------------------------------------- launchers
def cli_command(*args: str) -> list[str]:
    """``cadrecon ARGS`` through this interpreter (the console script may not be on PATH)."""
    return [sys.executable, "-m", "cadrecon.cli", *args]


# Inside a SLURM job (``--srun``): a fit on every task of the allocation (Lightning reads its ranks
# from srun's environment), a test on one task and one device of the first node.
SRUN_FIT = ["srun", "--kill-on-bad-exit=1"]
SRUN_TEST = ["srun", "--nodes=1", "--ntasks=1", "--ntasks-per-node=1", "--kill-on-bad-exit=1"]
ONE_DEVICE = ["--trainer.devices=1", "--trainer.num_nodes=1"]


def _run_logged(command: list[str], log_path: Path) -> int:
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    env.setdefault("WANDB_MODE", "offline")
    with open(log_path, "w") as log_file:
        log_file.write(shlex.join(command) + "\n\n")
        log_file.flush()
        return subprocess.run(command, stdout=log_file, stderr=subprocess.STDOUT, env=env).returncode


def _progress(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


class LocalRunner:
    """Runs a plan's steps one after another on this machine; every outcome goes to run.json."""

    def __init__(self, plan: SweepPlan, srun: bool = False) -> None:
        self.plan, self.srun = plan, srun
        self._params: dict[str, dict[str, Any]] = {}  # fit fingerprint -> parameter counts

    def run(self) -> dict[str, str]:
        statuses = {}
        for index, step in enumerate(self.plan.steps, 1):
            started = time.time()
            prefix = f"[{index}/{len(self.plan.steps)}] {step.name}"
            try:
                statuses[step.name] = self._run_step(step, prefix)
            except StepFailed as failure:
                statuses[step.name] = "failed"
                self._update(step, status="failed", error=str(failure))
                _progress(f"{prefix}: FAILED: {str(failure).splitlines()[0]}")
                continue
            _progress(f"{prefix}: {statuses[step.name]} ({time.time() - started:.0f} s)")
        return statuses

    def _paths(self, name: str) -> VariantPaths:
        return VariantPaths(self.plan.out / name)

    def _update(self, step: Step, **fields: Any) -> dict[str, Any]:
        paths = self._paths(step.name)
        record = {**_record(paths), **fields}
        write_json_atomic(paths.record, record, sort_keys=True)
        return record

    def _run_step(self, step: Step, prefix: str) -> str:
        paths = self._paths(step.name)
        test_fp = fingerprint(step.test_config)
        fit_fp = fingerprint(step.fit_config) if step.trains else None
        previous = _record(paths)
        if previous.get("test_fingerprint") not in (None, test_fp):
            raise StepFailed(f"{paths.root} holds a run of another config (the ablation file, scale or base "
                             "changed); sweep into another -o folder, or delete that folder to rerun it")
        if paths.metrics.is_file():
            return "finished before"
        paths.root.mkdir(parents=True, exist_ok=True)
        paths.config.write_text(_dump(step.test_config))
        if step.trains:
            paths.fit_config.write_text(_dump(step.fit_config))
        self._update(step, variant=step.name, ablation=str(step.ablation.path.resolve()), scale=self.plan.scale,
                     trains=step.trains, source=step.source, note=step.note, test_fingerprint=test_fp,
                     fit_fingerprint=fit_fp, status="running", error=None)

        collected = self._collect(step)
        if collected:
            return collected
        checkpoint = self._fit(step, paths, prefix) if step.trains else self._source_checkpoint(step)
        self._update(step, checkpoint=str(checkpoint))

        twin = _find_finished(self.plan.out, "test_fingerprint", test_fp, exclude=step.name)
        if twin is not None:
            shutil.copyfile(twin.metrics, paths.metrics)
            self._update(step, status="done", metrics_from=twin.name)
            return f"metrics of {twin.name} (same test config)"
        self._test(step, paths, checkpoint, prefix)
        return "done"

    def _collect(self, step: Step) -> str | None:
        """Metrics of a test that already ran (a printed command, or a sweep stopped before it
        recorded them): the config check above makes sure they are this config's."""
        paths = self._paths(step.name)
        written = sorted(paths.test_dir.rglob("test_metrics.json"), key=lambda p: p.stat().st_mtime)
        if not written:
            return None
        if step.trains and not _record(paths).get("checkpoint"):
            checkpoint = _checkpoint_in(paths.checkpoints)
            self._update(step, checkpoint=None if checkpoint is None else str(checkpoint))
        self._write_metrics(step, read_run_json(written[-1]))
        return "collected"

    def _fit(self, step: Step, paths: VariantPaths, prefix: str) -> Path:
        own = _record(paths)
        if own.get("fit_done") and own.get("checkpoint") and Path(own["checkpoint"]).is_file():
            return Path(own["checkpoint"])  # trained before; its test is what is missing
        # a twin may have finished since the plan was made (another task of a cluster sweep)
        twin = _find_finished(self.plan.out, "fit_fingerprint", fingerprint(step.fit_config), exclude=step.name)
        if twin is not None:
            _progress(f"{prefix}: checkpoint of {twin.name} (same training config)")
            self._update(step, checkpoint_from=twin.name)
            return Path(_record(twin)["checkpoint"])
        # an interrupted sweep continues the run where it stopped: fit resumes from the newest
        # loadable checkpoint of its checkpoint folder by itself (cadrecon.train)
        command = [*(SRUN_FIT if self.srun else []), *cli_command("fit", "-c", str(paths.fit_config))]
        _progress(f"{prefix}: training (log: {paths.fit_log})")
        started = time.time()
        if _run_logged(command, paths.fit_log) != 0:
            raise StepFailed(f"cadrecon fit failed (log: {paths.fit_log}):\n{_tail(paths.fit_log)}")
        checkpoint = _checkpoint_in(paths.checkpoints)
        if checkpoint is None:
            raise StepFailed(f"cadrecon fit left no checkpoint in {paths.checkpoints} (log: {paths.fit_log})")
        self._update(step, fit_s=round(time.time() - started, 1), fit_done=True)
        return checkpoint

    def _source_checkpoint(self, step: Step) -> Path:
        source = _record(self._paths(step.source))
        checkpoint = source.get("checkpoint")
        if not checkpoint or not Path(checkpoint).is_file():
            raise StepFailed(f"needs the checkpoint of variant {step.source!r}, which has none "
                             f"(status: {source.get('status', 'not run')})")
        return Path(checkpoint)

    def _test(self, step: Step, paths: VariantPaths, checkpoint: Path, prefix: str) -> None:
        shutil.rmtree(paths.test_dir, ignore_errors=True)  # exactly one test_metrics.json below
        _progress(f"{prefix}: testing {checkpoint.name} of {checkpoint.parent.parent.name} (log: {paths.test_log})")
        started = time.time()
        command = cli_command("test", "-c", str(paths.config), f"--ckpt_path={checkpoint}")
        if self.srun:
            command = [*SRUN_TEST, *command, *ONE_DEVICE]
        if _run_logged(command, paths.test_log) != 0:
            raise StepFailed(f"cadrecon test failed (log: {paths.test_log}):\n{_tail(paths.test_log)}")
        written = list(paths.test_dir.rglob("test_metrics.json"))
        if len(written) != 1:
            raise StepFailed(f"cadrecon test wrote {len(written)} test_metrics.json under {paths.test_dir}, "
                             f"expected 1 (log: {paths.test_log})")
        self._update(step, test_s=round(time.time() - started, 1))
        self._write_metrics(step, read_run_json(written[0]))

    def _write_metrics(self, step: Step, metrics: dict[str, Any]) -> None:
        key = json.dumps(step.test_config["model"], sort_keys=True, default=str)
        if key not in self._params:
            try:
                self._params[key] = parameter_counts(step.test_config)
            except Exception as error:  # a count is a column of one table; the metrics stand without it
                log.warning("%s: parameter count failed: %s", step.name, error)
                self._params[key] = {}
        write_json_atomic(self._paths(step.name).metrics, {**metrics, **self._params[key]}, sort_keys=True)
        self._update(step, status="done")


class StepFailed(RuntimeError):
    """One variant failed; the sweep records why and goes on with the others."""


def print_commands(plan: SweepPlan) -> list[str]:
    """Write every variant's configs and return one shell line per variant still to run."""
    lines = []
    for step in plan.steps:
        paths = VariantPaths(plan.out / step.name)
        if paths.metrics.is_file():
            continue
        _write_configs(plan, step, paths)
        # a finished source names its checkpoint; one still to train will leave best.ckpt
        recorded = _record(VariantPaths(plan.out / step.source)).get("checkpoint")
        checkpoint = recorded or plan.out / step.source / "checkpoints" / "best.ckpt"
        test = shlex.join(["cadrecon", "test", "-c", str(paths.config), f"--ckpt_path={checkpoint}"])
        if step.trains and not _record(paths).get("fit_done"):
            fit = ["cadrecon", "fit", "-c", str(paths.fit_config)]  # resumes an interrupted run by itself
            lines.append(shlex.join(fit) + " && " + test)
        else:
            lines.append(test)
    return lines


def _write_configs(plan: SweepPlan, step: Step, paths: VariantPaths) -> None:
    paths.root.mkdir(parents=True, exist_ok=True)
    paths.config.write_text(_dump(step.test_config))
    if step.trains:
        paths.fit_config.write_text(_dump(step.fit_config))
    record = {**_record(paths), "variant": step.name, "ablation": str(step.ablation.path.resolve()),
              "scale": plan.scale,
              "trains": step.trains, "source": step.source, "note": step.note,
              "test_fingerprint": fingerprint(step.test_config),
              "fit_fingerprint": fingerprint(step.fit_config) if step.trains else None}
    record.setdefault("status", "planned")
    write_json_atomic(paths.record, record, sort_keys=True)


def write_slurm(plan: SweepPlan, sweep_args: Sequence[str], nodes: int = 1) -> Path:
    """DIR/sweep.sbatch (a job array, task i = variant i, each on ``nodes`` nodes x one task per
    device) and DIR/submit.sh, which submits the training tasks and then the test-only tasks with a
    dependency on the tasks they need."""
    steps = [s for s in plan.steps if not VariantPaths(plan.out / s.name).metrics.is_file()]
    for step in steps:
        _write_configs(plan, step, VariantPaths(plan.out / step.name))
    names = [s.name for s in steps]
    fit = next((s.fit_config for s in steps if s.trains), plan.steps[0].test_config)
    devices = fit["trainer"].get("devices", 1)
    devices = devices if isinstance(devices, int) and devices > 0 else 1  # "auto" or a list: one task
    gpus = f"#SBATCH --gres=gpu:{devices}\n" if fit["trainer"].get("accelerator") in ("gpu", "cuda") else ""
    sweep_command = shlex.join(["cadrecon", "sweep", *sweep_args, "--srun"])
    script = plan.out / "sweep.sbatch"
    script.write_text(
        "#!/bin/bash\n"
        f"#SBATCH --job-name=cadrecon-{plan.ablations[0].name if len(plan.ablations) == 1 else 'sweep'}\n"
        f"#SBATCH --output={plan.out}/slurm-%A_%a.out\n"
        # Lightning under SLURM: srun starts one process per device, on every node
        f"#SBATCH --nodes={nodes}\n#SBATCH --ntasks-per-node={devices}\n"
        f"{gpus}"
        "# add --time, --partition, --account, --cpus-per-task as your cluster requires\n"
        f"# one array task per variant; submit with: bash {plan.out}/submit.sh\n"
        f"VARIANTS=({' '.join(names)})\n"
        f"cd {shlex.quote(str(Path.cwd()))}\n"
        f"exec {sweep_command} --launcher local --only \"${{VARIANTS[$SLURM_ARRAY_TASK_ID]}}\"\n")
    index = {name: i for i, name in enumerate(names)}
    trained = [index[s.name] for s in steps if s.trains]
    waiting = [s for s in steps if not s.trains]
    submit = ["#!/bin/bash", "set -euo pipefail"]
    if trained:
        submit.append(f"train=$(sbatch --parsable --array={','.join(map(str, trained))} {script})")
        submit.append('echo "training tasks: $train"')
    if waiting:
        needs = sorted({index[s.source] for s in waiting if s.source in index})
        dependency = (" --dependency=afterok:" + ":".join(f"${{train}}_{i}" for i in needs)) if needs else ""
        submit.append(f"sbatch --array={','.join(str(index[s.name]) for s in waiting)}{dependency} {script}")
    (plan.out / "submit.sh").write_text("\n".join(submit) + "\n")
    return script


# ------------------------------------------------------------------------------- main
def sweep(ablations: str | Sequence[str], out: str, scale: str = "paper", only: Sequence[str] | None = None,
          launcher: str = "local", shards: str | None = None, config: Sequence[str] = (), nodes: int = 1,
          srun: bool = False) -> dict[str, Any]:
    """Run (``local``), print (``print``) or write a SLURM array for (``slurm``) every variant of
    the ablation files; returns the sweep summary (DIR/sweep.json's content, plus ``statuses``
    of this run's variants for ``local``). ``nodes``: nodes per training run; ``srun``: run the
    commands through srun (inside a SLURM job, as the ``slurm`` launcher's tasks do)."""
    if nodes < 1:
        raise AblationError(f"--nodes must be at least 1, got {nodes}")
    if launcher not in LAUNCHERS:
        raise AblationError(f"launcher must be one of {', '.join(LAUNCHERS)}, got {launcher!r}")
    loaded = [load_ablation(a) for a in ([ablations] if isinstance(ablations, (str, Path)) else ablations)]
    _progress(f"resolving {sum(len(a.variants) for a in loaded)} variants of "
              f"{', '.join(str(a.path) for a in loaded)} at scale {scale}")
    plan = plan_sweep(loaded, scale, Path(out), [Path(c) for c in config], shards, only, nodes=nodes)
    check_output_dir(plan.out, "sweep folder")
    summary = rebuild_summary(plan.out, loaded, scale)  # a report of DIR has the tables while runs go on
    # this sweep again, as a command (what cluster tasks run, and what collects printed runs)
    args = [*(str(a.path.resolve()) for a in loaded), "-o", str(plan.out), "--scale", scale]
    args += ["--shards", shards_root(shards)] if shards else []
    args += ["--nodes", str(nodes)] if nodes != 1 else []
    args += [a for c in config for a in ("--config", str(Path(c).resolve()))]
    if launcher == "print":
        print("\n".join(print_commands(plan)))
        collect = ["cadrecon", "sweep", *args, *(["--only", *only] if only else [])]
        print(f"# then collect the metrics (runs nothing that finished): {shlex.join(collect)}")
        summary = rebuild_summary(plan.out)
    elif launcher == "slurm":
        script = write_slurm(plan, args, nodes)
        print(f"bash {plan.out / 'submit.sh'}   # submits {script}")
        summary = rebuild_summary(plan.out)
    else:
        statuses = LocalRunner(plan, srun).run()
        summary = {**rebuild_summary(plan.out), "statuses": statuses}
    return summary


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="cadrecon sweep", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("ablations", nargs="+", metavar="ABLATION",
                        help="ablation files (ablations/*.yaml); several share their runs where configs agree")
    parser.add_argument("-o", "--out", required=True, help="sweep folder (one folder per variant)")
    parser.add_argument("--scale", default="paper",
                        help="which base config of the files: paper or quickstart (default: %(default)s)")
    parser.add_argument("--only", nargs="+", metavar="NAME",
                        help="these variants (and the variants that train the checkpoints they test)")
    parser.add_argument("--launcher", choices=LAUNCHERS, default="local",
                        help="local: run here, one after another; print: print the commands; "
                             "slurm: write a job array (default: local)")
    parser.add_argument("--shards", default=None,
                        help="shard folder, URL or pattern (sets data.root; see `cadrecon fit --data.root`)")
    parser.add_argument("--nodes", type=int, default=1,
                        help="nodes per training run (trainer.num_nodes; the slurm launcher asks for them)")
    parser.add_argument("--srun", action="store_true",
                        help="run fit/test through srun: what the slurm launcher's tasks do inside their job")
    parser.add_argument("--config", action="append", default=[], metavar="FILE",
                        help="extra config applied after the base, before the variant (repeatable)")
    options = parser.parse_args(argv)
    try:
        summary = sweep(options.ablations, options.out, options.scale, options.only, options.launcher,
                        options.shards, options.config, options.nodes, options.srun)
    except (AblationError, TableSpecError) as error:
        parser.error(str(error))
    if options.launcher == "local":
        statuses = summary["statuses"]
        width = max(map(len, statuses), default=0)
        for name, status in statuses.items():
            metrics = (summary["variants"].get(name) or {}).get("metrics") or {}
            shown = "  ".join(f"{k}={metrics[k]:.4f}" for k in ("acc_cmd", "acc_param", "cd_mean", "invalid_ratio")
                              if isinstance(metrics.get(k), (int, float)))
            print(f"{name:<{width}}  {status:<24}  {shown}")
        print(f"-> {Path(options.out) / SWEEP_FILE}", file=sys.stderr)
        if any(s == "failed" for s in statuses.values()):
            raise SystemExit(1)
