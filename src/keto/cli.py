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


def _whole(name: str, minimum: int):
    """An argparse type: a whole number >= ``minimum``, or a one-line KetoError naming the option."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise KetoError(f"{name} must be a whole number, got {text!r}") from None
        if value < minimum:
            bound = "at least 1" if minimum == 1 else "non-negative" if minimum == 0 else f"at least {minimum}"
            raise KetoError(f"{name} must be {bound}, got {value}")
        return value

    return parse


def _positive(name: str):
    return _whole(name, 1)


def _non_negative(name: str):
    return _whole(name, 0)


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


def _policies() -> str:
    """The policies --policy takes, from the method registry (plug-ins included)."""
    from keto.methods import method_names

    return ", ".join(method_names())


def _learned() -> str:
    from keto.methods import methods

    return ", ".join(m.name for m in methods() if m.trains)


def _policy_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", default=None,
                        help=f"what a learned policy ({_learned()}) loads: its model folder (default: the task's "
                             "shipped model, where one ships); template: a library (.npz) or dataset folders")
    parser.add_argument("--explore", type=float, default=0.0,
                        help="learned policies: probability of trying a lower-ranked candidate")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="keto", description="Keypoint representations for tool manipulation, in PyBullet.")
    parser.add_argument("--version", action="version", version=f"keto {__version__}")
    sub = parser.add_subparsers(dest="command", parser_class=_Parser)

    ev = sub.add_parser("evaluate", help="run episodes of a task with a policy and report the success rate")
    ev.add_argument("--task", default="hammer", help="hammer, push, reach or pull")
    ev.add_argument("--policy", default="oracle", help=_policies())
    ev.add_argument("--tools", default="test/hammer", help="built-in set (test/hammer, ...) or a folder of tools")
    ev.add_argument("--episodes", type=_positive("--episodes"), default=100)
    ev.add_argument("--seed", type=_non_negative("--seed"), default=0)
    ev.add_argument("--workers", type=_positive("--workers"), default=1)
    ev.add_argument("--layout", default="fixed", help="fixed (the paper's protocol) or random")
    ev.add_argument("--json", type=_output_file, default=None, help="write the result and every record here")
    _policy_options(ev)
    ev.add_argument("--quiet", action="store_true", help="no progress bar")

    tools = sub.add_parser("tools", help="export or list tools")
    tsub = tools.add_subparsers(dest="tools_command", parser_class=_Parser)
    ex = tsub.add_parser("export", help="write tools as URDF + OBJ folders with a JSON manifest")
    ex.add_argument("spec", help="built-in set or folder")
    ex.add_argument("--out", required=True, type=Path)
    ex.add_argument("--count", type=_positive("--count"), default=None)
    show = tsub.add_parser("show", help="print a table of the tools in a spec")
    show.add_argument("spec")

    ren = sub.add_parser("render", help="draw an episode's keypoints on the top-down view (and record a clip), "
                                         "replay an episode of a results JSON, or draw a keypoint grid")
    ren.add_argument("--task", default=None, help="hammer, push, reach or pull (default hammer)")
    ren.add_argument("--policy", default=None, help=f"{_policies()} (default heuristic; with --grid keto)")
    ren.add_argument("--tools", default=None, help="built-in set or folder of tools (default test/hammer)")
    ren.add_argument("--seed", type=_non_negative("--seed"), default=None,
                     help="env seed (default 0); with --grid the first row's, row i uses SEED+i")
    ren.add_argument("--tool-index", type=_non_negative("--tool-index"), default=None,
                     help="which tool of the spec (default: drawn from the seed)")
    ren.add_argument("--layout", default=None, help="fixed (default) or random")
    ren.add_argument("--checkpoint", default=None,
                     help=f"what a learned policy ({_learned()}) loads; with --grid one per task "
                          "as TASK=FOLDER,TASK=FOLDER (default: the shipped models)")
    ren.add_argument("--explore", type=float, default=None,
                     help="learned policies: probability of a lower-ranked candidate")
    ren.add_argument("--from", dest="from_json", type=Path, default=None, metavar="RESULTS.json",
                     help="replay an episode of a results JSON of keto evaluate --json (its task, policy, "
                          "checkpoint, tools, layout and seed) and check its outcome against the record")
    ren.add_argument("--episode", type=_non_negative("--episode"), default=None,
                     help="with --from: the episode's index in the run")
    ren.add_argument("--grid", action="store_true",
                     help="a keypoint grid: --count tools (rows) x --tasks (columns); a JSON of every cell's "
                          "keypoints goes next to the PNG")
    ren.add_argument("--tasks", default=None, help="with --grid: comma-separated tasks (default hammer,push,reach)")
    ren.add_argument("--count", type=_positive("--count"), default=None,
                     help="with --grid: rows, one tool each (tool i mod len(tools); default 4)")
    ren.add_argument("--out", type=_output_file, required=True, help="PNG path")
    ren.add_argument("--video", type=_output_file, default=None,
                     help="GIF (or MP4, needs imageio-ffmpeg) of the episode")

    bench = sub.add_parser("bench", help="time episodes and print where the time goes")
    bench.add_argument("--task", default="hammer")
    bench.add_argument("--policy", default="oracle", help=_policies())
    bench.add_argument("--tools", default="test/hammer")
    bench.add_argument("--episodes", type=_positive("--episodes"), default=20)
    bench.add_argument("--json", type=_output_file, default=None)

    col = sub.add_parser("collect", help="run episodes and store observations, keypoints, actions and outcomes "
                                         "(HDF5 shards; rerun the same command to resume)")
    col.add_argument("--task", default="hammer", help="hammer, push, reach or pull")
    col.add_argument("--policy", default="oracle", help=_policies())
    col.add_argument("--tools", default="test/hammer", help="built-in set (test/hammer, ...) or a folder of tools")
    col.add_argument("--episodes", type=_positive("--episodes"), default=100, help="seeds SEED .. SEED+EPISODES-1")
    col.add_argument("--seed", type=_non_negative("--seed"), default=0)
    col.add_argument("--workers", type=_positive("--workers"), default=1, help="worker processes (or Ray actors)")
    col.add_argument("--out", required=True, type=Path, help="dataset folder (new, empty, or one to resume)")
    col.add_argument("--backend", default="process", help="process (this machine) or ray")
    col.add_argument("--address", default=None, help="Ray cluster address (default: start a local Ray instance)")
    col.add_argument("--layout", default="fixed", help="fixed (the paper's protocol) or random")
    col.add_argument("--part-size", type=_positive("--part-size"), default=32,
                     help="episodes per merged part file (each episode is saved at once regardless)")
    col.add_argument("--quiet", action="store_true", help="no progress bar")
    _policy_options(col)

    tr = sub.add_parser("train", help="train a keypoint generator on collected trials")
    tr.add_argument("--task", required=True)
    tr.add_argument("--data", required=True, nargs="+", type=Path, help="one or more dataset folders")
    tr.add_argument("--out", required=True, type=Path, help="run folder (checkpoint, logs)")
    tr.add_argument("--iterations", type=_positive("--iterations"), default=3000)
    tr.add_argument("--seed", type=_non_negative("--seed"), default=0)
    tr.add_argument("--preset", default="default", help="default (fast on a CPU) or paper")
    tr.add_argument("--model", default="keto", choices=("keto", "end-to-end"),
                    help="what to train: the keypoint generator or the End-to-End baseline")
    tr.add_argument("--resume", action="store_true", help="continue the run in --out")
    tr.add_argument("--quiet", action="store_true")

    ss = sub.add_parser("selfsup", help="the self-supervised loop of a learning method: heuristic bootstrap, then "
                                        "collect with its own checkpoint / refit / evaluate on the validation tools")
    ss.add_argument("--task", required=True)
    ss.add_argument("--method", default="keto", help="the learning method (a registry name that trains)")
    ss.add_argument("--rounds", type=_positive("--rounds"), default=4)
    ss.add_argument("--episodes-per-round", type=_positive("--episodes-per-round"), default=400)
    ss.add_argument("--eval-episodes", type=_positive("--eval-episodes"), default=100)
    ss.add_argument("--iterations", type=_positive("--iterations"), default=3000)
    ss.add_argument("--workers", type=_positive("--workers"), default=2)
    ss.add_argument("--explore", type=float, default=0.2)
    ss.add_argument("--seed", type=_non_negative("--seed"), default=0)
    ss.add_argument("--out", required=True, type=Path)
    ss.add_argument("--quiet", action="store_true")

    bm = sub.add_parser("benchmark", help="the paper's evaluation: train what is missing, run every task x tool family "
                                          "x method cell, write results.json, report.md/html and the figures "
                                          "(rerun the same command to resume)")
    bm.add_argument("--tasks", default="hammer,push,reach", help="comma-separated tasks")
    bm.add_argument("--methods", default=None, help="comma-separated methods of the main table (default: "
                    "heuristic,template,end-to-end,end-to-end-raw,keto; add oracle for the upper bound)")
    bm.add_argument("--data", default="own,shared", help="own (each learning method learns from its own trials), "
                    "shared (the ablation: fitted to the baseline's trials) or both")
    bm.add_argument("--baseline", default=None, help="the method the others are compared with (default: keto)")
    bm.add_argument("--confusion-methods", default=None,
                    help="comma-separated methods of the cross-category experiment (default: keto,template)")
    bm.add_argument("--families", default="hammer,other", help="comma-separated test tool families")
    bm.add_argument("--episodes", type=_positive("--episodes"), default=200, help="episodes per cell")
    bm.add_argument("--confusion-episodes", type=_positive("--confusion-episodes"), default=None,
                    help="episodes per cross-category cell (default: --episodes)")
    bm.add_argument("--no-confusion", action="store_true", help="skip the cross-category experiment")
    bm.add_argument("--seed", type=_non_negative("--seed"), default=0, help="seed of test episode 0")
    bm.add_argument("--workers", type=_positive("--workers"), default=2)
    bm.add_argument("--rounds", type=_positive("--rounds"), default=3, help="self-supervised rounds per training run")
    bm.add_argument("--episodes-per-round", type=_whole("--episodes-per-round", 2), default=400)
    bm.add_argument("--iterations", type=_positive("--iterations"), default=2000,
                    help="training iterations in round 1 (later rounds add half as many)")
    bm.add_argument("--confusion-rounds", type=_positive("--confusion-rounds"), default=None,
                    help="self-supervised rounds of the single-family runs (default: --rounds)")
    bm.add_argument("--round-eval-episodes", type=_positive("--round-eval-episodes"), default=100,
                    help="test episodes per family after each training round (the learning curve)")
    bm.add_argument("--out", type=Path, help="benchmark folder")
    bm.add_argument("--verify", nargs=2, metavar=("K", "OUT"), default=None,
                    help="replay K random episodes of every cell of the benchmark folder OUT and compare them with "
                         "the stored records (exit 1 at the first difference)")
    bm.add_argument("--verify-seed", type=_non_negative("--verify-seed"), default=0,
                    help="seed of the choice of episodes to replay")
    bm.add_argument("--quiet", action="store_true", help="no progress bars")

    data = sub.add_parser("dataset", help="inspect or export a collected dataset")
    dsub = data.add_subparsers(dest="dataset_command", parser_class=_Parser)
    dinfo = dsub.add_parser("info", help="episodes, success rates, failure reasons, storage, corrupt parts")
    dinfo.add_argument("dir", type=Path)
    dinfo.add_argument("--json", action="store_true", help="print the numbers as JSON")
    dexp = dsub.add_parser("export", help="write the episodes as one .npz or a LeRobot-style folder")
    dexp.add_argument("dir", type=Path)
    dexp.add_argument("--format", required=True, help="npz or lerobot")
    dexp.add_argument("--out", required=True, type=Path, help="a .npz file (npz) or a new folder (lerobot)")
    pr = sub.add_parser("predict", help="keypoints on your own data: a depth image or a point cloud of a tool on a table")
    pr.add_argument("input", help="point cloud (.ply, .pcd, .npy N x 3) or depth image (.npy H x W, or a 16-bit .png "
                                  "in millimetres)")
    pr.add_argument("--task", required=True, help="hammer, push or reach (a task with a trained model)")
    pr.add_argument("--checkpoint", default=None, help="model folder (default: the shipped model for --task)")
    pr.add_argument("--out", required=True, type=Path, help="folder for keypoints.json, overlay.png and tool.ply")
    pr.add_argument("--intrinsics", default=None, help="depth images: fx,fy,cx,cy in pixels (default: Kinect v2 "
                                                       "at 512 x 424: 372.66,368.62,241.20,214.19)")
    pr.add_argument("--depth-scale", type=float, default=None,
                    help="depth images: metres per stored unit (default: 1.0 for .npy, 0.001 for .png in mm)")
    pr.add_argument("--rgb", default=None, help="depth images: the registered colour image (.npy H x W x 3 uint8, "
                                                ".png, .jpg); drawn on, and it recovers parts the depth missed")
    pr.add_argument("--depth-only", action="store_true", help="segment from the depth alone (the RGB is only drawn)")
    pr.add_argument("--tool-only", action="store_true",
                    help="point clouds: INPUT is the tool alone, already in a table frame (z up, table at z = 0)")
    pr.add_argument("--min-height", type=float, default=0.005, help="tool points stand this high above the table (m)")
    pr.add_argument("--seed", type=_non_negative("--seed"), default=0)
    pr.add_argument("--candidates", type=_positive("--candidates"), default=None,
                    help="keypoint proposals the evaluator ranks (default: 256)")
    tg = sub.add_parser("toolgen", help="create tools: compose random parts around desired keypoints by gradient "
                                        "ascent on the evaluator, then test them and random compositions with KETO")
    tg.add_argument("--task", required=True, help="hammer, push or reach (a task with a trained model)")
    tg.add_argument("--checkpoint", default=None, help="model folder (default: the shipped model for --task)")
    tg.add_argument("--count", type=_positive("--count"), default=50, help="generated tools (and as many controls)")
    tg.add_argument("--parts", type=_whole("--parts", 2), default=2, help="parts per tool")
    tg.add_argument("--seed", type=_non_negative("--seed"), default=0)
    tg.add_argument("--episodes-per-tool", type=_positive("--episodes-per-tool"), default=1)
    tg.add_argument("--workers", type=_positive("--workers"), default=1)
    tg.add_argument("--keypoints", default=None, help='desired keypoints, JSON or a .json file: {"grasp": [x, y, z], '
                                                      '"function": [x, y, z], "effect": [dx, dy]} (m, tool frame)')
    tg.add_argument("--out", required=True, type=Path, help="run folder (rerun the same command to resume)")
    tg.add_argument("--quiet", action="store_true", help="no progress bars")
    return parser


def _cmd_predict(args: argparse.Namespace) -> int:
    from keto.predict import run_cli

    return run_cli(args)


def _cmd_toolgen(args: argparse.Namespace) -> int:
    from keto.toolgen import run_cli

    return run_cli(args)


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from keto.evaluation import EvalConfig, one_line, run, write_json

    config = EvalConfig(task=args.task, policy=args.policy, tools=args.tools, episodes=args.episodes,
                        seed=args.seed, workers=args.workers, layout=args.layout, checkpoint=args.checkpoint,
                        explore=args.explore)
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


_RENDER_EPISODE_OPTIONS = ("task", "policy", "tools", "seed", "tool_index", "layout", "checkpoint", "explore")


def _given(args: argparse.Namespace, names) -> list[str]:
    """The options among ``names`` given on the command line, as --spelled-out."""
    return ["--" + n.replace("_", "-") for n in names if getattr(args, n) not in (None, False)]


def _cmd_render(args: argparse.Namespace) -> int:
    from keto.evaluation import EvalConfig
    from keto.render import check_clip_path, render_episode

    if args.out.suffix.lower() != ".png":
        raise KetoError(f"--out {args.out} must be a .png file")
    if args.video is not None:
        check_clip_path(args.video)
        if args.video.resolve() == args.out.resolve():
            raise KetoError("--video and --out name the same file")
    if args.grid:
        return _render_grid(args)
    stray = _given(args, ("tasks", "count"))
    if stray:
        raise KetoError(f"{stray[0]} is for --grid")
    if args.from_json is not None:
        return _render_from(args)
    if args.episode is not None:
        raise KetoError("--episode needs --from RESULTS.json (a results JSON of keto evaluate --json)")
    config = EvalConfig(task=args.task or "hammer", policy=args.policy or "heuristic",
                        tools=args.tools or "test/hammer", seed=0 if args.seed is None else args.seed,
                        layout=args.layout or "fixed", checkpoint=args.checkpoint,
                        explore=0.0 if args.explore is None else args.explore)
    config.validate()
    outcome = render_episode(config.task, config.policy, config.tools, config.seed, args.out, args.video,
                             args.tool_index, layout=config.layout, checkpoint=config.checkpoint,
                             explore=config.explore)
    status = "success" if outcome["success"] else f"failure ({outcome['failure']})"
    print(f"wrote {args.out}" + (f" and {args.video}" if args.video else "") + f": {status}")
    return 0


def _render_from(args: argparse.Namespace) -> int:
    """``keto render --from RESULTS.json --episode I``: replay and check one evaluated episode."""
    from keto import __version__
    from keto.render import episode_record, load_results, outcome_differences, replay_record

    stray = _given(args, _RENDER_EPISODE_OPTIONS)
    if stray:
        raise KetoError(f"--from takes the task, policy, checkpoint, tools, layout and seed from the results JSON; "
                        f"drop {stray[0]}")
    if args.episode is None:
        raise KetoError("--from needs --episode I (which episode of the run to replay)")
    results = load_results(args.from_json)
    episode_record(results, args.episode, args.from_json)  # out of range: an error before any work
    outcome, record = replay_record(results, args.episode, args.out, args.video)
    config = results["config"]
    status = "success" if outcome["success"] else f"failure ({outcome['failure']})"
    print(f"wrote {args.out}" + (f" and {args.video}" if args.video else "")
          + f": episode {args.episode} of {config.task} / {config.policy} / {config.tools} "
            f"(seed {config.seed + args.episode}, {outcome['tool']}): {status}")
    diffs = outcome_differences(outcome, record)
    if diffs:
        recorded_by = results.get("keto_version")
        version = f"; recorded by keto {recorded_by}, replayed by keto {__version__}" \
            if recorded_by not in (None, __version__) else ""
        print(f"keto: replay of episode {args.episode} differs from its record in {args.from_json}: "
              + ", ".join(diffs) + version, file=sys.stderr)
        return 1
    return 0


def _render_grid(args: argparse.Namespace) -> int:
    """``keto render --grid``: keypoints of --count tools x --tasks, and a JSON of every cell."""
    from keto.evaluation import EvalConfig
    from keto.render import keypoint_grid
    from keto.tasks import TASKS

    stray = _given(args, ("task", "tool_index", "layout", "from_json", "episode", "video"))
    if stray:
        raise KetoError(f"--grid draws keypoints without running episodes (fixed layout); drop {stray[0]}")
    tasks = [t.strip() for t in (args.tasks or "hammer,push,reach").split(",")]
    for task in tasks:
        if task not in TASKS:
            raise KetoError(f"unknown task {task!r} in --tasks (expected some of {', '.join(TASKS)})")
    if len(set(tasks)) < len(tasks):
        raise KetoError(f"--tasks {args.tasks} names a task twice")
    checkpoints = _grid_checkpoints(args.checkpoint, tasks)
    policy, tools = args.policy or "keto", args.tools or "test/hammer"
    seed, count = 0 if args.seed is None else args.seed, 4 if args.count is None else args.count
    explore = 0.0 if args.explore is None else args.explore
    for task in tasks:
        EvalConfig(task=task, policy=policy, tools=tools, seed=seed, checkpoint=checkpoints.get(task),
                   explore=explore).validate()
    doc = keypoint_grid(tasks, policy, tools, count, seed, args.out, checkpoints, explore)
    json_path = args.out.with_suffix(".json")
    print(f"wrote {args.out} and {json_path}: {policy} keypoints of {count} tool{'s' if count != 1 else ''} x "
          f"{len(tasks)} tasks ({', '.join(tasks)}) on {tools}, seeds {seed}-{seed + count - 1}, {len(doc['cells'])} cells")
    return 0


def _grid_checkpoints(text: str | None, tasks: list[str]) -> dict[str, str]:
    """``--checkpoint`` for a grid: TASK=FOLDER entries, or one folder when there is one task."""
    if text is None:
        return {}
    if "=" not in text:
        if len(tasks) > 1:
            raise KetoError("--checkpoint with --grid over several tasks takes TASK=FOLDER,TASK=FOLDER "
                            "(a model is for one task)")
        return {tasks[0]: text}
    checkpoints = {}
    for entry in text.split(","):
        task, _, folder = entry.partition("=")
        task = task.strip()
        if task not in tasks or not folder:
            raise KetoError(f"--checkpoint entry {entry!r} is not TASK=FOLDER for a task in --tasks")
        checkpoints[task] = folder
    return checkpoints


def _cmd_bench(args: argparse.Namespace) -> int:
    from keto.timing import episode_benchmark, write_json

    result = episode_benchmark(args.task, args.policy, args.tools, args.episodes)
    for line in result["lines"]:
        print(line)
    if args.json is not None:
        write_json(result, args.json)
    return 0


def _cmd_collect(args: argparse.Namespace) -> int:
    from keto.data.collect import CollectConfig, collect, one_line

    config = CollectConfig(out=args.out, task=args.task, policy=args.policy, tools=args.tools,
                           episodes=args.episodes, seed=args.seed, workers=args.workers, layout=args.layout,
                           backend=args.backend, address=args.address, part_size=args.part_size,
                           checkpoint=args.checkpoint, explore=args.explore)
    info = collect(config, progress=not args.quiet)
    print(one_line(info))
    return 0 if info["missing"] == 0 else 1


def _cmd_train(args: argparse.Namespace) -> int:
    from keto.tasks import TASKS
    from keto.training import TrainConfig, Trainer, load_trials

    if args.task not in TASKS:
        raise KetoError(f"unknown task {args.task!r} (expected one of {', '.join(TASKS)})")
    if args.preset not in ("default", "paper"):
        raise KetoError(f"unknown preset {args.preset!r} (expected default or paper)")
    for folder in args.data:
        if not folder.is_dir():
            raise KetoError(f"--data {folder} is not a dataset folder")
    base = TrainConfig.paper(args.task) if args.preset == "paper" else TrainConfig(task=args.task)
    config = TrainConfig(**{**base.__dict__, "iterations": args.iterations, "seed": args.seed})
    if args.resume and not (args.out / "train_state.json").exists():
        raise KetoError(f"--resume: {args.out} holds no training run")
    if not args.resume and (args.out / "model.safetensors").exists():
        raise KetoError(f"{args.out} already holds a model; pass --resume to continue it or choose another --out")
    meta_of = lambda data: {"data": [str(d) for d in args.data], "trials": len(data)}  # noqa: E731
    if args.model == "end-to-end":
        from keto.models.action_net import ActionTrainer, load_action_trials

        data = load_action_trials(list(args.data))
        trainer = ActionTrainer(config, data, args.out, meta=meta_of(data))
    else:
        data = load_trials(list(args.data))
        trainer = Trainer(config, data, args.out, meta=meta_of(data))
    metrics = trainer.run(progress=not args.quiet, resume=args.resume)
    shown = ", ".join(f"{k} {v:.3f}" for k, v in metrics.items() if k.startswith("val_"))
    print(f"trained {args.task} for {trainer.iteration} iterations on {len(data)} trials "
          f"({int(data.success.sum())} successes): {shown or 'no validation split'}; checkpoint in {args.out}")
    return 0


def _cmd_selfsup(args: argparse.Namespace) -> int:
    from keto.selfsup import SelfSupConfig, run_selfsup
    from keto.tasks import TASKS

    if args.task not in TASKS:
        raise KetoError(f"unknown task {args.task!r} (expected one of {', '.join(TASKS)})")
    if not 0.0 <= args.explore <= 1.0:
        raise KetoError(f"--explore must be within [0, 1], got {args.explore}")
    config = SelfSupConfig(task=args.task, out=args.out, method=args.method, rounds=args.rounds,
                           episodes_per_round=args.episodes_per_round, eval_episodes=args.eval_episodes,
                           workers=args.workers, explore=args.explore, iterations=args.iterations, seed=args.seed)
    curve = run_selfsup(config, progress=not args.quiet)
    for point in curve["rounds"]:
        rates = ", ".join(f"val/{f} {100 * point[f]['success_rate']:.1f}%" for f in ("hammer", "other"))
        print(f"round {point['round']}: {point['trials']} trials, {rates}")
    print(f"learning curve in {args.out / 'curve.png'} and {args.out / 'curve.json'}")
    return 0


def _cmd_benchmark(args: argparse.Namespace) -> int:
    from keto.benchmark import BenchmarkConfig, command_line, run_benchmark

    if args.verify is not None:
        from keto.verify import verify

        k_text, folder = args.verify
        k = _whole("--verify K", 1)(k_text)
        return verify(Path(folder), k, seed=args.verify_seed)
    if args.out is None:
        raise KetoError("keto benchmark needs --out FOLDER (or --verify K OUT)")
    if args.out.exists() and not args.out.is_dir():
        raise KetoError(f"--out {args.out} exists and is not a folder")
    split = lambda text: tuple(v.strip() for v in text.split(",") if v.strip())  # noqa: E731
    given = {name: split(getattr(args, name)) for name in ("methods", "confusion_methods")
             if getattr(args, name) is not None}
    if args.baseline is not None:
        given["baseline"] = args.baseline
    config = BenchmarkConfig(out=args.out, tasks=split(args.tasks), families=split(args.families),
                             episodes=args.episodes, data=split(args.data), confusion=not args.no_confusion,
                             confusion_episodes=args.confusion_episodes or args.episodes, seed=args.seed,
                             workers=args.workers, rounds=args.rounds, episodes_per_round=args.episodes_per_round,
                             iterations=args.iterations, round_eval_episodes=args.round_eval_episodes,
                             confusion_rounds=args.confusion_rounds, **given)
    result = run_benchmark(config, command=command_line(args.argv), progress=not args.quiet)
    verdicts = [c["verdict"] for c in result["comparisons"]]
    summary = ", ".join(f"{verdicts.count(v)} {v}" for v in ("better", "tie", "worse") if v in verdicts)
    print(f"{len(result['cells'])} cells; {config.baseline} against the others (Holm-adjusted): "
          f"{summary or 'no comparison'}; report in {args.out / 'report.md'}")
    return 0


def _cmd_dataset(args: argparse.Namespace) -> int:
    from keto.data.store import format_info, open_dataset

    if args.dataset_command is None:
        raise KetoError("keto dataset: choose a command: info or export")
    if not args.dir.is_dir():
        raise KetoError(f"{args.dir} is not a folder")
    if args.dataset_command == "info":
        import json

        info = open_dataset(args.dir, verify="all").info()
        print(json.dumps(info, indent=2) if args.json else format_info(info))
        return 0
    from keto.data.export import EXPORT_FORMATS, export

    if args.format not in EXPORT_FORMATS:
        raise KetoError(f"unknown export format {args.format!r} (expected one of {', '.join(EXPORT_FORMATS)})")
    ds = open_dataset(args.dir)
    written = export(ds, args.format, args.out)
    print(f"wrote {len(ds)} episodes to {written} ({args.format})")
    return 0


def main(argv: list[str] | None = None) -> int:
    try:
        parser = build_parser()  # reads the method registry: a broken plug-in is a user error too
        args = parser.parse_args(argv)
        args.argv = list(sys.argv[1:] if argv is None else argv)  # the command line, for reports
        if args.command is None:
            parser.print_help()
            return 2
        return {"evaluate": _cmd_evaluate, "tools": _cmd_tools, "bench": _cmd_bench, "render": _cmd_render,
                "collect": _cmd_collect, "dataset": _cmd_dataset, "train": _cmd_train,
                "selfsup": _cmd_selfsup, "benchmark": _cmd_benchmark, "predict": _cmd_predict,
                "toolgen": _cmd_toolgen}[args.command](args)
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
