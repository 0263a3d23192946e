"""The VGGT-CAD LightningModule: posed views -> program logits, losses, metrics.

    images (B,S,3,H,W) ─┐                         ┌─ camera slot (B,S,2C) ─► camera decoder ─► pose enc (B,S,9)
    cameras ─► camera encoder ─► tokens (B,S,C) ─►│ backbone (VGGT)
                                                  └─ patch tokens (B,S,h,w,2C) ─► aggregator ─► z (B,d_z)
    z ─► non-autoregressive decoder ─► command logits (B,60,6), argument logits (B,60,16,256)

Every choice the paper ablates is a constructor argument, so an ablation is a config override:
``camera_input`` (no-camera baseline), ``camera_decoder`` (camera reconstruction loss),
``aggregator`` (attention / mean / max), ``finetune`` (lora / full / frozen), ``backbone``.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import lightning.pytorch as pl
import numpy as np
import torch
from torch import Tensor
from torchmetrics import MeanMetric

from cadrecon.io import write_json_atomic
from cadrecon.metrics.suite import ProgramMetrics
from cadrecon.models import backbones
from cadrecon.models.aggregators import AGGREGATORS
from cadrecon.models.camera_condition import (
    CameraConditionDecoder,
    CameraConditionEncoder,
    CameraRayEmbedding,
    camera_pose_encoding,
)
from cadrecon.models.decoder import ProgramLogits, SequenceDecoder
from cadrecon.models.finetune import apply_finetuning, parameter_counts
from cadrecon.models.losses import LossSet
from cadrecon.models.program_memory import ProgramMemory
from cadrecon.models.verification import VERIFIERS

log = logging.getLogger(__name__)

COPY_HEAD = "decoder.copy."  # the decoder's RetrievedProgramCopy, there with model.program_memory
# The arguments that say how a trained model decodes and is scored, not what it learned: no weight
# depends on them, so `cadrecon test` / `predict` / `validate` of a checkpoint take them from the
# command's own config where it sets them (an ablation's test-time variant, `--model.beam_size=8`)
# and from the checkpoint's hyper-parameters elsewhere (cadrecon/train.py, _parse_ckpt_path).
EVALUATION_ARGUMENTS = frozenset({
    "constrained_decoding", "beam_size", "choose_buildable", "verifier", "verifier_kwargs",
    "eval_geometry", "eval_workers", "eval_timeout_s", "eval_seed", "protocols",
})


class NonFiniteLossError(RuntimeError):
    """Training produced a NaN or infinite loss; stopping keeps the checkpoints saved so far."""


def stop_on_non_finite_loss(module: pl.LightningModule, losses: Mapping[str, Tensor],
                            batch: Mapping[str, Any]) -> None:
    """Raise :class:`NonFiniteLossError` before the optimizer step when ``losses["loss"]`` is not
    finite on any rank. A non-finite loss would step NaN into every weight and the next checkpoint
    would save them over good ones; all ranks decide together, so none is left waiting in DDP."""
    finite = bool(torch.isfinite(losses["loss"].detach()))
    if not module.trainer.strategy.reduce_boolean_decision(finite, all=True):
        bad = sorted(k for k, v in losses.items() if not torch.isfinite(v.detach()).all())
        where = ", ".join(bad) or "on another rank"
        raise NonFiniteLossError(f"non-finite training loss at step {module.global_step} ({where}; "
                                 f"batch {list(batch.get('id', []))}): stopped before the optimizer step, "
                                 "checkpoints saved so far are kept")


class CadReconModule(pl.LightningModule):
    """VGGT-CAD (paper §III).

    Args:
        backbone: registered backbone name (``vggt``, ``frame``).
        backbone_kwargs: the backbone's own arguments (VGGT's Aggregator arguments for ``vggt``).
        backbone_checkpoint: official VGGT weights: a local file or a hub id such as
            ``facebook/VGGT-1B`` (only then is the network used).
        init_checkpoint: weights of the whole model to start from (after ``backbone_checkpoint``
            and fine-tuning are applied): a checkpoint file with a ``state_dict`` of this very
            architecture (a ``cadrecon fit`` checkpoint), or ``cadrecon:NAME`` for one shipped in
            ``cadrecon/priors/``; loaded strictly, weights only. A run trained on other programs
            hands its model on this way (the quickstart starts from ``cadrecon:quickstart_model``).
            The one part it may lack is the copy head of ``program_memory`` (a starting point
            trained without a memory): that starts from its initialisation, which copies.
        finetune: ``lora`` (paper), ``full`` (SFT) or ``frozen``.
        lora_rank / lora_alpha / lora_dropout / lora_targets: LoRA settings (targets: module
            name suffixes or a regex; None keeps the fine-tuning module's default).
        feature_layer: which backbone layer feeds the aggregator and the camera decoder.
        camera_input: encode the cameras into the camera slot; False keeps VGGT's own camera
            token (the paper's no-camera baseline).
        camera_decoder: reconstruct each view's camera from its camera-slot feature (+ loss).
        camera_encoder_kwargs: arguments of :class:`CameraConditionEncoder` (depth = L_cam, ...).
        camera_decoder_kwargs: arguments of :class:`CameraConditionDecoder`.
        camera_decoder_input: what the camera decoder reads: ``camera_slot`` (the paper: each
            view's camera-slot output) or ``patches`` (the mean of each view's patch features,
            before any ray embedding, so the camera loss teaches the vision path the views'
            geometry instead of reading back the slot's own input).
        camera_rays: add :class:`CameraRayEmbedding` (beyond the paper): each patch feature gets
            its pixel's ray, and the decoder's memory the rig (look-at point and distance), so
            the cameras reach the program; needs ``camera_input``.
        camera_rays_kwargs: arguments of :class:`CameraRayEmbedding` (``reference_frame``, ...).
        program_memory: retrieve, for every input, the training program whose views look most
            like its views (:mod:`cadrecon.models.program_memory`, beyond the paper) and hand it
            to the decoder to copy and edit (``SequenceDecoder(retrieved_program=True)``); the
            memory is built from the training split when a fit starts and saved with the run.
        program_memory_kwargs: arguments of :class:`ProgramMemory` (``index_views``, ...).
        verifier: at test and predict time, choose each input's program by rendering candidates
            at its cameras (:mod:`cadrecon.models.verification`, beyond the paper; a
            :data:`VERIFIERS` name, e.g. ``silhouette``): the beam's programs and the memory's
            nearest ``verifier_kwargs.retrieved`` training programs, each placed on the visual
            hull's box; the kept program is the placed one. Validation scores the decoder alone.
        verifier_kwargs: arguments of the verifier (``retrieved``, ``hull_resolution``, ...).
        aggregator: registered cross-view aggregator (``attention``, ``mean``, ``max``).
        aggregator_kwargs: its arguments beyond input/latent sizes.
        latent_dim: size of the global latent z.
        decoder_kwargs: arguments of :class:`SequenceDecoder` (d_model, num_layers, ...).
        losses: loss terms ``[{"name", "weight", "init_args"}]``; the camera term is dropped
            when ``camera_decoder`` is False.
        lr / weight_decay / betas: Adam (paper: lr 1e-3); weight decay > 0 switches to AdamW.
        scheduler: ``constant`` or ``cosine`` (with ``warmup_steps`` of linear warm-up).
        constrained_decoding: decode predictions with the grammar (else plain argmax).
        beam_size: beam width of the constrained decoder.
        choose_buildable: at test and predict time, build the constrained beam's programs in the
            kernel and keep the most probable one that is a valid solid (``most_buildable``);
            costs up to ``beam_size`` kernel builds per sample. Validation keeps the plain beam.
        eval_geometry: compute the geometric metrics at test time (builds solids).
        protocols: which geometric protocols: ``deepcad`` (Chamfer distance, invalid ratio of
            DeepCAD's evaluate_ae_cd.py) and/or ``cadrille`` (IoU, unit-cube Chamfer distance,
            IR of cadrille's evaluate.py); see :mod:`cadrecon.metrics.suite`.
        eval_workers / eval_timeout_s / eval_seed: the solid-building pool and sampling seed.
    """

    def __init__(
        self,
        backbone: str = "vggt",
        backbone_kwargs: dict[str, Any] | None = None,
        backbone_checkpoint: str | None = None,
        init_checkpoint: str | None = None,
        finetune: str = "lora",
        lora_rank: int = 32,
        lora_alpha: float | None = None,
        lora_dropout: float = 0.0,
        lora_targets: list[str] | str | None = None,
        feature_layer: int = -1,
        camera_input: bool = True,
        camera_decoder: bool = True,
        camera_encoder_kwargs: dict[str, Any] | None = None,
        camera_decoder_kwargs: dict[str, Any] | None = None,
        camera_decoder_input: str = "camera_slot",
        camera_rays: bool = False,
        camera_rays_kwargs: dict[str, Any] | None = None,
        program_memory: bool = False,
        program_memory_kwargs: dict[str, Any] | None = None,
        verifier: str | None = None,
        verifier_kwargs: dict[str, Any] | None = None,
        aggregator: str = "attention",
        aggregator_kwargs: dict[str, Any] | None = None,
        latent_dim: int = 256,
        decoder_kwargs: dict[str, Any] | None = None,
        losses: list[dict[str, Any]] | None = None,
        lr: float = 1e-3,
        weight_decay: float = 0.0,
        betas: Sequence[float] = (0.9, 0.999),
        scheduler: str = "constant",
        warmup_steps: int = 0,
        constrained_decoding: bool = True,
        beam_size: int = 4,
        choose_buildable: bool = False,
        eval_geometry: bool = True,
        eval_workers: int = 2,
        eval_timeout_s: float = 30.0,
        eval_seed: int = 0,
        protocols: Sequence[str] = ("deepcad",),
    ) -> None:
        super().__init__()
        self.save_hyperparameters()
        if scheduler not in ("constant", "cosine"):
            raise ValueError(f"scheduler must be 'constant' or 'cosine', got {scheduler!r}")
        if camera_decoder_input not in ("camera_slot", "patches"):
            raise ValueError(f"camera_decoder_input must be 'camera_slot' or 'patches', got {camera_decoder_input!r}")
        if beam_size < 1:  # quoted: the CLI names the config key; 0 would fail only when test decodes
            raise ValueError(f"'beam_size' must be >= 1 (the decoder's beam width), got {beam_size}")
        if camera_rays and not camera_input:
            raise ValueError("camera_rays=true embeds the input cameras, but camera_input=false withholds them")

        kwargs = dict(backbone_kwargs or {})
        kwargs.setdefault("output_layers", [feature_layer])
        self.backbone = backbones.build(backbone, **kwargs)
        if backbone_checkpoint:
            from cadrecon.models.backbones.checkpoint import load_backbone_weights

            report = load_backbone_weights(self.backbone, backbone_checkpoint)
            log.info("backbone weights from %s: %s", backbone_checkpoint, report)
        targets = {} if lora_targets is None else {"target_modules": lora_targets}
        apply_finetuning(self.backbone, finetune, rank=lora_rank, alpha=lora_alpha, dropout=lora_dropout, **targets)

        if camera_input:
            # The encoder's tokens take VGGT's camera-token slot, so the official token is
            # never used; a trainable parameter without gradient would break DDP's reducer.
            self.backbone.camera_token.requires_grad_(False)
        feature_dim = self.backbone.output_dim
        self.camera_encoder = (CameraConditionEncoder(embed_dim=self.backbone.embed_dim,
                                                      **(camera_encoder_kwargs or {}))
                               if camera_input else None)
        self.camera_head = (CameraConditionDecoder(in_dim=feature_dim, **(camera_decoder_kwargs or {}))
                            if camera_decoder else None)
        self.aggregator = AGGREGATORS.build(aggregator, in_channels=feature_dim, latent_dim=latent_dim,
                                            **(aggregator_kwargs or {}))
        memory_tokens = (decoder_kwargs or {}).get("memory_tokens", 1)
        if self.aggregator.output == "tokens" and memory_tokens != 1:
            raise ValueError(f"aggregator={aggregator!r} hands the decoder a token set, but "
                             f"decoder_kwargs.memory_tokens={memory_tokens} turns one latent vector into tokens")
        self.camera_rays = (CameraRayEmbedding(feature_dim, latent_dim, **(camera_rays_kwargs or {}))
                            if camera_rays else None)
        if "retrieved_program" in (decoder_kwargs or {}):
            raise ValueError("decoder_kwargs.retrieved_program is set by model.program_memory (the decoder reads "
                             "a retrieved program exactly when there is a memory to retrieve it from)")
        self.program_memory = ProgramMemory(**(program_memory_kwargs or {})) if program_memory else None
        self.decoder = SequenceDecoder(latent_dim=latent_dim, retrieved_program=program_memory,
                                       **(decoder_kwargs or {}))
        self.verifier = VERIFIERS.build(verifier, **(verifier_kwargs or {})) if verifier else None
        for option in ("retrieved", "same_commands"):
            if self.verifier is not None and getattr(self.verifier, option) and not program_memory:
                raise ValueError(f"model.verifier_kwargs.{option}={getattr(self.verifier, option)} takes candidates "
                                 f"from the program memory, but model.program_memory is false (turn it on, or set "
                                 f"{option}: 0)")
        terms = losses if losses is not None else [{"name": "cad", "weight": 1.0},
                                                    {"name": "camera", "weight": 1.0}]
        if not camera_decoder:
            terms = [t for t in terms if t["name"] != "camera"]
        self.losses = LossSet(terms)
        self._init_metrics()
        if init_checkpoint:
            self._load_initial_weights(init_checkpoint)

    def _load_initial_weights(self, source: str) -> None:
        from cadrecon.models.backbones.checkpoint import SHIPPED_SCHEME, shipped_prior
        from cadrecon.models.checkpoint_io import read_checkpoint_file

        path = shipped_prior(source) if source.startswith(SHIPPED_SCHEME) else Path(source)
        state = read_checkpoint_file(path)["state_dict"]
        missing, unexpected = self.load_state_dict(state, strict=False)
        # A starting point trained without a program memory has no copy head: it starts at its
        # initialisation, which writes the retrieved program (SequenceDecoder's copy), and
        # every other weight still has to match.
        if not any(k.startswith(COPY_HEAD) for k in state):
            kept = [k for k in missing if not k.startswith(COPY_HEAD)]
            if len(kept) < len(missing):
                log.info("init_checkpoint %s has no copy head: it starts from its initialisation", source)
            missing = kept
        if missing or unexpected:
            raise ValueError(f"init_checkpoint {source}: not this model's weights (missing {sorted(missing)[:4]}, "
                             f"unexpected {sorted(unexpected)[:4]} of {len(missing)} / {len(unexpected)} keys)")
        log.info("model weights from %s", path)

    # ------------------------------------------------------------------ model
    def forward(self, batch: Mapping[str, Any]) -> dict[str, Tensor]:
        images: Tensor = batch["images"]  # (B, S, 3, H, W)
        view_mask: Tensor = batch["view_mask"]  # (B, S)
        height, width = images.shape[-2:]
        camera_tokens = None
        if self.camera_encoder is not None:
            camera_tokens = self.camera_encoder(batch["extrinsics"], batch["intrinsics"], (height, width),
                                                has_camera=batch["has_camera"], view_mask=view_mask)
        layers, patch_start = self.backbone(images, camera_tokens)
        features = layers[-1]  # (B, S, P, 2C): the one requested layer
        grid_h, grid_w = self.backbone.patch_grid(height, width)
        patches = features[:, :, patch_start:].unflatten(2, (grid_h, grid_w)).float()  # (B, S, h, w, 2C)
        rig = None
        if self.camera_rays is not None:
            has_camera = batch["has_camera"] & view_mask
            rays, rig = self.camera_rays(batch["extrinsics"].float(), batch["intrinsics"].float(), has_camera,
                                         (grid_h, grid_w), (height, width))
            aggregated = self.aggregator(patches + rays, view_mask)
        else:
            aggregated = self.aggregator(patches, view_mask)
        retrieved = None
        if self.program_memory is not None:  # never a sample's own program (module doc of program_memory)
            retrieved = self.program_memory(images, view_mask, exclude=batch.get("id"))  # (B, 60, 17)
        if aggregated.tokens is not None:
            tokens, bias = aggregated.tokens, aggregated.token_bias
            if rig is not None:  # the rig token, read with no bias
                tokens = torch.cat([tokens, rig[:, None]], dim=1)
                bias = torch.cat([bias, bias.new_zeros(bias.shape[0], 1)], dim=1)
            logits: ProgramLogits = self.decoder(tokens=tokens, token_bias=bias, retrieved=retrieved)
        else:
            logits = self.decoder(aggregated.latent if rig is None else aggregated.latent + rig, retrieved=retrieved)
        out = {"command_logits": logits.command_logits, "args_logits": logits.args_logits,
               "view_weights": aggregated.view_weights}
        if retrieved is not None:
            out["retrieved"] = retrieved
        if self.camera_head is not None:
            camera_features = (features[:, :, 0] if self.hparams.camera_decoder_input == "camera_slot"
                               else features[:, :, patch_start:].mean(2))
            out["camera_pred"] = self.camera_head(camera_features.float())  # (B, S, 9)
        return out

    def _losses(self, batch: Mapping[str, Any], out: Mapping[str, Tensor]) -> dict[str, Tensor]:
        inputs = {"command_logits": out["command_logits"], "args_logits": out["args_logits"],
                  "cad": batch["cad"]}
        if self.camera_head is not None:
            height, width = batch["images"].shape[-2:]
            # Shards always carry the GT cameras, also when they are withheld from the input
            # (no-camera ablation), so every real view supervises the camera decoder.
            reference = self.camera_encoder.reference_frame if self.camera_encoder else "first_view"
            target = camera_pose_encoding(batch["extrinsics"], batch["intrinsics"], (height, width), reference)
            inputs.update(camera_pred=out["camera_pred"], camera_target=target, camera_valid=batch["view_mask"])
        return self.losses(**inputs)

    # --------------------------------------------------------------- training
    def training_step(self, batch: Mapping[str, Any], batch_idx: int) -> Tensor:
        out = self(batch)
        losses = self._losses(batch, out)
        batch_size = batch["images"].shape[0]
        self.log_dict({f"train/{k}": v.detach() for k, v in losses.items()}, batch_size=batch_size,
                      prog_bar=False)
        self.log("train/loss_step", losses["loss"].detach(), prog_bar=True, batch_size=batch_size)
        stop_on_non_finite_loss(self, losses, batch)
        return losses["loss"]

    def configure_optimizers(self) -> dict[str, Any]:
        hp = self.hparams
        params = [p for p in self.parameters() if p.requires_grad]
        optimizer_cls = torch.optim.AdamW if hp.weight_decay > 0 else torch.optim.Adam
        optimizer = optimizer_cls(params, lr=hp.lr, betas=tuple(hp.betas), weight_decay=hp.weight_decay)
        if hp.scheduler == "constant" and hp.warmup_steps == 0:
            return {"optimizer": optimizer}
        total = max(1, int(self.trainer.estimated_stepping_batches))
        warmup = min(hp.warmup_steps, total - 1)

        def factor(step: int) -> float:
            if step < warmup:
                return (step + 1) / (warmup + 1)
            if hp.scheduler == "constant":
                return 1.0
            progress = (step - warmup) / max(1, total - warmup)
            return 0.5 * (1.0 + float(np.cos(np.pi * min(1.0, progress))))

        scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, factor)
        return {"optimizer": optimizer, "lr_scheduler": {"scheduler": scheduler, "interval": "step"}}

    def build_program_memory(self, force: bool = False) -> None:
        """Fill the program memory from the DataModule's training split: always when a fit starts
        (the memory is this run's training programs), otherwise only if it is empty (a model
        evaluated without a checkpoint that carries one)."""
        if self.program_memory is None or (len(self.program_memory) and not force):
            return
        datamodule = getattr(self.trainer, "datamodule", None)
        if datamodule is None or not hasattr(datamodule, "samples"):
            raise RuntimeError("model.program_memory needs the training programs: give the run a shard "
                               "DataModule, or a checkpoint of a run that had a memory")
        self.program_memory.build(datamodule.samples("train"))
        if self.verifier is not None:
            self.verifier.forget()
        log.info("program memory: %d training programs", len(self.program_memory))

    def on_validation_start(self) -> None:
        self.build_program_memory()

    def on_test_start(self) -> None:
        self.build_program_memory()

    def on_predict_start(self) -> None:
        self.build_program_memory()

    def on_fit_start(self) -> None:
        self.build_program_memory(force=True)
        counts = parameter_counts(self)
        backbone_counts = parameter_counts(self.backbone)
        log.info("parameters: %s trainable of %s (backbone %s of %s)", f"{counts['trainable']:,}",
                 f"{counts['total']:,}", f"{backbone_counts['trainable']:,}", f"{backbone_counts['total']:,}")

    # ------------------------------------------------------------- evaluation
    def _init_metrics(self) -> None:
        hp = self.hparams
        # Validation runs every epoch: sequence metrics only; the test adds the solids.
        self.val_metrics = ProgramMetrics(prefix="val/", geometry=False)
        self.test_metrics = ProgramMetrics(prefix="test/", geometry=hp.eval_geometry, seed=hp.eval_seed,
                                           protocols=hp.protocols if hp.eval_geometry else ("deepcad",))
        # the share of verified programs the decoder proposed (the rest came from the memory)
        self.verified_from_decoder = MeanMetric()
        self._kernel_pool = None

    def kernel_pool(self):
        """The kernel worker pool that builds this stage's predictions: the test metrics' solids
        and the beam candidates ``choose_buildable`` ranks (one pool, its start-up paid once),
        started on first use and shut down by :meth:`close_kernel_pool` at the stage's end."""
        if self._kernel_pool is None:
            from cadrecon.cad.pool import WorkerPool

            self._kernel_pool = WorkerPool(workers=self.hparams.eval_workers, timeout_s=self.hparams.eval_timeout_s)
        return self._kernel_pool

    def close_kernel_pool(self) -> None:
        if self._kernel_pool is not None:
            self._kernel_pool.close()
            self._kernel_pool = None

    def decode(self, out: Mapping[str, Tensor], choose_buildable: bool = False) -> list[np.ndarray]:
        """Logits -> one unpadded (N, 17) program per sample (constrained or argmax); with
        ``choose_buildable`` the constrained beam's most probable valid solid, built in
        :meth:`kernel_pool`."""
        from cadrecon.cad.constrained import argmax_decode, constrained_candidates, most_buildable, truncate_at_eos

        commands = out["command_logits"].detach().float().cpu().numpy()
        args = out["args_logits"].detach().float().cpu().numpy()
        if not self.hparams.constrained_decoding:
            return [truncate_at_eos(argmax_decode(c, a)) for c, a in zip(commands, args)]
        candidates = [constrained_candidates(c, a, beam_size=self.hparams.beam_size) for c, a in zip(commands, args)]
        if choose_buildable:
            return most_buildable(candidates, self.kernel_pool())
        return [options[0] for options in candidates]

    def final_programs(self, batch: Mapping[str, Any], out: Mapping[str, Tensor], choose_buildable: bool | None = None):
        """The programs a test or a prediction reports -> (programs, verdicts or None): :meth:`decode`'s
        (``choose_buildable``: None as configured), or with a verifier its verdicts, for which the
        decoder proposes that one program (its most probable, or most buildable, beam program:
        the beam's others add candidates the silhouettes rarely keep, benchmarks/results/geometry.md)
        and the program memory its nearest ``verifier.retrieved``; the decoder's log-likelihood of
        each decides between candidates the silhouettes rate alike."""
        if choose_buildable is None:
            choose_buildable = self.hparams.choose_buildable
        decoded = self.decode(out, choose_buildable=choose_buildable)
        if self.verifier is None:
            return decoded, None
        from cadrecon.cad.deepcad_io import cut_at_eos

        candidates = [[program] for program in decoded]
        memory_index: list[list[int | None]] = [[None] for _ in decoded]
        rows: list[list[int]] = [[] for _ in decoded]
        if self.verifier.retrieved:
            nearest = self.program_memory.nearest(batch["images"], batch["view_mask"], k=self.verifier.retrieved)
            rows = nearest.tolist()
        if self.verifier.same_commands:
            matching = self.program_memory.nearest_with_commands(
                batch["images"], batch["view_mask"], [program[:, 0] for program in decoded],
                k=self.verifier.same_commands)
            rows = [row + [m for m in extra if m not in row] for row, extra in zip(rows, matching)]
        for options, index, row in zip(candidates, memory_index, rows):
            options.extend(cut_at_eos(self.program_memory.programs[m].long().cpu().numpy()) for m in row)
            index.extend(row)
        from cadrecon.cad.constrained import program_log_likelihood

        commands = out["command_logits"].detach().float().cpu().numpy()
        args = out["args_logits"].detach().float().cpu().numpy()
        likelihoods = [[program_log_likelihood(commands[row], args[row], vec) for vec in options]
                       for row, options in enumerate(candidates)]
        verdicts = self.verifier.select(candidates, memory_index, likelihoods, batch["images"], batch["view_mask"],
                                        batch["has_camera"], batch["intrinsics"], batch["extrinsics"],
                                        self.kernel_pool())
        for verdict, index in zip(verdicts, memory_index):
            if verdict.chosen >= 0:
                self.verified_from_decoder.update(float(index[verdict.chosen] is None))
        return [verdict.program for verdict in verdicts], verdicts

    def _evaluate(self, batch: Mapping[str, Any], metrics, stage: str) -> dict[str, Any]:
        out = self(batch)
        losses = self._losses(batch, out)
        batch_size = batch["images"].shape[0]
        self.log(f"{stage}/loss", losses["loss"], batch_size=batch_size, sync_dist=False, on_epoch=True,
                 on_step=False)
        if stage == "test":
            programs, _ = self.final_programs(batch, out)
        else:
            programs = self.decode(out)
        metrics.update(programs, batch["cad"], points=batch.get("points"), ids=batch["id"],
                       pool=self.kernel_pool() if metrics.geometry else None)
        return {"programs": programs, "view_weights": out["view_weights"].detach().cpu()}

    def validation_step(self, batch: Mapping[str, Any], batch_idx: int) -> None:
        self._evaluate(batch, self.val_metrics, "val")

    def on_validation_epoch_end(self) -> None:
        results = self.val_metrics.compute()
        self.log_dict(results, sync_dist=False)
        self.val_metrics.reset()
        if self.trainer.state.fn == "validate" and self.trainer.is_global_zero:
            self._write_metrics_json("validate", results)

    def test_step(self, batch: Mapping[str, Any], batch_idx: int) -> dict[str, Any]:
        # the decoded programs go to callbacks (e.g. a DeepCADResultWriter added on request)
        return {"id": batch["id"], **self._evaluate(batch, self.test_metrics, "test")}

    def on_test_epoch_end(self) -> None:
        results = self.test_metrics.compute()
        if self.verifier is not None and self.verified_from_decoder.update_count:
            results["test/verified_from_decoder"] = self.verified_from_decoder.compute()
        self.verified_from_decoder.reset()
        self.log_dict(results, sync_dist=False)
        self.test_metrics.reset()
        self.close_kernel_pool()
        if self.trainer.is_global_zero:
            self._write_metrics_json("test", results)

    def _write_metrics_json(self, stage: str, results: Mapping[str, Tensor]) -> None:
        path = Path(self.trainer.log_dir or self.trainer.default_root_dir) / f"{stage}_metrics.json"
        # strict JSON: a metric with nothing to average (NaN) is written as null
        write_json_atomic(path, {k.split("/", 1)[-1]: float(v) for k, v in results.items()}, sort_keys=True)
        log.info("wrote %s", path)

    def predict_step(self, batch: Mapping[str, Any], batch_idx: int) -> dict[str, Any]:
        out = self(batch)
        return {"id": batch["id"], "programs": self.final_programs(batch, out)[0],
                "view_weights": out["view_weights"].detach().cpu(),
                "view_index": batch["view_index"].cpu()}

    def on_predict_epoch_end(self) -> None:
        self.verified_from_decoder.reset()
        self.close_kernel_pool()
