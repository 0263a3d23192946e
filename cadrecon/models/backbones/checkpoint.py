"""Loading backbone weights: official VGGT checkpoints (whole model or aggregator), local files, hub ids.

A checkpoint's tensors are matched to the module by key prefix: the prefix under which most of the
module's keys appear is taken (``"aggregator."`` in a whole VGGT model, ``""`` in an aggregator-only
state dict, e.g. ``"model.backbone."`` in a Lightning checkpoint), everything outside it is
reported as ignored (VGGT's camera/depth/point/track heads). Weight licenses: ``facebook/VGGT-1B``
is non-commercial; only the gated ``facebook/VGGT-1B-Commercial`` allows commercial use.
"""

from __future__ import annotations

import os
import re
from collections import Counter
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn

# The raw checkpoint file of VGGT's hub repositories (its keys are VGGT().state_dict()'s).
HUB_FILENAME = "model.pt"
_HUB_ID = re.compile(r"^[A-Za-z0-9][\w.-]*/[\w.-]+$")
_CHECKPOINT_SUFFIXES = (".pt", ".pth", ".ckpt", ".bin", ".safetensors")
# Wrappers whose value is the state dict: Lightning ("state_dict") and training loops ("model").
_STATE_DICT_WRAPPERS = ("state_dict", "model")
_LISTED = 8  # keys named per category in error messages

Source = str | os.PathLike | Mapping[str, torch.Tensor]


class CheckpointError(RuntimeError):
    """A checkpoint that cannot be read or used."""


class CheckpointMismatchError(CheckpointError):
    """The checkpoint's keys or shapes do not fit the module."""


class CheckpointDownloadError(CheckpointError):
    """A hub checkpoint that could not be fetched (no network, unknown or gated repository)."""


@dataclass(frozen=True)
class LoadReport:
    """What ``load_backbone_weights`` did.

    Attributes:
        source: the file read (a hub id resolves to its cached file), or "<state dict>".
        prefix: the key prefix of the module's tensors in the checkpoint.
        loaded: module keys set from the checkpoint.
        ignored: checkpoint keys outside ``prefix`` (other parts of a whole model).
        missing: module keys the checkpoint lacks (left as they were; only with strict=False).
        unexpected: keys under ``prefix`` the module lacks (only with strict=False).
    """

    source: str
    prefix: str
    loaded: tuple[str, ...]
    ignored: tuple[str, ...]
    missing: tuple[str, ...]
    unexpected: tuple[str, ...]

    def ignored_parts(self) -> dict[str, int]:
        """Ignored key counts per top-level component, e.g. {"camera_head": 69, ...}."""
        return dict(Counter(key.split(".", 1)[0] for key in self.ignored))

    def __str__(self) -> str:
        parts = ", ".join(f"{name} ({count})" for name, count in self.ignored_parts().items()) or "none"
        text = f"loaded {len(self.loaded)} tensors from {self.source} (prefix {self.prefix!r}); ignored: {parts}"
        if self.missing:
            text += f"; missing {len(self.missing)}: {_listing(self.missing)}"
        if self.unexpected:
            text += f"; unexpected {len(self.unexpected)}: {_listing(self.unexpected)}"
        return text


def _listing(keys: Iterable[str]) -> str:
    keys = list(keys)
    shown = ", ".join(keys[:_LISTED])
    return shown + (f", ... ({len(keys) - _LISTED} more)" if len(keys) > _LISTED else "")


# Priors shipped inside the package (cadrecon/priors/NAME.pt, each with NAME.json recording how
# it was made), named "cadrecon:NAME" so a config works from any working directory.
SHIPPED_SCHEME = "cadrecon:"
SHIPPED_DIR = Path(__file__).resolve().parents[2] / "priors"


def shipped_prior(source: str) -> Path:
    """The file of the shipped prior ``cadrecon:NAME``."""
    name = source[len(SHIPPED_SCHEME):]
    path = SHIPPED_DIR / f"{name}.pt"
    if not name or "/" in name or not path.is_file():
        known = ", ".join(SHIPPED_SCHEME + p.stem for p in sorted(SHIPPED_DIR.glob("*.pt"))) or "none"
        raise FileNotFoundError(f"no shipped prior {source!r}; known: {known}")
    return path


