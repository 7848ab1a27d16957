"""Packaging and the profile search path: the wheel's package list covers the source tree,
the shipped profiles are package data, and a lab's folders (``STSI_PROFILE_PATH``,
``--profiles DIR``) are searched first and listed by ``stsi profiles``.

The wheel itself is installed and run from another folder by ``.ci/install-check``
(``make install-check``), which CI runs."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tomllib

import pytest

from stsi_physics import schema
from stsi_physics.errors import ProfileError
from stsi_physics.profiles import load_table

from clisupport import REPO, assert_one_line_error, run_cli

PYPROJECT = tomllib.loads((REPO / "pyproject.toml").read_text())
SETUPTOOLS = PYPROJECT["tool"]["setuptools"]


def _source_packages() -> set[str]:
    """Every folder with an ``__init__.py`` under the four code packages, as a dotted name."""
    out = set()
    for top in ("stsi_hil", "drivers", "sim_backend", "stsi_physics"):
        for init in (REPO / top).rglob("__init__.py"):
            out.add(".".join(init.parent.relative_to(REPO).parts))
    return out


def test_package_list_covers_the_source_tree():
    listed = set(SETUPTOOLS["packages"])
    assert _source_packages() <= listed, _source_packages() - listed
    code = {p for p in listed if not p.startswith("stsi_profiles")}
    assert code == _source_packages(), code - _source_packages()


def test_every_profile_folder_ships_as_package_data():
    assert SETUPTOOLS["package-dir"]["stsi_profiles"] == "profiles"
    data = SETUPTOOLS["package-data"]
    shipped = {p.name for p in (REPO / "profiles").iterdir() if p.is_dir() and p.name[0] != "_"}
    shipped.discard("__pycache__")
    assert shipped == set(schema.PROFILE_FOLDERS)
    for sub in shipped:
        assert f"stsi_profiles.{sub}" in SETUPTOOLS["packages"]
        patterns = data[f"stsi_profiles.{sub}"]
        files = [q for q in (REPO / "profiles" / sub).iterdir() if q.is_file()]
        assert files and all(any(q.match(pat) for pat in patterns) for q in files), sub
    # the shipped folder is found through importlib.resources (the editable mapping here)
    assert schema.profile_dir().resolve() == (REPO / "profiles").resolve()


@pytest.fixture
def lab(tmp_path, monkeypatch):
    """A lab folder with a table of its own and one that shadows the shipped ``nbut``."""
    monkeypatch.setattr(schema, "_ADDED", [])
    monkeypatch.delenv(schema.PROFILE_PATH_ENV, raising=False)
    text = (REPO / "profiles" / "tables" / "nbut.toml").read_text()
    (tmp_path / "tables").mkdir()
    (tmp_path / "tables" / "lab-table.toml").write_text(
        text.replace('name = "nbut"', 'name = "lab-table"')
    )
    (tmp_path / "tables" / "nbut.toml").write_text(
        text.replace('name = "nbut"', 'name = "nbut-as-the-lab-has-it"')
    )
    return tmp_path


def test_env_folders_are_searched_before_the_shipped_ones(lab, monkeypatch, tmp_path_factory):
    other = tmp_path_factory.mktemp("empty")
    with pytest.raises(ProfileError, match="unknown table profile 'lab-table'"):
        load_table("lab-table")
    monkeypatch.setenv(schema.PROFILE_PATH_ENV, os.pathsep.join([str(other), str(lab), ""]))
    assert load_table("lab-table").name == "lab-table"
    assert load_table("nbut").name == "nbut-as-the-lab-has-it"
    assert load_table("eerc").path.parent.parent == schema.profile_dir()
    names = [(n, o) for n, _, o in schema.known_profiles("tables") if n == "nbut"]
    assert names == [("nbut", schema.PROFILE_PATH_ENV), ("nbut", "shipped")]


def test_added_folders_come_first_and_bad_folders_are_named(lab, monkeypatch, tmp_path):
    schema.add_profile_dirs([lab])
    assert schema.profile_path()[0] == (lab, "--profiles")
    assert load_table("lab-table").name == "lab-table"
    with pytest.raises(ProfileError, match="--profiles .*nowhere: no such folder"):
        schema.add_profile_dirs([tmp_path / "nowhere"])
    monkeypatch.setenv(schema.PROFILE_PATH_ENV, str(tmp_path / "missing"))
    with pytest.raises(ProfileError, match=r"STSI_PROFILE_PATH: .*missing: no such folder"):
        schema.profile_path()


def test_stsi_profiles_lists_the_lab_folder_first(lab):
    proc = run_cli("--profiles", str(lab), "profiles", "--json")
    assert proc.returncode == 0, proc.stderr
    d = json.loads(proc.stdout)
    assert d["search_path"][0] == {"folder": str(lab), "from": "--profiles"}
    assert d["search_path"][-1]["from"] == "shipped"
    tables = {(r["name"], r["from"], r["shadowed"]) for r in d["profiles"]["tables"]}
    assert ("lab-table", "--profiles", False) in tables
    assert ("nbut", "--profiles", False) in tables and ("nbut", "shipped", True) in tables
    assert {r["name"] for r in d["profiles"]["records"]} >= {"example-nga.AT2"}
    assert any(r["name"] == "nbut-sdof" for r in d["profiles"]["specimens"])
    # the option also goes after a command (and a sub-command)
    proc = run_cli("model", "frf", "--profiles", str(lab), "--table", "lab-table", "--json")
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["table"] == "lab-table"
    text = run_cli("profiles", "--profiles", str(lab)).stdout
    assert "(--profiles)" in text and "shadowed" in text and "lab-table" in text


def test_bad_profile_folders_are_one_line_errors(tmp_path):
    assert_one_line_error(
        run_cli("--profiles", str(tmp_path / "nope"), "profiles"), "--profiles", "no such folder"
    )
    env_run = run_cli_env({schema.PROFILE_PATH_ENV: str(tmp_path / "gone")}, "profiles")
    assert_one_line_error(env_run, "STSI_PROFILE_PATH", "gone", "no such folder")
    unknown = run_cli("model", "frf", "--table", "no-such-table")
    assert_one_line_error(unknown, "unknown table profile 'no-such-table'", "--profiles DIR")


def run_cli_env(env: dict, *args: str) -> subprocess.CompletedProcess:
    """The real command line with extra environment variables."""
    return subprocess.run(
        [sys.executable, "-m", "stsi_hil.cli", *args],
        capture_output=True,
        text=True,
        env={**os.environ, **env},
        timeout=120,
    )
