"""The wheel carries the data folders, so a non-editable install finds the catalog and the zoo."""

import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent


def test_wheel_ships_the_task_catalog_and_the_zoo(tmp_path):
    pytest.importorskip("setuptools")
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            str(REPO),
            "--no-deps",
            "--no-build-isolation",
            "-q",
            "-w",
            str(tmp_path),
        ],
        capture_output=True,
        text=True,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    (wheel,) = tmp_path.glob("smart_agents-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    assert "smart_agents/envs_data/tasks.toml" in names
    assert "smart_agents/zoo_data/registry.toml" in names
    for path in (REPO / "zoo").rglob("*"):
        if (REPO / "zoo" / "data") in path.parents:  # datasets: build_zoo's input, not shipped
            assert f"smart_agents/zoo_data/{path.relative_to(REPO / 'zoo').as_posix()}" not in names
            continue
        if path.is_file() and path.suffix in {".json", ".safetensors", ".toml", ".md"}:
            assert f"smart_agents/zoo_data/{path.relative_to(REPO / 'zoo').as_posix()}" in names
    assert not any(n.startswith(("tests/", "benchmarks/", "examples/")) for n in names)
