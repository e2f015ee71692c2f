"""``smart-agents baseline ...``: the paper's baselines through the same CLI and configs.

    smart-agents baseline dt-pretrain DATASET... --out DIR [--preset paper] [training flags]
    smart-agents baseline dt-finetune DATASET --out DIR (--checkpoint DIR | --scratch)
    smart-agents baseline acl-pretrain DATASET... --out DIR [--mask-fraction 0.15] [training flags]
    smart-agents baseline sb3 {sac,ppo} TASK --out DIR (--steps N | --dataset DIR)
    smart-agents baseline evaluate FOLDER --task TASK [--episodes 50] [--name NAME] [--out results.json]
    smart-agents baseline table RESULTS.json|NAME=RESULTS.json ... [--scratch scratch] [--out table.md]

Scratch and CT-single are ``smart-agents pretrain`` / ``finetune`` with other inputs; an
ACL checkpoint finetunes with ``smart-agents finetune`` like any Control Transformer.
"""

from __future__ import annotations

from pathlib import Path

from smart_agents.train import (
    TrainConfig,
    add_dataset_arguments,
    add_model_arguments,
    add_override_argument,
    add_train_arguments,
    command_line,
    parse_overrides,
    run_to_checkpoint,
)


def add_baseline(subparsers) -> None:
    """Register ``smart-agents baseline {dt-pretrain,dt-finetune,acl-pretrain,sb3,evaluate,table}``."""
    from smart_agents.arguments import (
        add_deprecated_alias,
        nonnegative_int,
        positive_int,
        task_name,
    )
    from smart_agents.finetune import add_eval_arguments, add_recipe_arguments

    p = subparsers.add_parser(
        "baseline",
        help="the paper's baselines: DT, ACL, Stable-Baselines3 SAC/PPO, comparison table",
        description=__doc__.split("\n\n")[0],
    )
    sub = p.add_subparsers(dest="baseline_command", required=True)

    dt = sub.add_parser(
        "dt-pretrain",
        help="pretrain a Decision Transformer (RTG tokens, action loss) on offline datasets",
    )
    add_dataset_arguments(dt)
    add_model_arguments(dt)
    add_train_arguments(dt, TrainConfig())
    dt.set_defaults(func=cmd_dt_pretrain)

    ft = sub.add_parser("dt-finetune", help="finetune a Decision Transformer on one task's data")
    ft.add_argument("dataset", help="the downstream task's dataset folder")
    src = ft.add_mutually_exclusive_group(required=True)
    src.add_argument("--checkpoint", help="a DT checkpoint folder (from dt-pretrain)")
    src.add_argument("--scratch", action="store_true", help="a randomly initialised DT")
    add_model_arguments(ft)
    add_eval_arguments(ft, episodes=0)
    add_recipe_arguments(ft)  # the finetuning recipe, SMART's and DT's alike
    ft.set_defaults(func=cmd_dt_finetune)

    acl = sub.add_parser(
        "acl-pretrain",
        help="pretrain a Control Transformer with ACL (BERT-style masking, contrastive loss)",
    )
    add_dataset_arguments(acl)
    add_model_arguments(acl)
    from smart_agents.baselines.acl import ACLConfig

    defaults = ACLConfig()
    acl.add_argument("--mask-fraction", type=float, default=defaults.mask_fraction)
    acl.add_argument("--temperature", type=float, default=defaults.temperature)
    add_override_argument(acl, "--acl", "an ACLConfig field", "mask_token_prob=1.0")
    add_train_arguments(acl, TrainConfig())
    acl.set_defaults(func=cmd_acl_pretrain)

    sb3 = sub.add_parser(
        "sb3", help="train Stable-Baselines3 SAC or PPO (CnnPolicy) online, then evaluate"
    )
    sb3.add_argument("algo", choices=("sac", "ppo"))
    sb3.add_argument("task", type=task_name, help="catalog task, e.g. cartpole-balance")
    sb3.add_argument("--out", required=True, help="output folder (policy/, monitor.csv, tb/)")
    budget = sb3.add_mutually_exclusive_group(required=True)
    budget.add_argument("--steps", type=positive_int, help="environment (agent) steps to train for")
    budget.add_argument(
        "--dataset", help="train for as many steps as this (downstream) dataset holds"
    )
    sb3.add_argument("--seed", type=int, default=0)
    sb3.add_argument("--image-size", type=int, default=84)
    sb3.add_argument("--preset", choices=("fast", "standard"), default="fast")
    sb3.add_argument("--buffer-size", type=int, default=None, help="SAC; default: --steps")
    add_override_argument(sb3, "--algo-kwarg", "an SB3 constructor argument", "batch_size=64")
    sb3.add_argument("--device", default="auto")
    sb3.add_argument(
        "--episodes",
        type=nonnegative_int,
        default=50,
        help="evaluation episodes after training; 0 skips it (default: %(default)s)",
    )
    sb3.add_argument("--num-envs", type=positive_int, default=None, help="evaluation envs")
    add_deprecated_alias(sb3, "--eval-episodes", "--episodes")
    add_deprecated_alias(sb3, "--eval-envs", "--num-envs")
    sb3.add_argument("--quiet", action="store_true", help="no progress bars")
    sb3.add_argument(
        "--resume",
        action="store_true",
        help="SAC: save the learner at every episode start in OUT/resume and go on from it",
    )
    sb3.set_defaults(func=cmd_sb3)

    ev = sub.add_parser(
        "evaluate",
        help="evaluate a DT, SB3 or Control Transformer folder and write results.json",
    )
    ev.add_argument("folder", help="checkpoint folder (DT, SB3 policy or Control Transformer)")
    ev.add_argument("--task", type=task_name, default=None, help="default: the folder's only task")
    ev.add_argument("--episodes", type=positive_int, default=50, help="default: %(default)s")
    ev.add_argument(
        "--num-envs", type=positive_int, default=None, help="default: min(episodes, 25)"
    )
    ev.add_argument("--seed", type=int, default=0, help="episode i is seeded seed + i")
    ev.add_argument("--vectorization", choices=("async", "sync"), default="sync")
    ev.add_argument("--target-return", type=float, default=None, help="DT / RTG checkpoints")
    ev.add_argument("--name", default=None, help="method name in results.json (default: folder)")
    ev.add_argument("--out", default=None, metavar="PATH", help="write results.json here")
    ev.add_argument("--quiet", action="store_true", help="no progress bar")
    ev.set_defaults(func=cmd_evaluate)

    tb = sub.add_parser("table", help="markdown comparison table of results.json files")
    tb.add_argument("results", nargs="+", metavar="[NAME=]RESULTS_JSON")
    tb.add_argument("--scratch", default="scratch", help="method the improvement is relative to")
    tb.add_argument("--task", default=None, help="only this task")
    tb.add_argument("--out", default=None, metavar="PATH", help="also write the table here")
    tb.set_defaults(func=cmd_table)


