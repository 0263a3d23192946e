"""A variant's config: resolved exactly as ``cadrecon fit -c ...`` would (the LightningCLI parser),
placed under its variant folder, and keyed by content (:func:`fingerprint`, the key by which a
sweep reuses a finished checkpoint or metrics), with the parameter counts of its model.
"""

from __future__ import annotations

import copy
import functools
import hashlib
import json
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import yaml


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
    from cadrecon.models.loading import build_model

    with torch.device("meta"):
        model = build_model(config["model"])
    counts = count(model)
    return {"params_trainable": counts["trainable"], "params_total": counts["total"]}
