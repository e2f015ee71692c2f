"""The ``smart-agents`` command line.

Each subcommand is a small ``add_<name>(subparsers)`` function that declares its arguments and
sets ``func``; :data:`COMMANDS` lists them, and :func:`main` dispatches. A user's mistake (a bad
value, a missing or malformed file, an unknown name) exits 2 with one line naming it: values are
checked where they enter (the argument types below), and :func:`main` turns the errors loading
raises into that line (``smart-agents --debug ...`` shows the traceback instead).

    smart-agents --version
    smart-agents zoo list | zoo info NAME
    smart-agents collect TASK --kind {random,learner,expert} --steps N --out DIR [--seed S]
    smart-agents expert train TASK... [--steps N] [--seed S]
    smart-agents datasets info PATH [--json]
    smart-agents datasets render PATH [--image-size N] [--preset P] [--out DIR]
    smart-agents datasets derive REPLAY OUT --select exploratory --steps N
    smart-agents datasets export-minari PATH DATASET_ID
    smart-agents datasets import-minari DATASET_ID OUT
    smart-agents pretrain DATASET... --out DIR [--preset paper|small] [--resume]
    smart-agents finetune TASK DATASET --out DIR [--checkpoint NAME] [--method bc|rtg] [--steps N]
    smart-agents evaluate CHECKPOINT [--task TASK] [--episodes N] [--num-envs N]
    smart-agents paper-table --out results/ [--tasks ...] [--methods ...] [--seeds 0 1 2]
    smart-agents online --out results/online [--choose-features --task T] [--report]
    smart-agents baseline {dt-pretrain,dt-finetune,acl-pretrain,sb3,evaluate,table} ...
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable, Iterator

from smart_agents import provenance

# The argument types and the user-error class every command uses (imported by name here).
from smart_agents.arguments import (  # noqa: F401
    TRAIN_CHECKS,
    DeprecatedAlias,
    UsageError,
    add_deprecated_alias,
    finite_float,
    fraction,
    nonnegative_float,
    nonnegative_int,
    positive_float,
    positive_int,
    share,
    task_name,
)

EXIT_USAGE = 2  # argparse's own status for a bad command line


# ----------------------------------------------------------------------------- collect


def add_collect(subparsers) -> None:
    from smart_agents.data.collect import (
        DEFAULT_CHUNK_EPISODES,
        DEFAULT_FRACTION,
        DEFAULT_STEPS,
        KINDS,
        SELECTIONS,
    )
    from smart_agents.data.render import DEFAULT_RENDER_WORKERS

    p = subparsers.add_parser(
        "collect",
        help="collect an offline dataset (resumable)",
        description="Collect an offline dataset; rerun the same command to resume.",
    )
    p.add_argument("task", type=task_name, help="catalog task name, e.g. cartpole-swingup")
    p.add_argument("--kind", choices=KINDS, required=True, help="behavior policy")
    p.add_argument(
        "--steps",
        type=positive_int,
        default=None,
        help="random/expert: total agent steps, at least one episode; "
        f"learner: steps per learner (defaults {DEFAULT_STEPS})",
    )
    p.add_argument("--out", required=True, help="dataset directory")
    p.add_argument(
        "--seed", type=int, default=0, help="base seed (learners use seed..seed+seeds-1)"
    )
    p.add_argument(
        "--seeds",
        type=positive_int,
        default=None,
        help="number of learners (default 2 for exploratory, else 1)",
    )
    p.add_argument(
        "--select",
        choices=SELECTIONS,
        default="exploratory",
        help="learner: which part of the replay to keep",
    )
    p.add_argument(
        "--fraction",
        type=share,
        default=DEFAULT_FRACTION,
        help="learner sampled-replay/expert: fraction of episodes (default: %(default)s)",
    )
    p.add_argument(
        "--expert-dir",
        default=None,
        help="expert: saved policy directory (default zoo/experts/TASK)",
    )
    p.add_argument(
        "--deterministic",
        action="store_true",
        help="expert: act with the mean action instead of sampling",
    )
    p.add_argument(
        "--save-expert",
        default=None,
        metavar="DIR",
        help="learner: save the last learner's actor as an expert policy",
    )
    p.add_argument(
        "--chunk-episodes",
        type=positive_int,
        default=DEFAULT_CHUNK_EPISODES,
        help="episodes per atomic chunk",
    )
    p.add_argument(
        "--no-render",
        action="store_true",
        help="record states only; render later with `datasets render`",
    )
    p.add_argument("--image-size", type=int, default=None)
    p.add_argument("--camera-id", type=int, default=None)
    p.add_argument("--preset", choices=("fast", "standard"), default="fast")
    p.add_argument(
        "--workers",
        type=positive_int,
        default=DEFAULT_RENDER_WORKERS,
        help="rendering processes (default: %(default)s)",
    )
    add_deprecated_alias(p, "--render-workers", "--workers")
    g = p.add_argument_group("SAC learner")
    g.add_argument("--learning-starts", type=int, default=None)
    g.add_argument("--train-freq", type=int, default=None)
    g.add_argument("--gradient-steps", type=int, default=None)
    g.add_argument("--batch-size", type=int, default=None)
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=cmd_collect)


def cmd_collect(args) -> int:
    import time

    from smart_agents.data.behavior import LearnerConfig
    from smart_agents.data.collect import CollectConfig, collect

    overrides = {
        k: getattr(args, k)
        for k in ("learning_starts", "train_freq", "gradient_steps", "batch_size")
        if getattr(args, k) is not None
    }
    config = CollectConfig(
        task=args.task,
        kind=args.kind,
        steps=args.steps,
        seed=args.seed,
        seeds=args.seeds,
        select=args.select,
        fraction=args.fraction,
        expert_dir=args.expert_dir,
        deterministic=args.deterministic,
        learner=LearnerConfig(**overrides),
        chunk_episodes=args.chunk_episodes,
        render=not args.no_render,
        image_size=args.image_size,
        camera_id=args.camera_id,
        preset=args.preset,
        render_workers=args.workers,
        save_expert_dir=args.save_expert,
    )
    t0 = time.perf_counter()
    out = collect(config, args.out, progress=not args.quiet)
    print(f"dataset at {out} ({time.perf_counter() - t0:.1f} s)")
    return 0


# ----------------------------------------------------------------------------- datasets


def dataset_summary(path: str, verify: bool = True) -> dict:
    """The summary `datasets info` prints: counts, returns, sizes and metadata."""
    import numpy as np

    from smart_agents.data.store import Dataset

    ds = Dataset(path, verify=verify)
    returns = ds.episode_returns
    sizes = ds.nbytes()
    stats = (
        {
            "mean": float(returns.mean()),
            "std": float(returns.std()),
            "min": float(returns.min()),
            "max": float(returns.max()),
        }
        if len(returns)
        else None
    )
    return {
        "path": str(ds.path),
        "task": ds.task,
        "env_id": ds.meta["env_id"],
        "complete": bool(ds.meta.get("complete")),
        "rendered": ds.rendered,
        "episodes": ds.num_episodes,
        "steps": ds.num_steps,
        "rendered_steps": ds.meta["counts"]["rendered_steps"],
        "chunks": len(ds.chunks),
        "returns": stats,
        "episode_length": {
            "min": int(ds.episode_lengths.min()),
            "max": int(ds.episode_lengths.max()),
        }
        if ds.num_episodes
        else None,
        "bytes": {**sizes, "total": int(sum(sizes.values()))},
        "render": ds.render,
        "action_dim": ds.meta["action_dim"],
        "state_dim": ds.meta["state_dim"],
        "action_repeat": ds.meta["action_repeat"],
        "behavior": ds.meta["behavior"],
        "seeds": sorted({s for s in ds.meta["episodes"]["seeds"] if s is not None}),
        "versions": ds.meta.get("versions"),
        "created": ds.meta.get("created"),
        "verified": bool(verify),
        "returns_histogram": np.histogram(returns, bins=10)[0].tolist() if len(returns) else [],
    }


def _human(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if n < 1024 or unit == "GiB":
            return f"{n:.1f} {unit}" if unit != "B" else f"{int(n)} B"
        n /= 1024
    return str(n)


def cmd_datasets_info(args) -> int:
    s = dataset_summary(args.path, verify=not args.no_verify)
    if args.json:
        print(json.dumps(s))
        return 0
    r = s["returns"]
    print(f"{s['path']}  ({s['task']}, {s['env_id']})")
    print(f"  behavior   {s['behavior']['kind']}  {json.dumps(s['behavior']['settings'])}")
    print(
        f"  episodes   {s['episodes']}  steps {s['steps']}  chunks {s['chunks']}  complete {s['complete']}"
    )
    if r:
        print(
            f"  returns    mean {r['mean']:.1f}  std {r['std']:.1f}  min {r['min']:.1f}  max {r['max']:.1f}"
        )
    render = s["render"]
    print(
        f"  render     {render if render else 'none'}  rendered steps {s['rendered_steps']}/{s['steps']}"
    )
    print("  bytes      " + "  ".join(f"{k} {_human(v)}" for k, v in s["bytes"].items()))
    print(
        f"  dims       action {s['action_dim']}  state {s['state_dim']}  action repeat {s['action_repeat']}  seeds {s['seeds']}"
    )
    print(f"  versions   {json.dumps(s['versions'])}  created {s['created']}")
    return 0


def cmd_datasets_render(args) -> int:
    from smart_agents.data.render import render_dataset

    out = render_dataset(
        args.path,
        image_size=args.image_size,
        preset=args.preset,
        camera_id=args.camera_id,
        workers=args.workers,
        out=args.out,
        progress=not args.quiet,
    )
    print(f"rendered {out}")
    return 0


def cmd_datasets_derive(args) -> int:
    from smart_agents.data.collect import derive_dataset
    from smart_agents.data.render import render_dataset

    out = derive_dataset(
        args.source,
        args.out,
        args.select,
        fraction=args.fraction,
        seed=args.seed,
        steps=args.steps,
    )
    if not args.no_render:
        render_dataset(out, preset=args.preset, workers=args.workers, progress=not args.quiet)
    print(f"derived {out}")
    return 0


def cmd_datasets_export(args) -> int:
    from smart_agents.data.minari_io import export_minari

    mds = export_minari(args.path, args.dataset_id)
    print(f"exported {mds.total_episodes} episodes as Minari dataset {args.dataset_id}")
    return 0


def cmd_datasets_import(args) -> int:
    from smart_agents.data.minari_io import import_minari

    print(f"imported into {import_minari(args.dataset_id, args.out)}")
    return 0


def add_datasets(subparsers) -> None:
    p = subparsers.add_parser("datasets", help="inspect, render and convert datasets")
    sub = p.add_subparsers(dest="datasets_command", required=True)
    info = sub.add_parser("info", help="summary of a dataset")
    info.add_argument("path")
    info.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    info.add_argument("--no-verify", action="store_true", help="skip sha256 checks")
    info.set_defaults(func=cmd_datasets_info)
    render = sub.add_parser(
        "render", help="render a dataset's unrendered chunks, or re-render into --out"
    )
    render.add_argument("path")
    render.add_argument("--image-size", type=int, default=None)
    render.add_argument("--preset", choices=("fast", "standard"), default=None)
    render.add_argument("--camera-id", type=int, default=None)
    render.add_argument("--workers", type=positive_int, default=None)
    render.add_argument("--out", default=None, help="re-render into a new dataset directory")
    render.add_argument("--quiet", action="store_true")
    render.set_defaults(func=cmd_datasets_render)
    derive = sub.add_parser(
        "derive",
        help="a learner replay's first steps (exploratory), a random or its best fraction",
        description="Write a subset of a learner's recorded replay (collect --select "
        "sampled-replay/expert keeps it in OUT/replay) as a new dataset, then render it.",
    )
    derive.add_argument("source", help="a learner replay dataset")
    derive.add_argument("out")
    derive.add_argument(
        "--select", choices=("exploratory", "sampled-replay", "expert"), required=True
    )
    derive.add_argument(
        "--steps", type=positive_int, default=None, help="exploratory: steps per learner"
    )
    derive.add_argument("--fraction", type=share, default=0.1, help="default: %(default)s")
    derive.add_argument("--seed", type=int, default=0, help="sampled-replay: selection seed")
    derive.add_argument("--no-render", action="store_true")
    derive.add_argument("--preset", choices=("fast", "standard"), default="fast")
    derive.add_argument("--workers", type=positive_int, default=None)
    derive.add_argument("--quiet", action="store_true")
    derive.set_defaults(func=cmd_datasets_derive)
    exp = sub.add_parser("export-minari", help="export a dataset to Minari (lossless frames)")
    exp.add_argument("path")
    exp.add_argument("dataset_id")
    exp.set_defaults(func=cmd_datasets_export)
    imp = sub.add_parser("import-minari", help="import a Minari dataset exported by smart-agents")
    imp.add_argument("dataset_id")
    imp.add_argument("out")
    imp.set_defaults(func=cmd_datasets_import)


# ----------------------------------------------------------------------------- experts


def cmd_expert_train(args) -> int:
    from smart_agents.data.experts import train_expert

    tasks = args.tasks
    for task in tasks:
        out = train_expert(
            task,
            steps=args.steps,
            seed=args.seed,
            out=args.out if len(tasks) == 1 else None,
            replay_dir=args.replay_dir if len(tasks) == 1 else None,
            progress=not args.quiet,
        )
        config = json.loads((out / "expert.json").read_text())
        ev = config["evaluation"]
        print(
            f"expert {config['task']}: return {ev['return_mean']:.1f} ± {ev['return_std']:.1f} "
            f"over {ev['episodes']} episodes (catalog expert score {config['catalog_expert_score']}) -> {out}"
        )
    return 0


def cmd_expert_evaluate(args) -> int:
    from smart_agents.data.experts import evaluate_expert

    ev = evaluate_expert(args.path, episodes=args.episodes)
    print(json.dumps(ev.to_dict()))
    return 0


def add_expert(subparsers) -> None:
    p = subparsers.add_parser("expert", help="train and score the state-based SAC experts")
    sub = p.add_subparsers(dest="expert_command", required=True)
    train = sub.add_parser(
        "train",
        help="train SAC experts into zoo/experts/TASK (resumable; finished ones are skipped)",
    )
    train.add_argument("tasks", nargs="+", type=task_name, help="catalog task names")
    train.add_argument(
        "--steps",
        type=positive_int,
        default=None,
        help="agent steps (default: per task, about 1 CPU hour)",
    )
    train.add_argument("--seed", type=int, default=0)
    train.add_argument("--out", default=None, help="expert folder (one task only)")
    train.add_argument(
        "--replay-dir", default=None, help="the learner's replay (default data/learners/TASK)"
    )
    train.add_argument("--quiet", action="store_true")
    train.set_defaults(func=cmd_expert_train)
    ev = sub.add_parser("evaluate", help="score a saved expert on fresh episodes")
    ev.add_argument("path")
    ev.add_argument("--episodes", type=positive_int, default=10, help="default: %(default)s")
    ev.set_defaults(func=cmd_expert_evaluate)


# ----------------------------------------------------------------------------- entry point


def add_pretrain(subparsers) -> None:
    from smart_agents.pretrain import add_pretrain as add

    add(subparsers)


def add_finetune(subparsers) -> None:
    from smart_agents.finetune import add_finetune as add

    add(subparsers)


def add_evaluate(subparsers) -> None:
    from smart_agents.evaluate import add_evaluate as add

    add(subparsers)


def add_baseline(subparsers) -> None:
    from smart_agents.baselines.cli import add_baseline as add

    add(subparsers)


def add_zoo(subparsers) -> None:
    from smart_agents.zoo import add_zoo as add

    add(subparsers)


def add_paper_table(subparsers) -> None:
    from smart_agents.comparison.cli import add_paper_table as add

    add(subparsers)


def add_online(subparsers) -> None:
    from smart_agents.online import add_online as add

    add(subparsers)


COMMANDS: list[Callable] = [
    add_zoo,
    add_collect,
    add_datasets,
    add_expert,
    add_pretrain,
    add_finetune,
    add_evaluate,
    add_baseline,
    add_paper_table,
    add_online,
]


def version() -> str:
    from importlib.metadata import PackageNotFoundError
    from importlib.metadata import version as installed

    try:
        return installed("smart-agents")
    except PackageNotFoundError:  # a source tree on sys.path, not installed
        import smart_agents

        return smart_agents.__version__


class Parser(argparse.ArgumentParser):
    """An argparse parser whose errors take two lines, not the whole usage of a command with
    forty flags. Subcommand parsers are of their parent's class."""

    def error(self, message: str):
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message}\nsee `{self.prog} --help`\n")


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(
        prog="smart-agents",
        description="SMART: pretrained Control Transformers for pixel-based control",
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {version()}")
    parser.add_argument(
        "--debug", action="store_true", help="show the traceback of an error, not one line"
    )
    subparsers = parser.add_subparsers(dest="command", required=True)
    for add in COMMANDS:
        add(subparsers)
    for p in _parsers(parser):
        _check_values(p)
        _keep_flag(p)
        p.set_defaults(_prog=p.prog)  # the innermost command's wins: it names the errors
    return parser


def _parsers(parser: argparse.ArgumentParser) -> Iterator[argparse.ArgumentParser]:
    """``parser`` and every (sub)command parser under it, once each."""
    seen, todo = set(), [parser]
    while todo:
        p = todo.pop()
        if id(p) in seen:
            continue
        seen.add(id(p))
        yield p
        for action in p._actions:
            if isinstance(action, argparse._SubParsersAction):
                todo.extend(action.choices.values())


def _check_values(parser: argparse.ArgumentParser) -> None:
    """Give the trainer's flags their checks and every other plain float flag finiteness."""
    for action in parser._actions:
        if action.type in (int, float):
            check = TRAIN_CHECKS.get(action.dest, finite_float if action.type is float else None)
            if check is not None:
                action.type = check


def _keep_value(text: str) -> bool:
    from smart_agents.finetune import KEEP

    if text not in KEEP:
        raise argparse.ArgumentTypeError(f"choose from {', '.join(KEEP)}, got {text!r}")
    return text == "best-val"


def _keep_flag(parser: argparse.ArgumentParser) -> None:
    """``--keep {last,best-val}`` for the trainer's ``restore_best_val`` field, the grid's name
    for it, with ``--[no-]restore-best-val`` kept as a deprecated alias."""
    old = next((a for a in parser._actions if a.dest == "restore_best_val"), None)
    if old is None or "--keep" in parser._option_string_actions:
        return
    group = next((g for g in parser._action_groups if old in g._group_actions), parser)
    kept = group.conflict_handler
    group.conflict_handler = "resolve"  # the alias takes the old names over from the flag
    try:
        group.add_argument(
            *old.option_strings,
            dest="restore_best_val",
            nargs=0,
            action=DeprecatedAlias,
            new="--keep",
            convert=lambda option: not option.startswith("--no-"),
            default=argparse.SUPPRESS,
            help=argparse.SUPPRESS,
        )
    finally:
        group.conflict_handler = kept
    group.add_argument(
        "--keep",
        dest="restore_best_val",
        type=_keep_value,
        metavar="{last,best-val}",
        default=old.default,
        help="the weights the run ends with: its last step's, or those of its lowest "
        f"validation loss (needs --holdout and --val-every) (default: "
        f"{'best-val' if old.default else 'last'})",
    )


# What argument checking and loading raise for a user's mistake (the library's own errors
# subclass these: DatasetError, CheckpointError, ZooError, CheckpointNotFoundError, ...).
USER_ERRORS = (
    UsageError,
    ValueError,
    FileNotFoundError,
    NotADirectoryError,
    IsADirectoryError,
    PermissionError,
    FileExistsError,
)
# And these, by name: a module that is not imported cannot have raised them.
NAMED_USER_ERRORS = (
    ("smart_agents.data.behavior", "ResumeMismatchError"),  # a resumed collection, changed
    ("smart_agents._gl", "RenderingUnavailableError"),  # no GL backend: says what to install
    ("smart_agents.train", "TrainingError"),  # a run that refused to go on, naming why
    ("smart_agents.extras", "MissingExtraError"),  # an optional package: names the extra
)


def user_error(exc: BaseException) -> bool:
    """Whether ``exc`` is a user's mistake, not a bug: a bad value or file, a missing file or
    name, a resumed run whose settings changed, a machine that cannot render."""
    if isinstance(exc, USER_ERRORS):
        return True
    for module, name in NAMED_USER_ERRORS:
        kind = getattr(sys.modules.get(module), name, None)
        if kind is not None and isinstance(exc, kind):
            return True
    return False


def describe(exc: BaseException) -> str:
    """The line that says what went wrong (a file error names its file)."""
    if isinstance(exc, OSError) and exc.filename is not None and exc.strerror:
        return f"{exc.filename}: {exc.strerror}"
    return str(exc) or type(exc).__name__


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    # Read (and cached) now: a long run's results record the commit of the code it loaded, not
    # the HEAD of when it finishes.
    provenance.commit()
    try:
        return int(args.func(args) or 0)
    except Exception as exc:
        if args.debug or not user_error(exc):
            raise
        print(f"{args._prog}: error: {describe(exc)}", file=sys.stderr)
        return EXIT_USAGE


if __name__ == "__main__":
    sys.exit(main())