# -- commands ----------------------------------------------------------------------------


def _pretrain(args, method: str, options=None) -> int:
    from smart_agents.pretrain import pretrain, pretrain_config_from_args

    cfg = pretrain_config_from_args(args, method, options)
    return run_to_checkpoint(lambda: pretrain(cfg, resume=args.resume, command=command_line()))


def cmd_dt_pretrain(args) -> int:
    return _pretrain(args, "dt")


def cmd_dt_finetune(args) -> int:
    from smart_agents.baselines.dt import finetune_dt
    from smart_agents.finetune import recipe_train_config

    return run_to_checkpoint(
        lambda: finetune_dt(
            None if args.scratch else args.checkpoint,
            args.dataset,
            recipe_train_config(args),
            eval_episodes=args.episodes,
            eval_envs=args.num_envs,
            eval_seed=args.eval_seed,
            model_preset=args.preset,
            model_overrides=parse_overrides(args.model, "--model"),
            context_len=args.context_len,
            augment_shift=args.augment_shift,
            body_lr_scale=args.body_lr_scale,
            resume=args.resume,
            command=command_line(),
        )
    )


def cmd_acl_pretrain(args) -> int:
    from smart_agents.baselines.acl import ACLConfig

    acl = ACLConfig.from_dict(
        {
            **ACLConfig().to_dict(),
            "mask_fraction": args.mask_fraction,
            "temperature": args.temperature,
            **parse_overrides(args.acl, "--acl"),
        }
    )
    return _pretrain(args, "acl", acl)


