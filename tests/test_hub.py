"""Resolving checkpoints: local folders, the zoo registry (with sha256 checks), the Hub cache."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from checkpoint_helpers import IMAGE_SIZE, tiny_model, write_checkpoint

from smart_agents import cards, hub, resources, zoo
from smart_agents.catalog import PAPER_TASKS
from smart_agents.checkpoint import model_card
from smart_agents.hub import CheckpointNotFoundError
from smart_agents.policy import SMARTPolicy
from smart_agents.zoo import ZooError, ZooIntegrityError

REVISION = "0123456789abcdef0123456789abcdef01234567"


@pytest.fixture
def zoo_dir(tmp_path, monkeypatch):
    """A zoo with one local checkpoint, named by $SMART_AGENTS_ZOO."""
    root = tmp_path / "zoo"
    write_checkpoint(root / "tiny-bc")
    zoo.register("tiny-bc", root / "tiny-bc", "a tiny BC checkpoint", zoo_dir=root)
    monkeypatch.setenv("SMART_AGENTS_ZOO", str(root))
    return root


def hub_cache(cache_dir, repo_id, source):
    """Lay a checkpoint out as huggingface_hub's cache does: blobs, a snapshot, refs/main."""
    repo = cache_dir / f"models--{repo_id.replace('/', '--')}"
    snapshot = repo / "snapshots" / REVISION
    snapshot.mkdir(parents=True)
    (repo / "blobs").mkdir()
    for f in source.iterdir():
        blob = repo / "blobs" / zoo.sha256_file(f)
        shutil.copyfile(f, blob)
        (snapshot / f.name).symlink_to(f"../../blobs/{blob.name}")
    (repo / "refs").mkdir()
    (repo / "refs" / "main").write_text(REVISION)
    return snapshot


def test_registry_lists_entries(zoo_dir):
    (entry,) = zoo.list()
    assert entry.name == "tiny-bc" and entry.path == "tiny-bc" and entry.description
    weights = zoo_dir / "tiny-bc" / "model.safetensors"
    assert entry.size == weights.stat().st_size and entry.sha256 == zoo.sha256_file(weights)
    assert zoo.names() == ["tiny-bc"]
    table = zoo.format_table()
    assert "tiny-bc" in table and entry.sha256[:12] in table
    text = (zoo_dir / "registry.toml").read_text()
    assert "[checkpoints.tiny-bc]" in text and f'sha256 = "{entry.sha256}"' in text


def test_the_package_registry_parses():
    root = resources.zoo_dir()
    assert (root / "registry.toml").is_file()
    for entry in zoo.entries(root):
        if entry.path is not None:
            assert (root / entry.path / "config.json").is_file(), entry.name


def test_from_pretrained_by_zoo_name_and_folder(zoo_dir):
    by_name = SMARTPolicy.from_pretrained("tiny-bc", precision="fp32")
    by_path = SMARTPolicy.from_pretrained(zoo_dir / "tiny-bc", precision="fp32")
    obs = np.random.default_rng(0).integers(0, 256, (IMAGE_SIZE, IMAGE_SIZE, 3), dtype=np.uint8)
    np.testing.assert_array_equal(by_name.predict(obs)[0], by_path.predict(obs)[0])
    assert by_name.source == "tiny-bc"


def test_zoo_weights_must_match_their_hash(zoo_dir):
    weights = zoo_dir / "tiny-bc" / "model.safetensors"
    data = bytearray(weights.read_bytes())
    data[-1] ^= 0xFF  # same size, different bytes
    weights.write_bytes(bytes(data))
    with pytest.raises(
        ZooIntegrityError, match="sha256 of .*model.safetensors is [0-9a-f]{64}.*expects"
    ):
        SMARTPolicy.from_pretrained("tiny-bc")
    weights.write_bytes(bytes(data[:-10]))
    with pytest.raises(ZooIntegrityError, match="has .* bytes, the registry expects"):
        hub.resolve("tiny-bc")


