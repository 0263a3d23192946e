"""Loss heads (registry ``loss``) and their weighted sum (paper §III-D).

L_total = L_CAD + lambda * L_cam with L_CAD = L_type + beta * L_param, beta = 2, lambda = 1.

Every head is a module whose ``forward`` takes named tensors and returns a dict of named
components with the head's own weighted sum under ``"total"``. :class:`LossSet` builds the heads a
config lists (``[{"name": "cad", "weight": 1.0, "init_args": {...}}, ...]``; leave a head out, or
give it weight 0, to switch it off) and feeds each head the inputs its ``forward`` names:

    command_logits  (B, L, 6)          args_logits  (B, L, 16, 256)   from the sequence decoder
    cad             (B, L, 17) int64   the target program padded with EOS rows (data batch)
    camera_pred     (B, S, 9)          the camera decoder's pose encoding
    camera_target   (B, S, 9)          ``camera.camera_pose_encoding`` of the GT cameras
    camera_valid    (B, S) bool        views that are real and have a GT camera
    depth_pred      (B, S, H, W)       the depth head's depth (geometric pretraining)
    depth_conf      (B, S, H, W) > 1   its confidence
    depths          (B, S, H, W)       GT camera-z depth, 0 on background (data batch)
    view_mask       (B, S) bool        real views (data batch)
"""

from __future__ import annotations

import inspect
import math
from collections.abc import Mapping, Sequence
from typing import Any, Literal

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from cadrecon.cad.constants import ARG_NAMES, ARGS_DIM, CMD_ARGS_MASK, EOS_IDX
from cadrecon.models.camera_condition import normalized_focal
from cadrecon.registry import Registry

LOSSES: Registry[nn.Module] = Registry("loss")
# Arguments whose codes are categories, not quantized magnitudes: no neighbourhood between codes.
CATEGORICAL_ARGS = ("f", "b", "u")


def program_positions(commands: Tensor) -> Tensor:
    """(B, L) target commands -> (B, L) bool: positions up to and including the first EOS.

    DeepCAD's extended padding mask (``model_utils._get_padding_mask(..., extended=True)``): the
    network is taught where the program stops, not what follows.
    """
    is_eos = (commands == EOS_IDX).long()
    return (is_eos.cumsum(1) - is_eos) == 0  # no EOS strictly before the position


