"""The README's two set-up commands are what CI runs."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def readme_commands():
    text = (ROOT / "README.md").read_text()
    setup = text.split("## Set up", 1)[1].split("\n## ", 1)[0]
    return re.findall(r"```bash\n(.+?)\n```", setup, flags=re.S)


def test_readme_has_exactly_two_setup_commands():
    commands = readme_commands()
    assert len(commands) == 2, commands
    install, tests = commands
    assert 'pip install -e ".[test]"' in install and "MUJOCO_GL=egl orthoskill-bench" in install
    assert tests.strip() == "python -m pytest -q"


def test_ci_runs_the_readme_commands():
    ci = (ROOT / ".ci" / "run").read_text()
    _install, tests = readme_commands()
    assert 'python -m pip install -e ".[test]"' in ci
    # the default takes about an hour, so CI runs the documented smoke preset of the same main job
    assert "\northoskill-bench --preset=smoke" in ci and "MUJOCO_GL=egl" in ci
    assert "--preset=smoke" in (ROOT / "README.md").read_text()
    assert ci.rstrip().endswith(tests.strip())


def test_what_is_here_matches_the_tree():
    text = (ROOT / "README.md").read_text()
    table = text.split("## What is here", 1)[1].split("\n## ", 1)[0]
    rows = dict(re.findall(r"^\| `([^`]+)/` \| (.+) \|$", table, flags=re.M))
    top = {p.name for p in ROOT.iterdir() if p.is_dir() and not p.name.startswith(".")}
    assert set(rows) <= top, f"the table names folders that do not exist: {set(rows) - top}"
    for folder in ("lerobot_orthoskill", "policies"):  # every module of the method and the plugin is described
        modules = sorted(p.name for p in (ROOT / folder).glob("*.py") if p.name != "__init__.py")
        missing = [m for m in modules if f"`{m}`" not in rows[folder]]
        assert not missing, f"README's What is here row for {folder}/ does not mention {missing}"
    for package in ("fixtures", "perf", "studies", "report"):
        assert (ROOT / "benchmarks" / package / "__init__.py").exists() and f"`{package}" in rows["benchmarks"]
