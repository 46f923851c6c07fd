"""Package discovery. The design card fixes the top-level folders, and three of them install under other names
(``policies/`` → ``lerobot_policy_orthoskill``, ``envs/`` → ``lerobot_orthoskill_envs``, ``benchmarks/`` →
``orthoskill_bench``), which ``[tool.setuptools.packages.find]`` cannot express. setuptools' ``find_packages`` runs
under each folder instead, so a new subpackage ships in the wheel without a list to update. Everything else is in
``pyproject.toml``."""

from setuptools import find_namespace_packages, find_packages, setup

#: importable name → folder
ROOTS = {
    "lerobot_orthoskill": "lerobot_orthoskill",
    "lerobot_policy_orthoskill": "policies",
    "lerobot_orthoskill_envs": "envs",
    "orthoskill_bench": "benchmarks",
}

#: folders that hold data only (MJCF, statistics, the committed warm bases): namespace packages, so that setuptools
#: ships them as packages of their own instead of warning that they look importable but are not listed
DATA_FOLDERS = ["assets", "assets.*", "warm_bases"]

setup(
    package_dir=ROOTS,
    packages=[
        package
        for name, folder in ROOTS.items()
        for package in (
            name,
            *(f"{name}.{sub}" for sub in find_packages(folder)),
            *(f"{name}.{sub}" for sub in find_namespace_packages(folder, include=DATA_FOLDERS)),
        )
    ],
)
