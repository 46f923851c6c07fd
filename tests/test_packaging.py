"""The wheel is what a user installs: every package and data file in it, every import declared where it is used."""

from __future__ import annotations

import ast
import re
import subprocess
import sys
import tomllib
import zipfile
from importlib.metadata import packages_distributions
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
#: importable name → folder (setup.py's ROOTS)
ROOTS = {
    "lerobot_orthoskill": "lerobot_orthoskill",
    "lerobot_policy_orthoskill": "policies",
    "lerobot_orthoskill_envs": "envs",
    "orthoskill_bench": "benchmarks",
}
#: the requirement groups each package may import from (the policy alone needs the core dependencies only)
GROUPS = {
    "lerobot_orthoskill": ("core",),
    "lerobot_policy_orthoskill": ("core",),
    "lerobot_orthoskill_envs": ("core", "sim"),
    "orthoskill_bench": ("core", "sim", "bench"),
}


def _name(requirement: str) -> str:
    return re.split(r"[\[<>=!~; ]", requirement, maxsplit=1)[0].lower().replace("_", "-")


def declared() -> dict[str, set[str]]:
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    groups = {"core": {_name(r) for r in project["dependencies"]}}
    for extra, requirements in project["optional-dependencies"].items():
        groups[extra] = {_name(r) for r in requirements}
    return groups


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> zipfile.ZipFile:
    out = tmp_path_factory.mktemp("wheel")
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "--quiet",
            "--no-deps",
            "--no-build-isolation",
            "-w",
            str(out),
            str(ROOT),
        ],
        check=True,
        cwd=out,
    )
    (path,) = out.glob("lerobot_policy_orthoskill-*.whl")
    return zipfile.ZipFile(path)


def test_the_wheel_holds_every_package_and_its_data(wheel):
    names = set(wheel.namelist())
    for package, folder in ROOTS.items():
        for init in (ROOT / folder).rglob("__init__.py"):
            relative = init.relative_to(ROOT / folder)
            assert f"{package}/{relative.as_posix()}" in names, f"the wheel misses {package}.{relative.parent}"
    assert "orthoskill_bench/report/summary.py" in names  # the one the hand-written list once missed
    assert any(n.startswith("orthoskill_bench/warm_bases/") and n.endswith("model.safetensors") for n in names)
    assert "lerobot_orthoskill_envs/assets/scenes/common.xml" in names
    assert not any(n.startswith(("tests/", "docs/")) for n in names)


def third_party_imports(folder: Path) -> dict[str, set[str]]:
    """``top-level module → files`` of every absolute import outside the standard library and this project."""
    found: dict[str, set[str]] = {}
    for path in folder.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                modules = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                modules = [node.module]
            else:
                continue
            for module in modules:
                top = module.split(".")[0]
                if top not in sys.stdlib_module_names and top not in ROOTS and top != "__future__":
                    found.setdefault(top, set()).add(str(path.relative_to(ROOT)))
    return found


def test_every_import_is_declared_where_it_is_used():
    groups, distributions = declared(), packages_distributions()
    missing = []
    for package, folder in ROOTS.items():
        allowed = set().union(*(groups[g] for g in GROUPS[package]))
        for module, files in third_party_imports(ROOT / folder).items():
            dists = {d.lower().replace("_", "-") for d in distributions.get(module, [module])}
            if not dists & allowed:
                missing.append(
                    f"{module} ({', '.join(sorted(dists))}) in {sorted(files)[:2]}: not in {GROUPS[package]}"
                )
    assert not missing, "undeclared imports:\n" + "\n".join(missing)
