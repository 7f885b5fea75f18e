"""The ``keto`` command line.

Every user error (unknown task, policy or tool set, a malformed mesh, a negative count, an
unwritable output path) ends with one line ``keto: error: ...`` on stderr and exit status 2;
nothing already written is touched.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from keto import __version__
from keto.errors import KetoError


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, not argparse's usage block
        prog = self.prog.removeprefix("keto").strip()
        raise KetoError(f"{prog}: {message}" if prog else message)


def _positive(name: str):
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise KetoError(f"{name} must be a whole number, got {text!r}") from None
        if value < 1:
            raise KetoError(f"{name} must be at least 1, got {value}")
        return value

    return parse


def _non_negative(name: str):
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise KetoError(f"{name} must be a whole number, got {text!r}") from None
        if value < 0:
            raise KetoError(f"{name} must be non-negative, got {value}")
        return value

    return parse


def _output_file(path: str) -> Path:
    out = Path(path)
    if out.exists() and out.is_dir():
        raise KetoError(f"output {out} is a folder, expected a file path")
    parent = out.parent if str(out.parent) else Path(".")
    if not parent.exists():
        raise KetoError(f"output folder {parent} does not exist")
    if not parent.is_dir():
        raise KetoError(f"output folder {parent} is not a folder")
    import os

    if not os.access(parent, os.W_OK):
        raise KetoError(f"output folder {parent} is not writable")
    return out


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="keto", description="Keypoint representations for tool manipulation, in PyBullet.")
    parser.add_argument("--version", action="version", version=f"keto {__version__}")
    sub = parser.add_subparsers(dest="command", parser_class=_Parser)

    ev = sub.add_parser("evaluate", help="run episodes of a task with a policy and report the success rate")
    ev.add_argument("--task", default="hammer", help="hammer, push, reach or pull")
    ev.add_argument("--policy", default="oracle", help="noop, random or oracle")
    ev.add_argument("--tools", default="test/hammer", help="built-in set (test/hammer, ...) or a folder of tools")
    ev.add_argument("--episodes", type=_positive("--episodes"), default=100)
    ev.add_argument("--seed", type=_non_negative("--seed"), default=0)
    ev.add_argument("--workers", type=_positive("--workers"), default=1)
    ev.add_argument("--layout", default="fixed", help="fixed (the paper's protocol) or random")
    ev.add_argument("--json", type=_output_file, default=None, help="write the result and every record here")
    ev.add_argument("--quiet", action="store_true", help="no progress bar")

    tools = sub.add_parser("tools", help="export or list tools")
    tsub = tools.add_subparsers(dest="tools_command", parser_class=_Parser)
    ex = tsub.add_parser("export", help="write tools as URDF + OBJ folders with a JSON manifest")
    ex.add_argument("spec", help="built-in set or folder")
    ex.add_argument("--out", required=True, type=Path)
    ex.add_argument("--count", type=_positive("--count"), default=None)
    show = tsub.add_parser("show", help="print a table of the tools in a spec")
    show.add_argument("spec")

    bench = sub.add_parser("bench", help="time episodes and print where the time goes")
    bench.add_argument("--task", default="hammer")
    bench.add_argument("--policy", default="oracle")
    bench.add_argument("--tools", default="test/hammer")
    bench.add_argument("--episodes", type=_positive("--episodes"), default=20)
    bench.add_argument("--json", type=_output_file, default=None)
    return parser


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from keto.evaluation import EvalConfig, one_line, run, write_json

    config = EvalConfig(task=args.task, policy=args.policy, tools=args.tools, episodes=args.episodes,
                        seed=args.seed, workers=args.workers, layout=args.layout)
    result = run(config, progress=not args.quiet)
    if args.json is not None:
        write_json(result, args.json)
    print(one_line(result))
    return 0


def _cmd_tools(args: argparse.Namespace) -> int:
    from keto.tools import describe_tools, export_set, resolve_tools

    if args.tools_command is None:
        raise KetoError("keto tools: choose a command: export or show")
    tools = resolve_tools(args.spec)
    if args.tools_command == "show":
        print(describe_tools(tools))
        return 0
    if args.count is not None:
        if args.count > len(tools):
            raise KetoError(f"--count {args.count} is more than the {len(tools)} tools in {args.spec}")
        tools = tools[: args.count]
    if args.out.exists() and not args.out.is_dir():
        raise KetoError(f"--out {args.out} exists and is not a folder")
    args.out.mkdir(parents=True, exist_ok=True)
    written = export_set(tools, args.out)
    print(f"wrote {len(written)} tools to {args.out}")
    return 0


def _cmd_bench(args: argparse.Namespace) -> int:
    from keto.benchmarks import episode_benchmark, write_json

    result = episode_benchmark(args.task, args.policy, args.tools, args.episodes)
    for line in result["lines"]:
        print(line)
    if args.json is not None:
        write_json(result, args.json)
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
        if args.command is None:
            parser.print_help()
            return 2
        return {"evaluate": _cmd_evaluate, "tools": _cmd_tools, "bench": _cmd_bench}[args.command](args)
    except KetoError as err:
        print(f"keto: error: {err}", file=sys.stderr)
        return 2
    except (ValueError, FileNotFoundError) as err:
        print(f"keto: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("keto: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
