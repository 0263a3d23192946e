"""The one ``cadrecon`` entry point.

``fit | validate | test | predict`` go to LightningCLI; every other command is a plain function
whose signature and docstring jsonargparse turns into a parser. Only the module of the command
group that was asked for is imported, so ``cadrecon cad ...`` never pays for torch/Lightning.
"""

from __future__ import annotations

import importlib
import sys
from typing import Callable, Dict, List, Optional

LIGHTNING_COMMANDS = ("fit", "validate", "test", "predict")

# group -> (module, {command: function name}); a group with a single entry under "" is a leaf.
TOOL_COMMANDS: Dict[str, tuple[str, Dict[str, str]]] = {
    "cad": ("cadrecon.cad.commands", {
        "vectorize": "vectorize", "build": "build", "synth": "synth", "stats": "stats"}),
}


def _usage() -> str:
    lines = ["usage: cadrecon COMMAND [ARGS]", "", "commands:"]
    lines += [f"  {c:<12} (LightningCLI; -c CONFIG, --help)" for c in LIGHTNING_COMMANDS]
    for group, (_, cmds) in TOOL_COMMANDS.items():
        sub = " | ".join(c for c in cmds if c) or ""
        lines.append(f"  {group:<12} {sub}")
    return "\n".join(lines)


def _load(group: str) -> Dict[str, Callable] | Callable:
    module_name, cmds = TOOL_COMMANDS[group]
    module = importlib.import_module(module_name)
    if list(cmds) == [""]:
        return getattr(module, cmds[""])
    return {name: getattr(module, fn) for name, fn in cmds.items()}


def main(argv: Optional[List[str]] = None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return
    command = argv[0]
    if command in LIGHTNING_COMMANDS:
        from cadrecon.train import run_lightning_cli

        run_lightning_cli(argv)
        return
    if command not in TOOL_COMMANDS:
        print(f"cadrecon: unknown command {command!r}\n\n{_usage()}", file=sys.stderr)
        raise SystemExit(2)

    from jsonargparse import CLI

    target = _load(command)
    CLI(target, args=argv[1:], prog=f"cadrecon {command}", as_positional=True)


if __name__ == "__main__":
    main()
