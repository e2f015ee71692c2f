"""Resolving checkpoints: local folders, the zoo registry (with sha256 checks), the Hub cache."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from checkpoint_helpers import IMAGE_SIZE, tiny_model, write_checkpoint

from smart_agents import hub, resources, zoo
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