def cmd_sb3(args) -> int:
    from smart_agents.baselines.sb3 import (
        POLICY_DIR,
        load_sb3_policy,
        steps_in_dataset,
        train_sb3,
    )

    steps = args.steps if args.steps is not None else steps_in_dataset(args.dataset)
    train_sb3(
        args.algo,
        args.task,
        steps,
        seed=args.seed,
        out_dir=args.out,
        image_size=args.image_size,
        preset=args.preset,
        buffer_size=args.buffer_size,
        algo_kwargs=parse_overrides(args.algo_kwarg, "--algo-kwarg"),
        device=args.device,
        progress_bar=not args.quiet,
        resume=args.resume,
    )
    folder = Path(args.out) / POLICY_DIR
    print(f"policy: {folder}")
    if args.episodes > 0:
        _evaluate_and_report(
            load_sb3_policy(folder),
            f"sb3-{args.algo}",
            args.task,
            args.episodes,
            args.num_envs,
            args.seed,
            "sync",
            Path(args.out) / "results.json",
            folder,
            progress=not args.quiet,
        )
    return 0


def load_any_policy(
    folder: str,
    task: str | None = None,
    target_return: float | None = None,
    precision: str | None = None,
):
    """A DT, SB3 or Control Transformer folder as a policy :func:`evaluate` can drive, a
    transformer's run in ``precision`` (None: its class's default; SB3 runs in fp32)."""
    from smart_agents.baselines.common import DT_FORMAT, SB3_FORMAT, checkpoint_format

    kwargs = {} if precision is None else {"precision": precision}

    fmt = checkpoint_format(folder) if Path(folder).is_dir() else None
    if fmt == DT_FORMAT:
        from smart_agents.baselines import dt

        return dt.DTPolicy.from_pretrained(folder, task=task, target_return=target_return, **kwargs)
    if fmt == SB3_FORMAT:
        from smart_agents.baselines import sb3

        return sb3.load_sb3_policy(folder)
    from smart_agents.policy import SMARTPolicy

    return SMARTPolicy.from_pretrained(folder, task=task, target_return=target_return, **kwargs)


def _evaluate_and_report(
    policy, name, task, episodes, num_envs, seed, vectorization, out, folder, progress=False
) -> None:
    from smart_agents.evaluate import evaluate, write_results_json

    result = evaluate(policy, task, episodes, num_envs, seed, vectorization, progress=progress)
    if out is not None:
        write_results_json(out, {name: result}, checkpoint=str(folder))
        print(f"results: {out}")
    score = result.normalized_score
    print(
        f"{name} on {result.task}: return {result.mean:.1f} ± {result.std:.1f} over "
        f"{result.n_episodes} episodes"
        + ("" if score is None else f", normalized score {score:.3f}")
    )


def cmd_evaluate(args) -> int:
    policy = load_any_policy(args.folder, args.task, args.target_return)
    _evaluate_and_report(
        policy,
        args.name or args.folder,
        args.task,
        args.episodes,
        args.num_envs,
        args.seed,
        args.vectorization,
        args.out,
        args.folder,
        progress=not args.quiet,
    )
    return 0


def cmd_table(args) -> int:
    from smart_agents.baselines.table import comparison_table

    sources = []
    for item in args.results:
        name, sep, path = item.partition("=")
        sources.append((name, path) if sep and not Path(item).exists() else item)
    table = comparison_table(sources, scratch=args.scratch, task=args.task)
    print(table)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(table + "\n")
    return 0


__all__ = ["add_baseline", "load_any_policy"]
