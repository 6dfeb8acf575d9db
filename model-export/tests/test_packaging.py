"""The package's declared metadata: every dependency pinned exactly, SUMO declared with the pin setup.sh and
sim-harness use, the console scripts resolving to the entry points, and the lint tools configured."""

from __future__ import annotations

import importlib
import re
import tomllib
from pathlib import Path
from typing import Any

import pytest

from model_export import board
from model_export.serve_client import repo_root

PYPROJECT = Path(__file__).resolve().parents[1] / "pyproject.toml"


@pytest.fixture(scope="module")
def project() -> dict[str, Any]:
    with open(PYPROJECT, "rb") as file:
        document: dict[str, Any] = tomllib.load(file)
    return document


def requirements(project: dict[str, Any]) -> list[str]:
    table = project["project"]
    return [*table["dependencies"], *(r for extra in table["optional-dependencies"].values() for r in extra)]


def test_every_requirement_is_pinned_exactly(project: dict[str, Any]) -> None:
    loose = [r for r in requirements(project) if not re.fullmatch(r"[A-Za-z0-9_.\-]+==[0-9][0-9A-Za-z.]*", r)]
    assert not loose, loose
    assert board.TENSORBOARD_PIN in project["project"]["dependencies"]


def test_sumo_is_declared_with_the_pin_that_setup_and_the_harness_name(project: dict[str, Any]) -> None:
    (sumo,) = project["project"]["optional-dependencies"]["sumo"]
    assert sumo.startswith("eclipse-sumo==")
    setup = (repo_root() / "scripts" / "setup.sh").read_text()
    extras = re.search(r'^EXTRAS="([a-z,]+)"$', setup, re.MULTILINE)
    assert extras is not None and {"sumo", "test", "lint"} <= set(extras.group(1).split(","))
    assert 'model-export[$EXTRAS]' in setup
    assert sumo in (repo_root() / "sumo-traci" / "src" / "launch.rs").read_text()  # the client's install hint
    # What the tests import is in the extras setup.sh installs.
    test_extra = project["project"]["optional-dependencies"]["test"]
    assert any(r.startswith("mo-gymnasium==") for r in test_extra) and any(r.startswith("pytest==") for r in test_extra)


@pytest.mark.parametrize(("script", "target"), [("rsu-train", "model_export.train:main"),
                                                ("rsu-export", "model_export.export:main"),
                                                ("model-export", "model_export.export:main")])
def test_console_scripts_resolve_to_their_mains(project: dict[str, Any], script: str, target: str,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    assert project["project"]["scripts"][script] == target
    module, _, name = target.partition(":")
    main = getattr(importlib.import_module(module), name)
    with pytest.raises(SystemExit) as exited:
        main(["--help"])
    assert exited.value.code == 0 and "usage:" in capsys.readouterr().out


def test_no_invented_project_urls_and_the_linters_are_configured(project: dict[str, Any]) -> None:
    assert "urls" not in project["project"]
    tools = project["tool"]
    assert tools["ruff"]["line-length"] == 120 and "F" in tools["ruff"]["lint"]["select"]
    assert tools["mypy"]["files"] == ["model_export", "tests"]
    lint = project["project"]["optional-dependencies"]["lint"]
    assert {r.split("==")[0] for r in lint} == {"ruff", "mypy"}
    assert "ruff check" in (repo_root() / "scripts" / "test.sh").read_text()
