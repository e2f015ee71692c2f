"""Atomic writes, folder swaps, sha256, JSON read back and JSON differences: never a
half-written file or folder, one digest for one or several files, a bad record named by its
file, every differing field named."""

import hashlib
import re

import pytest

from smart_agents.files import (
    TMP_PREFIX,
    atomic_write,
    atomic_write_json,
    exclusive_lock,
    json_differences,
    last_replaced,
    read_json_object,
    replace_dir,
    sha256_file,
)


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path):
    path = atomic_write_json(tmp_path / "a.json", {"v": 1})
    assert path.read_text() == '{\n  "v": 1\n}\n'

    def half_written(tmp):
        with open(tmp, "w") as f:
            f.write('{"v": ')
        raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        atomic_write(path, half_written, durable=True)
    assert path.read_text() == '{\n  "v": 1\n}\n'
    assert [p.name for p in tmp_path.iterdir()] == ["a.json"]
    atomic_write_json(path, {"v": 2}, indent=1, durable=True)
    assert path.read_text() == '{\n "v": 2\n}\n'
    assert not any(p.name.startswith(TMP_PREFIX) for p in tmp_path.iterdir())


def test_sha256_of_one_file_and_of_files_in_order(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    a.write_bytes(b"x" * 5_000_001)  # more than one read block
    b.write_bytes(b"yz")
    assert sha256_file(a) == hashlib.sha256(a.read_bytes()).hexdigest()
    assert sha256_file(a, b) == hashlib.sha256(a.read_bytes() + b"yz").hexdigest()
    assert sha256_file(b, a) != sha256_file(a, b)


def test_an_exclusive_lock_is_held_once_and_released_after_the_block(tmp_path):
    lock = tmp_path / "sub" / "cell.lock"
    with exclusive_lock(lock) as first:
        with exclusive_lock(lock, wait=False) as second:
            assert first and not second
    with exclusive_lock(lock, wait=False) as again:
        assert again


def test_a_lock_held_by_another_process_is_refused_and_freed_when_that_process_dies(tmp_path):
    import subprocess
    import sys

    lock = tmp_path / "cell.lock"
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import sys, time\n"
            "from smart_agents.files import exclusive_lock\n"
            f"with exclusive_lock({str(lock)!r}):\n"
            "    print('held', flush=True)\n"
            "    time.sleep(60)\n",
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert holder.stdout.readline().strip() == "held"
        with exclusive_lock(lock, wait=False) as mine:
            assert not mine
    finally:
        holder.kill()
        holder.wait()
    with exclusive_lock(lock, wait=False) as mine:  # the OS dropped the dead holder's lock
        assert mine


def test_an_atomic_write_gets_the_mode_a_plain_write_gets(tmp_path):
    from smart_agents.files import atomic_write_text

    (tmp_path / "plain.txt").write_text("x")
    atomic_write_text(tmp_path / "atomic.txt", "x")
    mode = (tmp_path / "plain.txt").stat().st_mode & 0o777
    assert (tmp_path / "atomic.txt").stat().st_mode & 0o777 == mode  # not mkstemp's 0600


def test_json_differences_name_every_differing_leaf_by_its_path():
    saved = {"n_layer": 2, "render": {"size": 84, "preset": "fast"}, "seeds": [0, 1], "k": (1, 2)}
    now = {"n_layer": 1, "render": {"size": 84, "preset": "paper"}, "seeds": [0, 2, 3], "k": [1, 2]}
    assert json_differences(saved, now) == {
        "n_layer": (2, 1),
        "render.preset": ("fast", "paper"),
        "seeds": ([0, 1], [0, 2, 3]),  # lists of another length differ as a whole
    }
    assert json_differences({"a": 1}, {"b": 1}, "meta") == {
        "meta.a": (1, None),
        "meta.b": (None, 1),
    }
    assert json_differences(saved, dict(saved)) == {}


def test_a_folder_swap_killed_half_way_leaves_the_old_folder_as_the_last_whole_one(tmp_path):
    final = tmp_path / "resume"
    assert last_replaced(final, "state.json") is None
    for version in ("1", "2"):
        tmp = tmp_path / f"tmp{version}"
        tmp.mkdir()
        (tmp / "state.json").write_text(version)
        replace_dir(tmp, final)
    assert last_replaced(final, "state.json") == final
    assert (final / "state.json").read_text() == "2" and not (tmp_path / "resume.old").exists()
    final.rename(tmp_path / "resume.old")  # killed between replace_dir's two renames
    assert last_replaced(final, "state.json") == tmp_path / "resume.old"


class _RecordError(ValueError):
    pass


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("", "not valid JSON"),
        ('{"a": 1', r"not valid JSON \(.*line 1\)"),
        ("[1, 2]", "must hold a JSON object"),
    ],
)
def test_a_record_that_is_not_a_json_object_raises_the_callers_error_naming_its_file(
    tmp_path, text, message
):
    path = tmp_path / "cell.json"
    path.write_text(text)
    with pytest.raises(_RecordError, match=f"^{re.escape(str(path))}: {message}.*: run it again$"):
        read_json_object(path, _RecordError, ": run it again")
    path.write_text('{"a": [1, 2]}')
    assert read_json_object(path, _RecordError) == {"a": [1, 2]}
