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


def test_the_results_section_is_made_from_the_committed_run():
    """Every figure of the README's Results comes from docs/results/quick (results.json, cold_run.json)."""
    from orthoskill_bench.report import readme

    assert readme.main(["--check"]) == 0, "run python -m orthoskill_bench.report.readme and commit the README"


def test_the_quick_presets_time_is_stated_once_from_its_cold_run():
    """No typed-in run time of the default elsewhere: README, docs, --help and docstrings point at the Results."""
    pattern = re.compile(r"(quick|default)[^.\n]{0,60}~?\d+(\.\d+)?\s*(–\d+\s*)?min", re.I)
    places = [ROOT / "README.md", *(ROOT / "docs").glob("*.md"), *(ROOT / "benchmarks").glob("*.py")]
    readme_text = (ROOT / "README.md").read_text()
    results = readme_text.split("## Results", 1)[1].split("\n## ", 1)[0]
    found = []
    for path in places:
        text = path.read_text()
        if path.name == "README.md":
            text = text.replace(results, "")
        if path.name == "results.md":  # the history of earlier runs, each with its own time
            continue
        found += [
            f"{path.relative_to(ROOT)}: {m.group(0)}" for m in pattern.finditer(text) if "smoke" not in m.group(0)
        ]
    assert not found, found