def is_hub_id(source: str) -> bool:
    """``owner/name`` that is not an existing path and has no checkpoint file suffix."""
    return bool(_HUB_ID.match(source)) and not source.endswith(_CHECKPOINT_SUFFIXES) and not Path(source).exists()


def download_hub_checkpoint(repo_id: str, timeout: float = 10.0, cache_dir: str | os.PathLike | None = None) -> Path:
    """The local path of ``<repo_id>/model.pt`` from the Hugging Face hub (cached copy first)."""
    hint = f"download https://huggingface.co/{repo_id}/resolve/main/{HUB_FILENAME} elsewhere and pass the local file"
    try:
        import huggingface_hub
    except ImportError as error:
        raise CheckpointDownloadError(
            f"hub id {repo_id!r} needs huggingface_hub (pip install huggingface_hub); or {hint}"
        ) from error
    cached = huggingface_hub.try_to_load_from_cache(repo_id, HUB_FILENAME, cache_dir=cache_dir)
    if isinstance(cached, str):
        return Path(cached)
    url = huggingface_hub.hf_hub_url(repo_id, HUB_FILENAME)
    try:
        # One metadata request with a short timeout first: hf_hub_download retries network errors
        # with back-off for about 25 s before giving up.
        huggingface_hub.get_hf_file_metadata(url, timeout=timeout)
        return Path(huggingface_hub.hf_hub_download(repo_id, HUB_FILENAME, cache_dir=cache_dir, etag_timeout=timeout))
    except Exception as error:  # the hub client raises different types across versions and transports
        raise CheckpointDownloadError(
            f"cannot fetch the checkpoint of hub id {repo_id!r} ({url}): {type(error).__name__}: {error}. "
            f"No network, an unknown id, or a gated repository (facebook/VGGT-1B-Commercial needs its license "
            f"accepted on the hub and `hf auth login`). Or {hint}."
        ) from error


def read_state_dict(path: str | os.PathLike) -> dict[str, torch.Tensor]:
    """The tensors of a checkpoint file (torch.load with weights_only=True, or safetensors) or hub snapshot folder."""
    path = Path(path)
    if path.is_dir():  # a downloaded hub snapshot folder
        found = [path / name for name in (HUB_FILENAME, "model.safetensors") if (path / name).is_file()]
        if not found:
            raise FileNotFoundError(f"checkpoint folder {path} has neither {HUB_FILENAME} nor model.safetensors")
        path = found[0]
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint file not found: {path}")
    try:
        if path.suffix == ".safetensors":
            from safetensors.torch import load_file

            content = load_file(str(path))
        else:
            # mmap: a whole-model file's heads are never paged in when only the backbone is taken.
            content = torch.load(path, map_location="cpu", weights_only=True, mmap=True)
    except Exception as error:  # unpickling, zip and safetensors errors have no common base
        raise CheckpointError(f"cannot read checkpoint {path}: {type(error).__name__}: {error}") from error
    return _tensors(content, str(path))


def _tensors(content: object, source: str) -> dict[str, torch.Tensor]:
    if isinstance(content, Mapping):
        for wrapper in _STATE_DICT_WRAPPERS:
            if isinstance(content.get(wrapper), Mapping):
                content = content[wrapper]
                break
    if not isinstance(content, Mapping) or not content:
        raise CheckpointError(f"checkpoint {source} holds no state dict (got {type(content).__name__})")
    others = [str(key) for key, value in content.items() if not isinstance(value, torch.Tensor)]
    if others:
        raise CheckpointError(f"checkpoint {source} has entries that are not tensors: {_listing(others)}")
    return dict(content)


