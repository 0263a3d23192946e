"""The ``print`` and ``slurm`` launchers: every variant's configs written into the sweep folder, and
the commands that run them elsewhere, as shell lines (``print``) or a SLURM job array with its
submit script (``slurm``); rerunning the sweep locally afterwards collects their metrics.
"""

from __future__ import annotations

import shlex
from collections.abc import Sequence
from pathlib import Path

from cadrecon.eval.runs import VariantPaths
from cadrecon.io import write_json_atomic
from cadrecon.sweep.configs import fingerprint
from cadrecon.sweep.plan import Step, SweepPlan
from cadrecon.sweep.records import dump_config, read_record


def print_commands(plan: SweepPlan) -> list[str]:
    """Write every variant's configs and return one shell line per variant still to run."""
    lines = []
    for step in plan.steps:
        paths = VariantPaths(plan.out / step.name)
        if paths.metrics.is_file():
            continue
        _write_configs(plan, step, paths)
        # a finished source names its checkpoint; one still to train will leave best.ckpt
        recorded = read_record(VariantPaths(plan.out / step.source)).get("checkpoint")
        checkpoint = recorded or plan.out / step.source / "checkpoints" / "best.ckpt"
        test = shlex.join(["cadrecon", "test", "-c", str(paths.config), f"--ckpt_path={checkpoint}"])
        if step.trains and not read_record(paths).get("fit_done"):
            fit = ["cadrecon", "fit", "-c", str(paths.fit_config)]  # resumes an interrupted run by itself
            lines.append(shlex.join(fit) + " && " + test)
        else:
            lines.append(test)
    return lines


def _write_configs(plan: SweepPlan, step: Step, paths: VariantPaths) -> None:
    paths.root.mkdir(parents=True, exist_ok=True)
    paths.config.write_text(dump_config(step.test_config))
    if step.trains:
        paths.fit_config.write_text(dump_config(step.fit_config))
    record = {**read_record(paths), "variant": step.name, "ablation": str(step.ablation.path.resolve()),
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
