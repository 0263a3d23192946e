"""Training through the ``cadrecon`` CLI: configs resolve, fit/test run, a killed run resumes exactly,
and the paper's config runs shrunk on 2 CPU DDP processes."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from conftest import ROOT

QUICKSTART = str(ROOT / "configs" / "quickstart.yaml")
FULL = str(ROOT / "configs" / "full.yaml")
TINY = str(ROOT / "tests" / "configs" / "tiny.yaml")
CLI = [sys.executable, "-m", "cadrecon.cli"]


def _env() -> dict:
    env = dict(os.environ, WANDB_MODE="offline", OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1")
    env["PYTHONPATH"] = str(ROOT / "tests") + os.pathsep + env.get("PYTHONPATH", "")
    return env


def _fit_command(shards: Path, run_dir: Path, *extra: str, config: str = QUICKSTART) -> list[str]:
    return [*CLI, "fit", "-c", config, "-c", TINY, f"--data.root={shards}",
            f"--trainer.default_root_dir={run_dir}", f"--trainer.logger.init_args.save_dir={run_dir}",
            f"--checkpoint.dirpath={run_dir / 'checkpoints'}", *extra]


def _run(command: list[str], timeout: float = 600) -> subprocess.CompletedProcess:
    result = subprocess.run(command, env=_env(), capture_output=True, text=True, timeout=timeout, cwd=ROOT)
    assert result.returncode == 0, f"{' '.join(command)}\n{result.stdout[-3000:]}\n{result.stderr[-6000:]}"
    return result


def test_full_config_resolves():
    result = _run([*CLI, "fit", "-c", FULL, "--print_config"], timeout=300)
    assert "backbone: vggt" in result.stdout
    assert "lora_rank: 32" in result.stdout and "image_size: 518" in result.stdout
    assert "devices: 4" in result.stdout and "bf16-mixed" in result.stdout


def test_ablation_is_a_one_line_override():
    result = _run([*CLI, "fit", "-c", QUICKSTART, "--model.aggregator=mean", "--model.camera_input=false",
                   "--print_config"], timeout=300)
    assert "aggregator: mean" in result.stdout and "camera_input: false" in result.stdout


@pytest.mark.slow
def test_fit_then_test_writes_metrics_json(tiny_shards, tmp_path):
    _run(_fit_command(tiny_shards, tmp_path))
    last = tmp_path / "checkpoints" / "last.ckpt"
    assert last.is_file()
    writer = ["--trainer.callbacks+=cadrecon.eval.prediction_writer.DeepCADResultWriter"]
    _run([*CLI, "test", "-c", QUICKSTART, "-c", TINY, f"--data.root={tiny_shards}",
          f"--trainer.default_root_dir={tmp_path}", f"--trainer.logger.init_args.save_dir={tmp_path}",
          f"--ckpt_path={last}", *writer, f"--trainer.callbacks.output_dir={tmp_path / 'test_results'}"])
    written = list(tmp_path.rglob("test_metrics.json"))
    assert len(written) == 1
    metrics = json.loads(written[0].read_text())
    for key in ("acc_cmd", "acc_param", "cd_mean", "cd_median", "invalid_ratio",
                "cadrille_iou_mean", "cadrille_cd_median", "cadrille_invalid_ratio"):  # both protocols
        assert key in metrics
    # the same predictions as DeepCAD result files, from test and from predict
    _run([*CLI, "predict", "-c", QUICKSTART, "-c", TINY, f"--data.root={tiny_shards}",
          f"--trainer.default_root_dir={tmp_path}", f"--trainer.logger.init_args.save_dir={tmp_path}",
          f"--ckpt_path={last}", *writer, f"--trainer.callbacks.output_dir={tmp_path / 'predict_results'}"])
    tested = sorted(p.name for p in (tmp_path / "test_results").glob("*_vec.h5"))
    assert tested and tested == sorted(p.name for p in (tmp_path / "predict_results").glob("*_vec.h5"))
    report = _run([*CLI, "eval", "deepcad", "--results", str(tmp_path / "predict_results")]).stdout
    assert json.loads(report)["n"] == len(tested)
    assert 0.0 <= metrics["acc_cmd"] <= 1.0
    assert 0.0 <= metrics["invalid_ratio"] <= 1.0


def _final_state(run_dir: Path) -> dict:
    checkpoint = torch.load(run_dir / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=True)
    return checkpoint


@pytest.mark.slow
def test_last_checkpoint_is_the_final_state_when_the_best_came_earlier(tiny_shards, tmp_path):
    """The best checkpoint is the first validation's (monitoring ``step``, lower is better), so
    only the latest-state rule writes ``last.ckpt`` later; a rerun then finds the run finished."""
    total = 20  # epochs of 8 batches: the best (first) at step 8, training ends mid-epoch at 20
    steps = [f"--trainer.max_steps={total}", "--checkpoint.monitor=step", "--checkpoint.mode=min"]
    _run(_fit_command(tiny_shards, tmp_path, *steps))
    best = torch.load(tmp_path / "checkpoints" / "best.ckpt", map_location="cpu", weights_only=True)
    assert 0 < best["global_step"] < total
    assert _final_state(tmp_path)["global_step"] == total
    rerun = _run(_fit_command(tiny_shards, tmp_path, *steps))
    assert "resuming from" in rerun.stderr and _final_state(tmp_path)["global_step"] == total


@pytest.mark.slow
def test_killed_fit_resumes_exactly(tiny_shards, tmp_path):
    """SIGKILL a run after its first mid-epoch checkpoints, resume it from the newest complete one,
    and compare with a run that was never interrupted: same global step, same weights."""
    total = 30
    steps = [f"--trainer.max_steps={total}", "--checkpoint.every_n_train_steps=2", "--checkpoint.save_top_k=-1",
             "--checkpoint.filename={epoch}-{step}",
             "--trainer.limit_val_batches=0", "--checkpoint.monitor=null"]
    clean, killed = tmp_path / "clean", tmp_path / "killed"
    _run(_fit_command(tiny_shards, clean, *steps))

    process = subprocess.Popen(_fit_command(tiny_shards, killed, *steps), env=_env(), cwd=ROOT,
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    folder = killed / "checkpoints"
    deadline = time.time() + 300
    while len(list(folder.glob("*step=*.ckpt"))) < 2 and process.poll() is None and time.time() < deadline:
        time.sleep(0.02)
    process.send_signal(signal.SIGKILL)
    process.wait(timeout=60)

    def loadable(path: Path) -> bool:  # the kill may cut the checkpoint being written
        try:
            torch.load(path, map_location="cpu", weights_only=True)
            return True
        except Exception:
            return False

    saved = sorted(folder.glob("*step=*.ckpt"), key=lambda p: int(p.stem.split("step=")[1].split("-")[0]))
    resume_from = [p for p in saved if loadable(p)][-1]
    interrupted_at = torch.load(resume_from, map_location="cpu", weights_only=True)["global_step"]
    assert 0 < interrupted_at < total, "the run was not interrupted mid-training"

    _run(_fit_command(tiny_shards, killed, *steps, f"--ckpt_path={resume_from}"))
    a, b = _final_state(clean), _final_state(killed)
    assert a["global_step"] == b["global_step"] == total
    for name, value in a["state_dict"].items():
        torch.testing.assert_close(b["state_dict"][name], value, rtol=0, atol=0, msg=name)


@pytest.mark.slow
@pytest.mark.ddp
def test_full_config_shrunk_runs_on_two_cpu_ddp_processes(tiny_shards, tmp_path):
    command = _fit_command(
        tiny_shards, tmp_path, "--trainer.accelerator=cpu", "--trainer.devices=2", "--trainer.strategy=ddp",
        "--trainer.precision=32-true", "--trainer.max_steps=2", "--trainer.limit_val_batches=0",
        "--checkpoint.monitor=null", "--model.backbone_checkpoint=null", "--model.lora_rank=4",
        "--trainer.logger=lightning.pytorch.loggers.CSVLogger", f"--trainer.logger.save_dir={tmp_path}",
        config=FULL)
    # LightningCLI resolves the full config, then the tiny overrides; DDP must not hang
    _run(["timeout", "-k", "10", "420", *command], timeout=480)
    checkpoint = torch.load(tmp_path / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=True)
    assert checkpoint["global_step"] == 2
    assert any("lora_A" in key for key in checkpoint["state_dict"])