def find_prefix(checkpoint_keys: Iterable[str], module_keys: Iterable[str]) -> str:
    """The prefix p for which the most checkpoint keys read p + <module key>."""
    wanted = set(module_keys)
    counts: Counter[str] = Counter()
    for key in checkpoint_keys:
        parts = key.split(".")
        for cut in range(len(parts)):
            if ".".join(parts[cut:]) in wanted:
                counts[".".join(parts[:cut]) + "." if cut else ""] += 1
    if not counts:
        raise CheckpointMismatchError("no checkpoint key matches any key of the module, under any prefix")
    best = max(counts.values())
    candidates = sorted(prefix for prefix, count in counts.items() if count == best)
    if len(candidates) > 1:
        raise CheckpointMismatchError(f"the module's keys appear under several prefixes {candidates}; pass prefix=")
    return candidates[0]


def load_backbone_weights(
    module: nn.Module,
    source: Source,
    strict: bool = True,
    prefix: str | None = None,
    timeout: float = 10.0,
    cache_dir: str | os.PathLike | None = None,
) -> LoadReport:
    """Load ``source`` into ``module`` and report what was taken and what was left out.

    Args:
        module: the backbone (any module; keys are matched to its ``state_dict``). A module built
            on the meta device receives the checkpoint's tensors themselves (``assign``), so the
            1B backbone is never initialised just to be overwritten; every key must then be present.
        source: a checkpoint file (``.pt``/``.pth``/``.ckpt``/``.bin`` via ``torch.load(weights_only=True)``,
            or ``.safetensors``): a whole VGGT model, an aggregator-only state dict, or a Lightning
            checkpoint; a shipped prior ``cadrecon:NAME`` (``cadrecon pretrain``'s output, in
            ``cadrecon/priors/``); or a hub id such as ``"facebook/VGGT-1B"`` (its ``model.pt``, fetched only
            because the id was given); or an already loaded state dict.
        strict: every module key must be loaded and no key under the prefix may be left over.
        prefix: the key prefix of the module's tensors; found automatically when None.
        timeout: seconds to wait for the hub before giving up.
        cache_dir: hub cache folder (the huggingface_hub default when None).

    Raises:
        FileNotFoundError: a path that does not exist.
        CheckpointDownloadError: a hub id that cannot be fetched.
        CheckpointMismatchError: missing/unexpected keys (strict) or shape mismatches, named.
        CheckpointError: a file that cannot be read or holds no state dict.
    """
    if isinstance(source, Mapping):
        name, state = "<state dict>", _tensors(source, "<state dict>")
    else:
        text = os.fspath(source)
        if text.startswith(SHIPPED_SCHEME):
            path = shipped_prior(text)
        else:
            path = download_hub_checkpoint(text, timeout, cache_dir) if is_hub_id(text) else Path(text)
        name, state = str(path), read_state_dict(path)

    expected = module.state_dict()
    prefix = find_prefix(state, expected) if prefix is None else prefix
    ours = {key[len(prefix) :]: value for key, value in state.items() if key.startswith(prefix)}
    ignored = tuple(key for key in state if not key.startswith(prefix))
    missing = tuple(key for key in expected if key not in ours)
    unexpected = tuple(key for key in ours if key not in expected)
    mismatched = [
        f"{key} {tuple(ours[key].shape)} (module {tuple(expected[key].shape)})"
        for key in expected
        if key in ours and ours[key].shape != expected[key].shape
    ]
    on_meta = any(tensor.is_meta for tensor in expected.values())
    problems = []
    if mismatched:
        problems.append(f"{len(mismatched)} shape mismatches: {_listing(mismatched)}")
    if missing and (strict or on_meta):
        problems.append(f"{len(missing)} missing keys: {_listing(missing)}")
    if unexpected and strict:
        problems.append(f"{len(unexpected)} unexpected keys: {_listing(unexpected)}")
    if problems:
        raise CheckpointMismatchError(
            f"checkpoint {name} (prefix {prefix!r}) does not fit {type(module).__name__}: " + "; ".join(problems)
        )
    module.load_state_dict({key: ours[key] for key in expected if key in ours}, strict=False, assign=on_meta)
    loaded = tuple(key for key in expected if key in ours)
    return LoadReport(name, prefix, loaded, ignored, missing, unexpected)