@LOSSES.register("cad")
class CADLoss(nn.Module):
    """Cross-entropy on commands + ``args_weight`` x cross-entropy on the arguments the target
    command uses (``CMD_ARGS_MASK``; 256 classes, codes as stored).

    Commands: mean over the positions of :func:`program_positions`, pooled over the batch.
    Arguments, ``args_reduction``:

    * ``"per_command"`` (the paper's L_param): per position the mean over its used arguments, then
      the mean over positions that use any (SOL/EOS rows have none), pooled over the batch; an
      Ext row (11 args) then weighs as much as a Line row (2);
    * ``"pooled"`` (DeepCAD's ``loss.py``): the mean over all used arguments of the batch.

    ``args_sigma`` > 0 replaces the one-hot target of every ordinal argument (coordinates, angles,
    sizes, extents) by a Gaussian over the codes around it, with that standard deviation in codes,
    so a near miss costs less than a far one, as ACC_param's tolerance of 3 codes counts it; the
    categorical ones (the arc flag, the boolean, the extent type) keep their one-hot target.
    0 (the default) is the paper's cross-entropy.

    ``args_l1_weight`` > 0 adds, beside the cross-entropy, the distance of every used ordinal
    argument's expected code from its target, |sum_k p_k k - code| / 256 (a 1-D Wasserstein
    distance to the target's point mass would also count the spread; the expected value is what
    the gradient needs to pull a bimodal or flat prediction towards the target), reduced as the
    cross-entropy is. The cross-entropy alone pays the same for a miss by 2 codes as by 200.
    """

    def __init__(self, args_weight: float = 2.0, args_reduction: Literal["per_command", "pooled"] = "per_command",
                 args_sigma: float = 0.0, args_l1_weight: float = 0.0) -> None:
        super().__init__()
        if args_reduction not in ("per_command", "pooled"):
            raise ValueError(f"args_reduction must be 'per_command' or 'pooled', got {args_reduction!r}")
        if not args_sigma >= 0:
            raise ValueError(f"args_sigma must be >= 0, got {args_sigma!r}")
        self.args_weight = args_weight
        self.args_reduction = args_reduction
        self.args_sigma = float(args_sigma)
        if not args_l1_weight >= 0:
            raise ValueError(f"args_l1_weight must be >= 0, got {args_l1_weight!r}")
        self.args_l1_weight = float(args_l1_weight)
        self.register_buffer("cmd_args_mask", torch.as_tensor(CMD_ARGS_MASK, dtype=torch.bool), persistent=False)
        ordinal = torch.tensor([name not in CATEGORICAL_ARGS for name in ARG_NAMES])
        self.register_buffer("ordinal_args", ordinal, persistent=False)

    def _args_ce(self, args_logits: Tensor, args: Tensor, used: Tensor) -> Tensor:
        """(B, L, 16) cross-entropy of every used argument against its target (0 elsewhere)."""
        targets = args.clamp(min=0)  # unused targets are -1: any valid class, the mask drops them
        if self.args_sigma == 0:
            ce = F.cross_entropy(args_logits.flatten(0, 2).float(), targets.flatten(), reduction="none")
            return ce.view_as(used) * used
        log_p = F.log_softmax(args_logits[used].float(), dim=-1)  # (M, 256), used elements only
        target = targets[used]
        codes = torch.arange(ARGS_DIM, device=args.device)
        soft = torch.exp(-0.5 * ((codes[None] - target[:, None]) / self.args_sigma) ** 2)
        one_hot = F.one_hot(target, ARGS_DIM).to(soft.dtype)
        ordinal = self.ordinal_args.expand_as(used)[used]
        soft = torch.where(ordinal[:, None], soft / soft.sum(-1, keepdim=True), one_hot)
        ce = torch.zeros(used.shape, dtype=log_p.dtype, device=log_p.device)
        ce[used] = -(soft * log_p).sum(-1)
        return ce

    def _expected_code_l1(self, args_logits: Tensor, args: Tensor, used: Tensor) -> Tensor:
        """(B, L, 16) |E[code] - target| / 256 of every used ordinal argument (0 elsewhere)."""
        ordinal = used & self.ordinal_args
        p = torch.softmax(args_logits[ordinal].float(), dim=-1)  # (M, 256)
        expected = p @ torch.arange(ARGS_DIM, device=p.device, dtype=p.dtype)
        l1 = torch.zeros(used.shape, dtype=p.dtype, device=p.device)
        l1[ordinal] = (expected - args[ordinal].to(p.dtype)).abs() / ARGS_DIM
        return l1

    def _reduce(self, per_argument: Tensor, used: Tensor) -> Tensor:
        if self.args_reduction == "pooled":
            return per_argument.sum() / used.sum().clamp(min=1)
        n_used = used.sum(-1)  # (B, L)
        per_position = per_argument.sum(-1) / n_used.clamp(min=1)
        return per_position.sum() / (n_used > 0).sum().clamp(min=1)

    def forward(self, command_logits: Tensor, args_logits: Tensor, cad: Tensor) -> dict[str, Tensor]:
        commands, args = cad[..., 0].long(), cad[..., 1:].long()  # (B, L), (B, L, 16)
        positions = program_positions(commands)
        command_loss = F.cross_entropy(command_logits[positions].float(), commands[positions])
        used = self.cmd_args_mask[commands] & positions[..., None]  # (B, L, 16)
        args_loss = self._reduce(self._args_ce(args_logits, args, used), used)
        out = {"command": command_loss, "args": args_loss}
        total = command_loss + self.args_weight * args_loss
        if self.args_l1_weight > 0:
            out["args_l1"] = self._reduce(self._expected_code_l1(args_logits, args, used), used)
            total = total + self.args_l1_weight * out["args_l1"]
        return {**out, "total": total}


@LOSSES.register("camera")
class CameraLoss(nn.Module):
    """L_cam = L_t + L_q + L_f (each with its weight), means over the valid views of the batch.

    L_t = sum |t_hat - t|; L_q = min(sum |q_hat - q|, sum |q_hat + q|) (q and -q are one
    rotation); L_f = |fx_hat/W - fx/W| + |fy_hat/H - fy/H| from the FoVs. Predicted FoVs are
    clamped to [min_fov, pi - min_fov] first, so a FoV at the ReLU's 0 gives a large but finite
    focal length.
    """

    def __init__(self, translation_weight: float = 1.0, rotation_weight: float = 1.0, focal_weight: float = 1.0,
                 min_fov: float = 0.01) -> None:
        super().__init__()
        self.weights = {"translation": translation_weight, "rotation": rotation_weight, "focal": focal_weight}
        self.min_fov = min_fov

    def forward(self, camera_pred: Tensor, camera_target: Tensor, camera_valid: Tensor) -> dict[str, Tensor]:
        pred, target = camera_pred[camera_valid].float(), camera_target[camera_valid].float()  # (N, 9)
        count = max(len(pred), 1)  # no valid view: every term is 0
        q_pred, q_target = pred[:, 3:7], target[:, 3:7]
        fov = pred[:, 7:9].clamp(self.min_fov, math.pi - self.min_fov)
        parts = {
            "translation": (pred[:, :3] - target[:, :3]).abs().sum(-1),
            "rotation": torch.minimum((q_pred - q_target).abs().sum(-1), (q_pred + q_target).abs().sum(-1)),
            "focal": (normalized_focal(fov) - normalized_focal(target[:, 7:9])).abs().sum(-1),
        }
        out = {name: value.sum() / count for name, value in parts.items()}
        out["total"] = sum(self.weights[name] * out[name] for name in parts)
        return out