def test_unknown_names_list_the_zoo(zoo_dir, monkeypatch, tmp_path):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    with pytest.raises(
        CheckpointNotFoundError, match="not in the local Hub cache.*zoo names: tiny-bc"
    ):
        SMARTPolicy.from_pretrained("org/missing", cache_dir=tmp_path / "cache")
    with pytest.raises(
        CheckpointNotFoundError, match="not a valid Hugging Face Hub repo id.*tiny-bc"
    ):
        hub.resolve("bad id!", cache_dir=tmp_path / "cache")
    with pytest.raises(
        CheckpointNotFoundError, match="no checkpoint folder at .*zoo names: tiny-bc"
    ):
        hub.resolve(str(tmp_path / "nowhere"))
    (tmp_path / "file").write_text("x")
    with pytest.raises(CheckpointNotFoundError, match="is a file"):
        hub.resolve(tmp_path / "file")


def test_offline_hub_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    source = write_checkpoint(tmp_path / "src", policy_head="rtg")
    cache = tmp_path / "cache"
    snapshot = hub_cache(cache, "org/tiny-rtg", source)
    assert hub.resolve("org/tiny-rtg", cache_dir=cache) == snapshot
    policy = SMARTPolicy.from_pretrained("org/tiny-rtg", cache_dir=cache)
    assert policy.policy_head == "rtg" and policy.source == "org/tiny-rtg"
    with pytest.raises(CheckpointNotFoundError, match="no revision|not in the local Hub cache"):
        hub.resolve("org/tiny-rtg", cache_dir=cache, revision="v2")


def test_local_files_only_without_offline_env(tmp_path, monkeypatch):
    monkeypatch.delenv("HF_HUB_OFFLINE", raising=False)
    monkeypatch.setattr("huggingface_hub.constants.HF_HUB_OFFLINE", False)
    source = write_checkpoint(tmp_path / "src")
    cache = tmp_path / "cache"
    hub_cache(cache, "org/tiny", source)
    assert not hub.hub_offline()
    assert hub.resolve("org/tiny", cache_dir=cache, local_files_only=True).is_dir()


