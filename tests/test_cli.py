"""The command line: the version, the zoo, the recipe's defaults, one flag name per concept, and
every user mistake as exit 2 with one or two lines naming it (``--debug``: the traceback)."""

import argparse
import dataclasses
import importlib.metadata
import json

import pytest
from checkpoint_helpers import write_checkpoint

from smart_agents import cli, zoo
from smart_agents.finetune import Recipe, recipe_train_config


@pytest.fixture(scope="module")
def parser():
    return cli.build_parser()


def subparser(parser, *names):
    for name in names:
        (action,) = (a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
        parser = action.choices[name]
    return parser


def fails(capsys, argv, *expected):
    """Run ``argv``: exit 2, one or two lines on stderr holding ``expected``, no traceback."""
    try:
        code = cli.main(argv)
    except SystemExit as exc:  # a value argparse's types refuse
        code = exc.code
    err = capsys.readouterr().err
    assert code == 2, err
    assert "Traceback" not in err and 1 <= len(err.strip().splitlines()) <= 2, err
    for text in expected:
        assert text in err, err
    return err


def test_version_is_the_installed_distributions(capsys):
    with pytest.raises(SystemExit) as info:
        cli.main(["--version"])
    assert info.value.code == 0
    assert capsys.readouterr().out.strip() == (
        f"smart-agents {importlib.metadata.version('smart-agents')}"
    )


def test_finetune_defaults_are_the_recipe(parser):
    args = parser.parse_args(["finetune", "cartpole-balance", "data", "--out", "o"])
    recipe = Recipe()
    from_flags = {
        "steps": args.steps,
        "batch_size": args.batch_size,
        "lr": args.lr,
        "body_lr_scale": args.body_lr_scale,
        "augment_shift": args.augment_shift,
        "holdout": args.holdout,
        "val_every": args.val_every,
        "early_stop_patience": args.early_stop_patience,
        "keep": "best-val" if args.restore_best_val else "last",
        "rtg_layers": args.rtg_layers,
        "episodes": args.episodes,
    }
    assert from_flags == {k: v for k, v in dataclasses.asdict(recipe).items() if k != "overrides"}
    assert recipe_train_config(args) == recipe.train_config(out_dir="o")
    assert (recipe.steps, recipe.batch_size, recipe.lr, recipe.augment_shift) == (1000, 32, 1e-3, 4)
    # --steps is in all, whatever the number of epochs (evaluations).
    args = parser.parse_args(["finetune", "cartpole-balance", "d", "--out", "o", "--epochs", "4"])
    train = recipe_train_config(args)
    assert (train.epochs, train.steps_per_epoch) == (4, 250)
    # DT finetunes with the same recipe.
    args = parser.parse_args(["baseline", "dt-finetune", "d", "--scratch", "--out", "o"])
    assert recipe_train_config(args) == recipe.train_config(out_dir="o")
    assert (args.augment_shift, args.body_lr_scale) == (recipe.augment_shift, recipe.body_lr_scale)


def test_help_shows_every_default(parser):
    finetune = subparser(parser, "finetune")
    text = finetune.format_help()
    for shown in ("default: 1000", "default: 32", "default: 0.001", "default: 4", "default: last"):
        assert shown in text
    for action in finetune._actions:
        if not action.option_strings or action.help == argparse.SUPPRESS:
            continue  # positionals, hidden aliases
        if action.nargs == 0 or action.dest in ("out_dir", "help", "checkpoint"):
            continue  # switches; a required flag; a None default the help explains
        assert "default" in (action.help or ""), action.option_strings


def test_old_flag_names_still_work_with_a_warning(parser, capsys):
    base = ["finetune", "cartpole-balance", "d", "--out", "o"]
    args = parser.parse_args([*base, "--eval-episodes", "3", "--eval-envs", "2"])
    assert (args.episodes, args.num_envs) == (3, 2)
    assert parser.parse_args([*base, "--keep", "best-val"]).restore_best_val is True
    assert parser.parse_args([*base, "--restore-best-val"]).restore_best_val is True
    assert parser.parse_args([*base, "--no-restore-best-val"]).restore_best_val is False
    assert parser.parse_args(["pretrain", "d", "--out", "o", "--keep", "best-val"]).restore_best_val
    collect = ["collect", "cartpole-balance", "--kind", "random", "--out", "d"]
    assert parser.parse_args([*collect, "--render-workers", "3"]).workers == 3
    err = capsys.readouterr().err
    for old, new in [
        ("--eval-episodes", "--episodes"),
        ("--eval-envs", "--num-envs"),
        ("--restore-best-val", "--keep"),
        ("--render-workers", "--workers"),
    ]:
        assert f"{old} is deprecated and goes in the next release: use {new}" in err
    help_text = subparser(parser, "finetune").format_help()
    assert "--eval-episodes" not in help_text and "--restore-best-val" not in help_text
    with pytest.raises(SystemExit):
        parser.parse_args([*base, "--keep", "best"])


def test_a_value_is_refused_where_it_enters(capsys):
    finetune = ["finetune", "cartpole-balance", "d", "--out", "o"]
    fails(capsys, [*finetune, "--lr", "inf"], "argument --lr: must be a finite number > 0")
    fails(capsys, [*finetune, "--lr", "0"], "--lr")
    fails(capsys, [*finetune, "--steps", "0"], "argument --steps: must be an integer >= 1")
    fails(capsys, [*finetune, "--target-return", "nan"], "--target-return", "finite")
    fails(capsys, ["finetune", "walker-fly", "d", "--out", "o"], "unknown task 'walker-fly'")
    fails(capsys, ["evaluate", "x", "--task", "walker-fly"], "argument --task: unknown task")
    fails(capsys, ["zoo", "info", "no-such-name"], "no zoo checkpoint named 'no-such-name'")
    # --jobs 0 would find no worker to run a cell: refused before the grid is read
    fails(capsys, ["paper-table", "--jobs", "0"], "argument --jobs: must be an integer >= 1")
    # a seed outside the grid would train a cell the report never shows
    fails(capsys, ["paper-table", "--seeds", "7"], "argument --seeds: invalid choice: 7")
    fails(capsys, ["online", "--choose-features", "--task", "nope"], "--task: unknown task")
    fails(capsys, [*finetune, "--steps", "1000", "--epochs", "3"], "--steps 1000", "--epochs 3")


def test_missing_inputs_exit_2_naming_the_file(capsys, tmp_path):
    missing = str(tmp_path / "nowhere")
    fails(capsys, ["evaluate", missing], f"no checkpoint folder at {missing}")
    fails(capsys, ["datasets", "info", missing], missing, "smart-agents collect")
    out = str(tmp_path / "run")
    fails(capsys, ["finetune", "cartpole-balance", missing, "--out", out], missing)
    # The real constraint: at least one episode of the task.
    collect = ["collect", "cartpole-balance", "--kind", "random", "--out", str(tmp_path / "d")]
    fails(capsys, [*collect, "--steps", "100"], "less than one episode", "--steps 250")


def test_truncated_json_files_are_named(capsys, tmp_path):
    folder = write_checkpoint(tmp_path / "ckpt")
    config = folder / "config.json"
    config.write_text(config.read_text()[:40])
    fails(capsys, ["evaluate", str(folder)], str(config), "not valid JSON")
    dataset = tmp_path / "dataset"
    dataset.mkdir()
    (dataset / "meta.json").write_text('{"format": "smart-agents-dat')
    fails(capsys, ["datasets", "info", str(dataset)], str(dataset / "meta.json"), "unreadable")


def test_debug_shows_the_traceback(tmp_path):
    from smart_agents.data.store import DatasetError

    with pytest.raises(DatasetError, match="no such folder"):
        cli.main(["--debug", "datasets", "info", str(tmp_path / "nowhere")])


def test_a_bug_is_not_dressed_as_a_user_error():
    assert cli.user_error(ValueError("bad value")) and cli.user_error(FileNotFoundError("x"))
    assert not cli.user_error(TypeError("a bug")) and not cli.user_error(KeyError("k"))
    from smart_agents._gl import RenderingUnavailableError

    assert cli.user_error(RenderingUnavailableError("no GL: install libegl1"))


def test_zoo_list_and_info(capsys, tmp_path):
    root = tmp_path / "zoo"
    write_checkpoint(root / "tiny-pre", policy_head=None)
    write_checkpoint(root / "tiny-bc")
    zoo.register("tiny-pre", root / "tiny-pre", "a pretrained one", zoo_dir=root)
    zoo.register(
        "tiny-bc", root / "tiny-bc", "a policy", base="tiny-pre", task="cartpole-swingup",
        zoo_dir=root,
    )  # fmt: skip
    assert cli.main(["zoo", "list", "--zoo", str(root)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].split() == ["name", "kind", "task", "size", "description"]
    assert lines[1].split()[:4] == ["tiny-bc", "bc", "policy", "cartpole-swingup"]
    assert lines[2].split()[:3] == ["tiny-pre", "pretrained", "cartpole-swingup"]
    assert cli.main(["zoo", "list", "--zoo", str(root), "--json"]) == 0
    (bc, pre) = json.loads(capsys.readouterr().out)
    assert (bc["base"], pre["policies"]) == ("tiny-pre", ["cartpole-swingup"])
    assert cli.main(["zoo", "info", "tiny-pre", "--zoo", str(root)]) == 0
    info = capsys.readouterr().out
    assert (
        'SMARTPolicy.from_pretrained("tiny-pre", task=TASK)' in info and "cartpole-swingup" in info
    )


def test_evaluate_shows_episodes_done(capsys, tmp_path):
    folder = write_checkpoint(tmp_path / "ckpt")
    argv = ["evaluate", str(folder), "--episodes", "2", "--max-episode-steps", "3", "--json"]
    assert cli.main([*argv, "--precision", "fp32"]) == 0
    captured = capsys.readouterr()
    assert "2/2" in captured.err and "episode" in captured.err
    assert json.loads(captured.out.splitlines()[-1])["lengths"] == [3, 3]
    assert cli.main([*argv, "--quiet"]) == 0
    assert "2/2" not in capsys.readouterr().err


def test_a_command_records_the_commit_it_started_from(capsys):
    from smart_agents import provenance

    provenance.commit.cache_clear()
    assert cli.main(["zoo", "list"]) == 0
    # Read when the command starts: a results file written hours later by the same process
    # names the code it loaded, whatever HEAD is by then.
    assert provenance.commit.cache_info().currsize == 1
    assert provenance.commit() == provenance.commit.__wrapped__()
