"""The one ``cadrecon`` entry point.

``fit | validate | test | predict`` go to LightningCLI (YAML configs, dotted overrides).
Every other command group lives in its pipeline stage as a ``commands`` module exposing
``register(subparsers)``, which adds argparse sub-commands whose ``run`` default is a plain
Python function taking the parsed options as keyword arguments (so scripts can call it too).
Only the module of the group that was asked for is imported: ``cadrecon cad ...`` never pays
for torch or Lightning, ``cadrecon --help`` pays for nothing.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from cadrecon.logs import log_to_stderr

LIGHTNING_COMMANDS = ("fit", "validate", "test", "predict")

# group -> (module exposing register(subparsers), one-line summary)
TOOL_GROUPS: dict[str, tuple[str, str]] = {
    "cad": ("cadrecon.cad.commands", "CAD programs: vectorize DeepCAD json, build solids, synthesize, statistics"),
    "render": ("cadrecon.render.commands", "pictures of CAD programs: previews"),
    "data": ("cadrecon.data.commands", "benchmark shards: build, merge manifests"),
    "eval": ("cadrecon.eval.commands", "DeepCAD-protocol evaluation of result folders"),
}


# single commands with their own parser: name -> (module exposing main(argv), summary)
LEAF_COMMANDS: dict[str, tuple[str, str]] = {
    "quickstart": ("cadrecon.quickstart", "the main job on the embedded synthetic benchmark, end to end"),
    "pretrain": ("cadrecon.pretrain", "geometric pretraining of the backbone (depth, cameras) -> a VGGT-layout prior"),
    "sweep": ("cadrecon.sweep", "run every variant of one ablation table (ablations/*.yaml), or print/queue them"),
    "report": ("cadrecon.eval.report_command",
               "the paper's tables, plots and a gallery from sweep folders (md + html)"),
    "reconstruct": ("cadrecon.reconstruct.pipeline", "your own object from images or a video -> program, STEP, STL"),
}


def _usage() -> str:
    lines = ["usage: cadrecon COMMAND [ARGS] (cadrecon COMMAND --help for details)", "", "commands:"]
    lines += [f"  {c:<12} train/evaluate through LightningCLI: -c CONFIG [--section.key=value ...]"
              for c in LIGHTNING_COMMANDS]
    lines += [f"  {group:<12} {summary}" for group, (_, summary) in {**TOOL_GROUPS, **LEAF_COMMANDS}.items()]
    return "\n".join(lines)


def build_group_parser(group: str) -> argparse.ArgumentParser:
    """The argparse parser of one tool group (imports that group's module only)."""
    module_name, summary = TOOL_GROUPS[group]
    parser = argparse.ArgumentParser(prog=f"cadrecon {group}", description=summary)
    module = importlib.import_module(module_name)
    module.register(parser.add_subparsers(dest="command", metavar="COMMAND", required=True))
    return parser


def run_group(group: str, argv: list[str]) -> object:
    options = vars(build_group_parser(group).parse_args(argv))
    options.pop("command", None)
    run = options.pop("run")
    return run(**options)


def main(argv: list[str] | None = None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return
    command, rest = argv[0], argv[1:]
    log_to_stderr()
    if command in LIGHTNING_COMMANDS:
        from cadrecon.data.reading import ShardError
        from cadrecon.train import run_lightning_cli

        try:
            run_lightning_cli(argv)
        except ShardError as error:  # unreadable shards or data.root: a usage error naming them
            # raised in a loader worker, the message carries that worker's traceback: its last line is the error
            message = str(error).strip().splitlines()[-1].split("ShardError: ", 1)[-1]
            print(f"cadrecon {command}: error: {message}", file=sys.stderr)
            raise SystemExit(2) from error
        return
    if command in LEAF_COMMANDS:
        importlib.import_module(LEAF_COMMANDS[command][0]).main(rest)
        return
    if command not in TOOL_GROUPS:
        print(f"cadrecon: unknown command {command!r}\n\n{_usage()}", file=sys.stderr)
        raise SystemExit(2)
    try:
        run_group(command, rest)
    except (ValueError, FileNotFoundError) as error:
        # what the tool commands raise for a bad option or input, naming it: a usage error,
        # not a traceback (the Python API, run_group, still raises)
        print(f"cadrecon {command}: error: {error}", file=sys.stderr)
        raise SystemExit(2) from error


if __name__ == "__main__":
    main()