def test_zoo_entry_on_the_hub_is_verified(tmp_path, monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    source = write_checkpoint(tmp_path / "src")
    cache = tmp_path / "cache"
    hub_cache(cache, "org/tiny", source)
    root = tmp_path / "zoo"
    root.mkdir()
    zoo.register("hubbed", source, "on the Hub", repo_id="org/tiny", zoo_dir=root)
    assert zoo.get("hubbed", root).source == "hub:org/tiny"
    assert SMARTPolicy.from_pretrained("hubbed", cache_dir=cache, zoo_dir=root).task
    text = (root / "registry.toml").read_text().replace(zoo.get("hubbed", root).sha256, "0" * 64)
    (root / "registry.toml").write_text(text)
    with pytest.raises(ZooIntegrityError, match="expects 0{64}"):
        hub.resolve("hubbed", cache_dir=cache, zoo_dir=root)


@pytest.mark.parametrize(
    "body, match",
    [
        ("[checkpoints.a]\ndescription = 'x'\nsize = 1\npath = 'a'\n", "missing field 'sha256'"),
        (
            f"[checkpoints.a]\ndescription = 'x'\nsha256 = '{'a' * 64}'\nsize = 1\n",
            "exactly one of",
        ),
        (
            f"[checkpoints.a]\ndescription = 'x'\nsha256 = '{'a' * 64}'\nsize = '1'\npath = 'a'\n",
            "'size' must be int",
        ),
        (
            "[checkpoints.a]\ndescription = 'x'\nsha256 = 'abc'\nsize = 1\npath = 'a'\n",
            "64 lowercase hex",
        ),
        (
            f"[checkpoints.a]\ndescription = 'x'\nsha256 = '{'a' * 64}'\nsize = 1\npath = 'a'\nurl = 'u'\n",
            r"unknown field\(s\) \['url'\]",
        ),
        ("[checkpoints.a\n", "not valid TOML"),
        ("[models.a]\n", "unknown top-level"),
    ],
)
def test_malformed_registry(tmp_path, body, match):
    (tmp_path / "registry.toml").write_text(body)
    with pytest.raises(ZooError, match=match):
        zoo.load_registry(tmp_path)


def test_empty_zoo_and_unknown_zoo_name(tmp_path):
    assert zoo.list(tmp_path) == []
    assert zoo.format_table([]) == "(the zoo is empty)"
    with pytest.raises(ZooError, match="no zoo checkpoint named 'x'.*empty"):
        zoo.get("x", tmp_path)
    outside = write_checkpoint(tmp_path / "outside")
    with pytest.raises(ZooError, match="not inside the zoo folder"):
        zoo.register("x", outside, "d", zoo_dir=tmp_path / "zoo")


@pytest.fixture
def zoo_with_a_finetuned_policy(tmp_path, monkeypatch):
    """A zoo holding a pretrained-only checkpoint and a BC policy finetuned from it."""
    root = tmp_path / "zoo"
    write_checkpoint(root / "tiny-pre", policy_head=None)
    write_checkpoint(root / "tiny-pre-bc", seed=1)
    zoo.register("tiny-pre", root / "tiny-pre", "pretrained only", zoo_dir=root)
    zoo.register(
        "tiny-pre-bc",
        root / "tiny-pre-bc",
        "tiny-pre finetuned with BC",
        base="tiny-pre",
        task="smart_agents/cartpole-swingup-v0",  # an env id is recorded as the catalog name
        zoo_dir=root,
    )
    monkeypatch.setenv("SMART_AGENTS_ZOO", str(root))
    return root


def test_a_task_binds_the_zoo_policy_finetuned_from_a_checkpoint(zoo_with_a_finetuned_policy):
    root = zoo_with_a_finetuned_policy
    entry = zoo.get("tiny-pre-bc")
    assert (entry.base, entry.task) == ("tiny-pre", "cartpole-swingup")
    text = (root / "registry.toml").read_text()
    assert 'base = "tiny-pre"' in text and 'task = "cartpole-swingup"' in text
    assert zoo.finetuned_from("tiny-pre") == {"cartpole-swingup": entry}

    bound = SMARTPolicy.from_pretrained("tiny-pre", task="cartpole-swingup", precision="fp32")
    assert bound.source == "tiny-pre-bc" and "tiny-pre-bc" in repr(bound)
    assert bound.policy_head == "bc" and bound.task == "cartpole-swingup"
    direct = SMARTPolicy.from_pretrained("tiny-pre-bc", precision="fp32")
    obs = np.random.default_rng(0).integers(0, 256, (IMAGE_SIZE, IMAGE_SIZE, 3), dtype=np.uint8)
    np.testing.assert_array_equal(bound.predict(obs)[0], direct.predict(obs)[0])

    # No zoo policy for that task, or a folder rather than a zoo name: the checkpoint itself.
    unbound = SMARTPolicy.from_pretrained("tiny-pre", task="cartpole-balance")
    assert unbound.source == "tiny-pre" and unbound.policy_head is None
    folder = SMARTPolicy.from_pretrained(root / "tiny-pre", task="cartpole-swingup")
    assert folder.policy_head is None


def test_a_pretrained_checkpoint_says_which_zoo_policies_act(zoo_with_a_finetuned_policy):
    policy = SMARTPolicy.from_pretrained("tiny-pre")
    obs = np.zeros((IMAGE_SIZE, IMAGE_SIZE, 3), np.uint8)
    with pytest.raises(RuntimeError, match="no policy head") as info:
        policy.predict(obs)
    message = str(info.value)
    assert "smart-agents finetune cartpole-swingup DATASET --checkpoint tiny-pre" in message
    assert 'from_pretrained("tiny-pre", task="cartpole-swingup")' in message


def test_registry_base_and_task_are_checked(tmp_path):
    root = tmp_path / "zoo"
    write_checkpoint(root / "a")
    with pytest.raises(ZooError, match="base 'missing' is not a zoo name"):
        zoo.register("a", root / "a", "d", base="missing", task="cartpole-swingup", zoo_dir=root)
    sha = "a" * 64
    for body, match in [
        (
            f"[checkpoints.a]\ndescription='x'\nsha256='{sha}'\nsize=1\npath='a'\nbase='b'\n",
            "'task'",
        ),
        (
            f"[checkpoints.a]\ndescription='x'\nsha256='{sha}'\nsize=1\npath='a'\ntask='walker-fly'\n",
            "unknown task",
        ),
        (
            f"[checkpoints.a]\ndescription='x'\nsha256='{sha}'\nsize=1\npath='a'\nbase='b'\n"
            "task='walker-walk'\n",
            "'base' names 'b'",
        ),
    ]:
        (tmp_path / "registry.toml").write_text(body)
        with pytest.raises(ZooError, match=match):
            zoo.load_registry(tmp_path)


def test_the_package_zoo_binds_smart_exploratory_to_its_cartpole_policy():
    entry = zoo.policy_for("smart-exploratory", "cartpole-balance", resources.zoo_dir())
    assert entry is not None and entry.name == "smart-exploratory-bc-cartpole-balance"


@pytest.mark.parametrize(
    "name, data", [("smart-exploratory", "exploratory"), ("smart-random", "random")]
)
def test_the_package_zoo_holds_both_pretrained_checkpoints_of_one_recipe(name, data):
    from smart_agents.catalog import PAPER_PRETRAIN_TASKS
    from smart_agents.pretrain import RECIPE_PRESET, RECIPE_STEPS

    policy = SMARTPolicy.from_pretrained(name)  # offline, its sha256 checked
    assert policy.model.config.policy_head is None and sorted(policy.meta.tasks) == sorted(
        PAPER_PRETRAIN_TASKS
    )
    training = json.loads((resources.zoo_dir() / name / "config.json").read_text())["training"]
    assert training["finished"] and training["steps"] == RECIPE_STEPS
    assert training["model_preset"] == RECIPE_PRESET
    assert all(Path(d).parts[1] == data for d in training["datasets"])


def test_a_registered_description_keeps_its_unicode_readable_and_round_trips(zoo_dir):
    text = 'return 288.7 ± 37.6, "quoted"\tand → on'
    zoo.register("tiny-bc", zoo_dir / "tiny-bc", text, zoo_dir=zoo_dir)
    raw = (zoo_dir / "registry.toml").read_text(encoding="utf-8")
    assert "288.7 ± 37.6" in raw and "\\u00b1" not in raw
    assert zoo.load_registry(zoo_dir)["tiny-bc"].description == text


def test_build_zoo_keeps_a_published_checkpoint_and_redoes_an_unfinished_one(tmp_path):
    """Rerunning ``build_zoo.py --stages pretrain`` must not retrain (or overwrite the card of)
    the zoo's finished checkpoint, on a machine without its training state."""
    import importlib.util

    from smart_agents.pretrain import RECIPE_STEPS
    from smart_agents.resources import zoo_dir

    path = Path(__file__).resolve().parents[1] / "examples" / "build_zoo.py"
    spec = importlib.util.spec_from_file_location("build_zoo", path)
    build_zoo = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(build_zoo)
    assert build_zoo.published(zoo_dir() / "smart-exploratory", RECIPE_STEPS)
    assert not build_zoo.published(zoo_dir() / "smart-exploratory", RECIPE_STEPS * 2)
    config = {"training": {"steps": RECIPE_STEPS, "finished": False}}
    (tmp_path / "config.json").write_text(json.dumps(config))
    assert not build_zoo.published(tmp_path, RECIPE_STEPS)
    assert not build_zoo.published(tmp_path / "absent", RECIPE_STEPS)


def _register_copies(root: Path, first: int, count: int) -> None:
    for i in range(first, first + count):
        zoo.register(f"copy-{i}", root / "tiny-bc", f"copy {i}", zoo_dir=root)


def test_processes_registering_at_once_keep_every_entry(zoo_dir):
    """A grid's processes publish their policies whenever their cells finish."""
    import multiprocessing

    context = multiprocessing.get_context("spawn")
    procs = [context.Process(target=_register_copies, args=(zoo_dir, 20 * k, 20)) for k in range(2)]
    for p in procs:
        p.start()
    for p in procs:
        p.join()
        assert p.exitcode == 0
    names = set(zoo.load_registry(zoo_dir))
    assert {f"copy-{i}" for i in range(40)} <= names and "tiny-bc" in names


def test_a_body_cards_finetuning_example_uses_its_own_task_when_it_has_one():
    _, single = tiny_model(tasks=("cartpole-swingup",), policy_head=None)
    _, mixture = tiny_model(tasks=("cartpole-swingup", "walker-stand"), policy_head=None)
    assert "finetune cartpole-swingup data/demos/cartpole-swingup --checkpoint ct" in model_card(
        single, "ct"
    )
    assert "finetune walker-walk data/demos/walker-walk --checkpoint mix" in model_card(
        mixture, "mix"
    )


@pytest.mark.parametrize("task", PAPER_TASKS)
def test_each_zoo_task_policy_acts_in_its_pixel_env(task):
    """The grid's published policies: each loads by name, offline and hash-checked, and acts in
    its own task's env."""
    import gymnasium as gym

    policy = SMARTPolicy.from_pretrained(f"smart-exploratory-bc-{task}")
    assert policy.meta.tasks == [task] and policy.model.config.policy_head == "bc"
    assert policy.task == task
    env = gym.make(f"smart_agents/{task}-v0")
    obs, _ = env.reset(seed=0)
    for _ in range(3):
        action, _ = policy.predict(obs)
        assert env.action_space.contains(action)
        obs, *_ = env.step(action)
    env.close()
    assert policy.num_envs == 1


# -- Hub-ready: cards with metadata, uploads of the whole folder ---------------------------------

REPO = Path(__file__).resolve().parent.parent
HUB_FIELDS = ("license", "library_name", "pipeline_tag", "tags")


def _zoo_checkpoints():
    return [e for e in zoo.entries(REPO / "zoo") if e.path is not None]


def _results(entry, meta):
    """A finetuned zoo policy's results.json cell (its task, method and seed)."""
    method = f"{meta.training['method']}-{entry.base}"
    path = REPO / "results" / entry.task / method / f"seed{meta.training['seed']}" / "results.json"
    return json.loads(path.read_text())["results"][method]


def _metrics(card):
    return {r.metric_type: r.metric_value for r in card.data.eval_results}


def test_every_zoo_model_card_parses_and_carries_the_hub_fields():
    from huggingface_hub import ModelCard
    from huggingface_hub.repocard import metadata_load

    from smart_agents.checkpoint import read_meta

    entries = _zoo_checkpoints()
    assert len(entries) >= 12
    for entry in entries:
        folder = REPO / "zoo" / entry.path
        card = ModelCard.load(folder / "README.md")
        raw = metadata_load(folder / "README.md")
        assert all(raw.get(k) for k in HUB_FIELDS), entry.name
        assert (card.data.license, card.data.library_name, card.data.pipeline_tag) == (
            "mit",
            "smart-agents",
            "reinforcement-learning",
        )
        assert "reinforcement-learning" in card.data.tags
        assert raw["model-index"][0]["name"] == entry.name
        # every dataset it names has a dataset card in the zoo
        assert card.data.datasets, entry.name
        for name in card.data.datasets:
            assert (REPO / "zoo" / "data" / "cards" / f"{name}.md").is_file(), name
        meta = read_meta(folder)
        if entry.base is None:  # a pretrained body: its downstream results, by task
            assert card.data.base_model is None
            assert {r.dataset_type for r in card.data.eval_results} >= {
                f"smart_agents/{t}-v0" for t in PAPER_TASKS
            }
            continue
        assert card.data.base_model == entry.base
        assert f'from_pretrained("{entry.name}")' in card.text
        measured = _results(entry, meta)
        assert _metrics(card) == {
            "mean_reward": round(measured["mean"], 1),
            "normalized_score": round(measured["normalized_score"], 3),
        }
        assert card.data.eval_results[0].dataset_type == f"smart_agents/{entry.task}-v0"
        assert f"{measured['mean']:.1f}" in card.text  # the card's own measured text agrees


def test_the_zoo_pretrained_bodies_index_the_seed_mean_of_their_downstream_cells():
    from huggingface_hub import ModelCard

    card = ModelCard.load(REPO / "zoo" / "smart-exploratory" / "README.md")
    (result,) = [
        r
        for r in card.data.eval_results
        if r.dataset_type == "smart_agents/walker-walk-v0"
        and "(bc-smart-exploratory)" in r.metric_name
        and r.metric_type == "normalized_score"
    ]
    cells = sorted((REPO / "results" / "walker-walk" / "bc-smart-exploratory").glob("seed*"))
    scores = [
        json.loads((c / "results.json").read_text())["results"]["bc-smart-exploratory"][
            "normalized_score"
        ]
        for c in cells
    ]
    assert len(scores) >= 1 and f"mean of {len(scores)} seeds" in result.metric_name
    assert result.metric_value == round(sum(scores) / len(scores), 3)


def test_every_expert_and_dataset_card_parses_with_its_metadata():
    from huggingface_hub import DatasetCard, ModelCard

    from smart_agents.catalog import COMPARISON_TASKS, PAPER_TASKS

    experts = sorted((REPO / "zoo" / "experts").glob("*/expert.json"))
    # The paper's ten, and the new-domain candidates' tried so far.
    assert set(PAPER_TASKS) <= {p.parent.name for p in experts} <= set(COMPARISON_TASKS)
    for config_path in experts:
        config = json.loads(config_path.read_text())
        card = ModelCard.load(config_path.parent / "README.md")
        assert (card.data.license, card.data.library_name) == ("mit", "smart-agents")
        assert card.data.pipeline_tag == "reinforcement-learning"
        assert _metrics(card)["mean_reward"] == round(config["evaluation"]["return_mean"], 1)
        assert card.data.eval_results[0].dataset_type == f"dm_control/{config['task']}-v0"
    facts = sorted((REPO / "zoo" / "data" / "cards").glob("*.json"))
    assert facts and len(facts) == len(list(facts[0].parent.glob("*.md")))
    for path in facts:
        card = DatasetCard.load(path.with_suffix(".md"))
        data = json.loads(path.read_text())
        assert card.data.license == "mit" and card.data.task_categories == [
            "reinforcement-learning"
        ]
        assert data["task"] in card.data.tags and data["name"] in card.data.pretty_name
        assert f"{data['episodes']:,}" in card.text


def test_the_zoo_cards_are_what_the_one_card_function_writes(tmp_path):
    """Regenerating every card (model, expert, dataset) from its sources changes nothing: the
    committed cards and ``publish``'s come from the same functions."""
    copy = tmp_path / "zoo"
    copy.mkdir()
    shutil.copy(REPO / "zoo" / "registry.toml", copy)
    for entry in _zoo_checkpoints():
        (copy / entry.path).mkdir()
        for name in ("config.json", "README.md"):
            shutil.copy(REPO / "zoo" / entry.path / name, copy / entry.path / name)
    shutil.copytree(REPO / "zoo" / "experts", copy / "experts", ignore=lambda *_: ["*.safetensors"])
    shutil.copytree(REPO / "zoo" / "data" / "cards", copy / "data" / "cards")
    written = cards.refresh_zoo_cards(copy, REPO / "results")
    assert len(written) >= 12 + 10 + 39
    for card in written:
        committed = REPO / "zoo" / card.relative_to(copy)
        assert card.read_text() == committed.read_text(), (
            f"{committed} is stale: regenerate the zoo's cards with "
            "smart_agents.cards.refresh_zoo_cards()"
        )


def test_card_metadata_keeps_the_body_and_needs_measured_results_for_a_model_index(tmp_path):
    from huggingface_hub import ModelCard

    from smart_agents.checkpoint import CardResult, write_card_metadata

    folder = write_checkpoint(tmp_path / "ck")
    (folder / "README.md").write_text("---\nlibrary_name: old\n---\n# mine\n\nkept text\n")
    write_card_metadata(folder, "org/ck")
    card = ModelCard.load(folder / "README.md")
    assert card.data.library_name == "smart-agents" and card.data.eval_results is None
    assert card.text.strip() == "# mine\n\nkept text" and card.content.count("---\n") == 2
    result = CardResult("cartpole-swingup", 437.5, 0.5, episodes=50, std_return=12.0)
    write_card_metadata(folder, "org/ck", base_model="org/body", results=[result])
    card = ModelCard.load(folder / "README.md")
    assert card.data.base_model == "org/body" and card.data.model_name == "org/ck"
    assert _metrics(card) == {"mean_reward": 437.5, "normalized_score": 0.5}
    assert card.text.strip() == "# mine\n\nkept text"


def test_a_finetuned_cards_base_model_and_datasets_come_from_its_training_record(zoo_dir):
    from huggingface_hub import ModelCard

    zoo.register("body", zoo_dir / "tiny-bc", "on the Hub", repo_id="org/body", zoo_dir=zoo_dir)
    _, meta = tiny_model()
    meta.training = {
        "kind": "finetune",
        "init": "pretrained",
        "checkpoint": "body",  # a zoo name whose entry lives on the Hub: its repo id
        "dataset": "data/demos/cartpole-swingup",
        "pretrained": {"datasets": ["data/exploratory/cartpole-swingup-seed1"]},
    }
    card = ModelCard(model_card(meta, "org/tiny"))
    assert card.data.base_model == "org/body"
    meta.training = {**meta.training, "checkpoint": "other/body"}  # a Hub repo id as it is
    assert ModelCard(model_card(meta, "org/tiny")).data.base_model == "other/body"
    # a zoo name held only in a checkout is no Hub model id: the Hub would refuse the card
    meta.training = {**meta.training, "checkpoint": "tiny-bc"}
    assert ModelCard(model_card(meta, "org/tiny")).data.base_model is None
    assert card.data.datasets == [
        "expert-demos-cartpole-swingup",
        "exploratory-seed1-cartpole-swingup",
    ]
    meta.training = {**meta.training, "checkpoint": "/tmp/some/run"}  # a folder is no name
    assert ModelCard(model_card(meta, "org/tiny")).data.base_model is None
    meta.training = {**meta.training, "init": "scratch"}
    assert ModelCard(model_card(meta, "org/tiny")).data.base_model is None


@pytest.fixture
def hub_calls(monkeypatch):
    """huggingface_hub's real HfApi, with its two network calls recorded instead of sent."""
    from huggingface_hub import HfApi, constants
    from huggingface_hub.hf_api import RepoUrl

    calls = {}

    def create_repo(self, repo_id, **kwargs):
        calls["create_repo"] = (repo_id, self.token, kwargs)
        name = repo_id if "/" in repo_id else f"someone/{repo_id}"
        return RepoUrl(f"{constants.ENDPOINT}/{name}", endpoint=constants.ENDPOINT)

    def upload_folder(self, *, repo_id, folder_path, **kwargs):
        calls["upload_folder"] = (repo_id, self.token, kwargs, _folder_files(Path(folder_path)))
        return "commit"

    monkeypatch.setattr(HfApi, "create_repo", create_repo)
    monkeypatch.setattr(HfApi, "upload_folder", upload_folder)
    return calls


def _folder_files(folder: Path) -> dict[str, bytes]:
    return {
        p.relative_to(folder).as_posix(): p.read_bytes() for p in folder.rglob("*") if p.is_file()
    }


def test_push_folder_uploads_the_whole_folder_a_cards_figures_with_it(tmp_path, hub_calls):
    folder = write_checkpoint(tmp_path / "ck")
    (folder / "loss_curves.png").write_bytes(b"\x89PNG figure")
    (folder / "notes").mkdir()
    (folder / "notes" / "val.csv").write_text("step,loss\n1,0.5\n")
    hub.push_folder(folder, "org/ck", token="hf_x", private=True, revision="v1", commit_message="m")
    repo_id, token, kwargs, sent = hub_calls["upload_folder"]
    assert (repo_id, token) == ("org/ck", "hf_x") and sent == _folder_files(folder)
    assert kwargs["revision"] == "v1" and kwargs["commit_message"] == "m"
    assert not kwargs.get("allow_patterns") and not kwargs.get("ignore_patterns")
    assert hub_calls["create_repo"] == ("org/ck", "hf_x", {"private": True, "exist_ok": True})
    hub.push_folder(folder, "ck")  # a bare name: uploaded where the Hub put the repo
    assert hub_calls["upload_folder"][0] == "someone/ck"


def test_save_pretrained_with_push_to_hub_uploads_exactly_the_saved_folder(tmp_path, hub_calls):
    from huggingface_hub import ModelCard

    model, meta = tiny_model()
    policy = SMARTPolicy(model, meta)
    out = tmp_path / "saved"
    folder = policy.save_pretrained(
        out, push_to_hub=True, repo_id="org/tiny", token="hf_y", private=False
    )
    assert folder == out
    repo_id, token, _, sent = hub_calls["upload_folder"]
    assert (repo_id, token) == ("org/tiny", "hf_y") and sent == _folder_files(out)
    assert set(sent) == {"config.json", "model.safetensors", "README.md"}
    card = ModelCard.load(out / "README.md")
    assert card.data.library_name == "smart-agents" and 'from_pretrained("org/tiny")' in card.text
    with pytest.raises(TypeError, match="token without push_to_hub=True"):
        policy.save_pretrained(tmp_path / "again", token="hf_y")


def test_push_to_hub_takes_the_mixins_arguments(hub_calls):
    model, meta = tiny_model()
    out = SMARTPolicy(model, meta).push_to_hub(
        "org/tiny", token="hf_z", private=True, revision="dev", commit_message="first"
    )
    assert out == "commit"
    repo_id, token, kwargs, sent = hub_calls["upload_folder"]
    assert (repo_id, token, kwargs["revision"], kwargs["commit_message"]) == (
        "org/tiny",
        "hf_z",
        "dev",
        "first",
    )
    assert set(sent) == {"config.json", "model.safetensors", "README.md"}
    assert b'from_pretrained("org/tiny")' in sent["README.md"]


def test_from_pretrained_passes_the_hub_arguments_to_the_download(tmp_path, monkeypatch):
    import huggingface_hub

    source = write_checkpoint(tmp_path / "src")
    seen = {}

    def snapshot_download(repo_id, **kwargs):
        seen.update(kwargs, repo_id=repo_id)
        return str(source)

    monkeypatch.delenv("HF_HUB_OFFLINE", raising=False)
    monkeypatch.setattr("huggingface_hub.constants.HF_HUB_OFFLINE", False)
    monkeypatch.setattr(huggingface_hub, "snapshot_download", snapshot_download)
    policy = SMARTPolicy.from_pretrained(
        "org/tiny",
        revision="v2",
        token="hf_t",
        cache_dir=tmp_path / "cache",
        force_download=True,
        local_files_only=False,
    )
    assert policy.source == "org/tiny"
    assert (seen["repo_id"], seen["revision"], seen["token"], seen["force_download"]) == (
        "org/tiny",
        "v2",
        "hf_t",
        True,
    )
    assert seen["cache_dir"] == tmp_path / "cache" and seen["local_files_only"] is False
    SMARTPolicy.from_pretrained("org/tiny", local_files_only=True)
    assert seen["local_files_only"] is True and seen["force_download"] is False


def test_dataset_names_follow_the_zoo_layout():
    assert hub.dataset_name("data/demos/walker-walk") == "expert-demos-walker-walk"
    assert hub.dataset_name("data/replay/hopper-hop/") == "sampled-replay-hopper-hop"
    assert hub.dataset_name("data/exploratory/cheetah-run-seed1") == "exploratory-seed1-cheetah-run"
    assert (
        hub.dataset_name("data/exploratory-single/finger-spin") == "exploratory-single-finger-spin"
    )
    assert hub.dataset_name("/somewhere/my-demos") == "my-demos"


def test_regenerating_cards_without_the_results_folder_is_refused(tmp_path):
    """A missing results folder would drop every card's measured model-index without a word."""
    with pytest.raises(FileNotFoundError, match="no comparison results here"):
        cards.refresh_zoo_cards(REPO / "zoo", tmp_path / "nowhere")
