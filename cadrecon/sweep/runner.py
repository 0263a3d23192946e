"""The ``local`` launcher: runs a plan's ``cadrecon fit`` / ``cadrecon test`` subprocesses one after
another on this machine (through ``srun`` inside a SLURM job), reusing what finished and
recording every outcome in the variant's ``run.json``; a failed variant does not stop the others.
"""

from __future__ import annotations

import json
import logging
import os
import shlex
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from cadrecon.eval.runs import VariantPaths, read_run_json
from cadrecon.io import write_json_atomic
from cadrecon.sweep.configs import fingerprint, parameter_counts
from cadrecon.sweep.plan import Step, SweepPlan
from cadrecon.sweep.records import checkpoint_in, dump_config, find_finished, read_record

log = logging.getLogger("cadrecon.sweep")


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


def _tail(path: Path, lines: int = 25) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-lines:])
    except FileNotFoundError:
        return ""


def progress(text: str) -> None:
    """A line of the sweep's progress on stderr, flushed (stdout carries the results)."""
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
                progress(f"{prefix}: FAILED: {str(failure).splitlines()[0]}")
                continue
            progress(f"{prefix}: {statuses[step.name]} ({time.time() - started:.0f} s)")
        return statuses

    def _paths(self, name: str) -> VariantPaths:
        return VariantPaths(self.plan.out / name)

    def _update(self, step: Step, **fields: Any) -> dict[str, Any]:
        paths = self._paths(step.name)
        record = {**read_record(paths), **fields}
        write_json_atomic(paths.record, record, sort_keys=True)
        return record

    def _run_step(self, step: Step, prefix: str) -> str:
        paths = self._paths(step.name)
        test_fp = fingerprint(step.test_config)
        fit_fp = fingerprint(step.fit_config) if step.trains else None
        previous = read_record(paths)
        if previous.get("test_fingerprint") not in (None, test_fp):
            raise StepFailed(f"{paths.root} holds a run of another config (the ablation file, scale or base "
                             "changed); sweep into another -o folder, or delete that folder to rerun it")
        if paths.metrics.is_file():
            return "finished before"
        paths.root.mkdir(parents=True, exist_ok=True)
        paths.config.write_text(dump_config(step.test_config))
        if step.trains:
            paths.fit_config.write_text(dump_config(step.fit_config))
        self._update(step, variant=step.name, ablation=str(step.ablation.path.resolve()), scale=self.plan.scale,
                     trains=step.trains, source=step.source, note=step.note, test_fingerprint=test_fp,
                     fit_fingerprint=fit_fp, status="running", error=None)

        collected = self._collect(step)
        if collected:
            return collected
        checkpoint = self._fit(step, paths, prefix) if step.trains else self._source_checkpoint(step)
        self._update(step, checkpoint=str(checkpoint))

        twin = find_finished(self.plan.out, "test_fingerprint", test_fp, exclude=step.name)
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
        if step.trains and not read_record(paths).get("checkpoint"):
            checkpoint = checkpoint_in(paths.checkpoints)
            self._update(step, checkpoint=None if checkpoint is None else str(checkpoint))
        self._write_metrics(step, read_run_json(written[-1]))
        return "collected"

    def _fit(self, step: Step, paths: VariantPaths, prefix: str) -> Path:
        own = read_record(paths)
        if own.get("fit_done") and own.get("checkpoint") and Path(own["checkpoint"]).is_file():
            return Path(own["checkpoint"])  # trained before; its test is what is missing
        # a twin may have finished since the plan was made (another task of a cluster sweep)
        twin = find_finished(self.plan.out, "fit_fingerprint", fingerprint(step.fit_config), exclude=step.name)
        if twin is not None:
            progress(f"{prefix}: checkpoint of {twin.name} (same training config)")
            self._update(step, checkpoint_from=twin.name)
            return Path(read_record(twin)["checkpoint"])
        # an interrupted sweep continues the run where it stopped: fit resumes from the newest
        # loadable checkpoint of its checkpoint folder by itself (cadrecon.train)
        command = [*(SRUN_FIT if self.srun else []), *cli_command("fit", "-c", str(paths.fit_config))]
        progress(f"{prefix}: training (log: {paths.fit_log})")
        started = time.time()
        if _run_logged(command, paths.fit_log) != 0:
            raise StepFailed(f"cadrecon fit failed (log: {paths.fit_log}):\n{_tail(paths.fit_log)}")
        checkpoint = checkpoint_in(paths.checkpoints)
        if checkpoint is None:
            raise StepFailed(f"cadrecon fit left no checkpoint in {paths.checkpoints} (log: {paths.fit_log})")
        self._update(step, fit_s=round(time.time() - started, 1), fit_done=True)
        return checkpoint

    def _source_checkpoint(self, step: Step) -> Path:
        source = read_record(self._paths(step.source))
        checkpoint = source.get("checkpoint")
        if not checkpoint or not Path(checkpoint).is_file():
            raise StepFailed(f"needs the checkpoint of variant {step.source!r}, which has none "
                             f"(status: {source.get('status', 'not run')})")
        return Path(checkpoint)

    def _test(self, step: Step, paths: VariantPaths, checkpoint: Path, prefix: str) -> None:
        shutil.rmtree(paths.test_dir, ignore_errors=True)  # exactly one test_metrics.json below
        progress(f"{prefix}: testing {checkpoint.name} of {checkpoint.parent.parent.name} (log: {paths.test_log})")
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
