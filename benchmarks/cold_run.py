"""A cold run of the README's first command, as a new user makes it: a fresh clone of this checkout's HEAD, the
command verbatim (install + ``orthoskill-bench`` on its default), timed; the report is copied into the checkout's
``docs/results/quick/`` with ``cold_run.json`` (commit, minutes, machine), which the README's Results are made from
(``python -m orthoskill_bench.report.readme``).

    python benchmarks/cold_run.py [--clone /tmp/cold-clone] [--keep]

Standard library only: it runs before anything is installed. Run it alone on the machine (the times are the
point), from a checkout without uncommitted changes (the clone is of HEAD: uncommitted work is not in it).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
REPORT = Path("outputs") / "orthoskill-bench" / "report"
TARGET = Path("docs") / "results" / "quick"


def readme_first_command(readme: Path) -> str:
    """The first ```bash block of the README's "Set up" section (install + the main job)."""
    setup = readme.read_text().split("## Set up", 1)[1].split("\n## ", 1)[0]
    return re.findall(r"```bash\n(.+?)\n```", setup, flags=re.S)[0].strip()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--clone", type=Path, default=None, help="where to clone (default: a new temporary folder)")
    parser.add_argument("--keep", action="store_true", help="keep the clone (its venv and workdir) afterwards")
    args = parser.parse_args(argv)
    dirty = subprocess.run(["git", "status", "--porcelain"], cwd=ROOT, capture_output=True, text=True, check=True)
    if dirty.stdout.strip():
        print("cold_run: the checkout has uncommitted changes, which the clone of HEAD would not hold", file=sys.stderr)
        return 2
    commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True, check=True)
    clone = args.clone or Path(tempfile.mkdtemp(prefix="orthoskill-cold-")) / "clone"
    if clone.exists():
        shutil.rmtree(clone)
    subprocess.run(["git", "clone", "--quiet", str(ROOT), str(clone)], check=True)
    command = readme_first_command(clone / "README.md")
    install = command.split(" && MUJOCO_GL=egl ", 1)[0]
    print(f"cold_run: {clone} at {commit.stdout.strip()[:12]}: {command}", flush=True)
    env = {k: v for k, v in os.environ.items() if k not in ("VIRTUAL_ENV", "PYTHONPATH")}
    active = os.environ.get("VIRTUAL_ENV")  # a venv this script runs from is not the new user's
    if active:
        env["PATH"] = os.pathsep.join(p for p in env.get("PATH", "").split(os.pathsep) if not p.startswith(active))
    started = time.perf_counter()
    # the install alone first, timed, then the whole command as the README gives it (its install is then a no-op
    # check of the same venv, a few seconds), so both times are measured and the command is the README's verbatim
    subprocess.run(["bash", "-c", install], cwd=clone, env=env, check=True)
    installed = time.perf_counter()
    subprocess.run(["bash", "-c", command], cwd=clone, env=env, check=True)
    finished = time.perf_counter()
    results = json.loads((clone / REPORT / "results.json").read_text())
    target = ROOT / TARGET
    shutil.rmtree(target, ignore_errors=True)
    shutil.copytree(clone / REPORT, target)
    record = {
        "commit": commit.stdout.strip(),
        "command": command,
        "install_minutes": round((installed - started) / 60, 1),
        "command_minutes": round((finished - installed) / 60, 1),
        "bench_minutes": round(results["raw"]["seconds"] / 60, 1),
        "machine": {"processor": results["raw"]["provenance"]["processor"], "cpu_count": os.cpu_count()},
        "date": time.strftime("%Y-%m-%d"),
    }
    (target / "cold_run.json").write_text(json.dumps(record, indent=2) + "\n")
    print(f"cold_run: {json.dumps(record)}")
    if not args.keep:
        shutil.rmtree(clone.parent if args.clone is None else clone, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