def _gradient_term(diff: Tensor, valid: Tensor, log_conf: Tensor, conf: Tensor, gamma: float, alpha: float
                   ) -> Tensor:
    """Confidence-weighted L1 of the horizontal and vertical differences of ``diff`` (N, H, W)
    between neighbouring valid pixels, summed and divided by the valid pixels (VGGT's
    ``gradient_loss`` with ``conf``)."""
    total = diff.new_zeros(())
    for axis in (1, 2):
        n = diff.shape[axis]
        first, second = diff.narrow(axis, 0, n - 1), diff.narrow(axis, 1, n - 1)
        both = valid.narrow(axis, 0, n - 1) & valid.narrow(axis, 1, n - 1)
        weight, log_weight = conf.narrow(axis, 1, n - 1), log_conf.narrow(axis, 1, n - 1)
        term = gamma * (second - first).abs().clamp(max=100) * weight - alpha * log_weight
        total = total + term[both].sum()
    return total / valid.sum().clamp(min=1)


@LOSSES.register("depth")
class DepthLoss(nn.Module):
    """VGGT's depth objective (``training/loss.py``: ``compute_depth_loss`` with ``gradient_loss_fn
    = "grad+conf"``) over the foreground pixels of the real views:

    conf = gamma |d_hat - d| c - alpha log c  (mean over pixels; c > 1 is the predicted confidence)
    grad = the same confidence weighting on the differences between neighbouring pixels of
           (d_hat - d), at ``scales`` scales (every 2^k-th pixel), averaged
    reg  = mean |d_hat - d|  (logged; VGGT adds it to the objective too)
    total = conf + reg + gradient_weight * grad

    Depths come scale-normalised per scene (``pretrain.normalized_scene``), as in VGGT.
    """

    def __init__(self, gamma: float = 1.0, alpha: float = 0.2, gradient_weight: float = 1.0, scales: int = 3) -> None:
        super().__init__()
        self.gamma, self.alpha, self.gradient_weight, self.scales = gamma, alpha, gradient_weight, scales

    def forward(self, depth_pred: Tensor, depth_conf: Tensor, depths: Tensor, view_mask: Tensor) -> dict[str, Tensor]:
        valid = (depths > 0) & view_mask[..., None, None]  # (B, S, H, W)
        pred, conf, target = depth_pred.float(), depth_conf.float(), depths.float()
        log_conf = conf.log()
        error = (pred - target).abs()
        count = valid.sum().clamp(min=1)
        out = {
            "reg": error[valid].sum() / count,
            "conf": (self.gamma * error * conf - self.alpha * log_conf)[valid].sum() / count,
        }
        diff = (pred - target).flatten(0, 1)  # (B*S, H, W)
        flat = [valid.flatten(0, 1), log_conf.flatten(0, 1), conf.flatten(0, 1)]
        grad = diff.new_zeros(())
        for scale in range(self.scales):
            step = 2 ** scale
            grad = grad + _gradient_term(diff[:, ::step, ::step], *(x[:, ::step, ::step] for x in flat),
                                         gamma=self.gamma, alpha=self.alpha)
        out["grad"] = grad / self.scales
        out["total"] = out["conf"] + out["reg"] + self.gradient_weight * out["grad"]
        return out


class LossSet(nn.Module):
    """The weighted sum of the configured loss heads.

    ``terms``: entries ``{"name": <registered loss>, "weight": float (default 1), "init_args": dict}``.
    ``forward(**inputs)`` returns ``{"loss": sum of weight x head total, "<name>/<component>": ...}``;
    an input a head needs but was not given raises a KeyError naming both.
    """

    def __init__(self, terms: Sequence[Mapping[str, Any]] = ({"name": "cad"}, {"name": "camera"})) -> None:
        super().__init__()
        self.heads = nn.ModuleDict()
        self.weights: dict[str, float] = {}
        self.inputs: dict[str, tuple[str, ...]] = {}
        listed = set()
        for term in terms:
            unknown = set(term) - {"name", "weight", "init_args"}
            if "name" not in term or unknown:
                raise ValueError(f"a loss term needs 'name' and may have 'weight', 'init_args'; got {dict(term)}")
            name, weight = term["name"], float(term.get("weight", 1.0))
            if name in listed:
                raise ValueError(f"loss {name!r} is listed twice")
            listed.add(name)
            if weight == 0.0:
                continue
            head = LOSSES.build(name, **dict(term.get("init_args", {})))
            self.heads[name] = head
            self.weights[name] = weight
            self.inputs[name] = tuple(inspect.signature(head.forward).parameters)

    def forward(self, **inputs: Tensor) -> dict[str, Tensor]:
        if not self.heads:
            raise ValueError("no loss head is switched on")
        out: dict[str, Tensor] = {}
        total = 0.0
        for name, head in self.heads.items():
            missing = [key for key in self.inputs[name] if key not in inputs]
            if missing:
                raise KeyError(f"loss {name!r} needs {missing}; given {sorted(inputs)}")
            parts = head(**{key: inputs[key] for key in self.inputs[name]})
            out.update({f"{name}/{key}": value for key, value in parts.items()})
            total = total + self.weights[name] * parts["total"]
        out["loss"] = total
        return out
