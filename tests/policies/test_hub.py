"""A skill checkpoint pushed to a hub by ``lerobot-train`` and pulled back from it, through huggingface_hub's own code.

No network reaches huggingface.co here, so the hub is :class:`hub_server.LocalHub` on loopback. huggingface_hub reads
``HF_ENDPOINT`` at import time, so both sides run in subprocesses whose environment points at it (as a user runs
``lerobot-train``), with a throwaway ``HF_HOME`` and a fake token:

* push: one real ``lerobot-train --policy.type=orthoskill ... --policy.push_to_hub=true`` stage, so LeRobot's own
  ``push_model_to_hub`` (weights, config, train config, model card) and the processors' ``push_to_hub`` upload it;
* pull: ``OrthoSkillPolicy.from_pretrained(<repo id>)`` from an empty cache (``hf_hub_download``), the processors
  through LeRobot's ``make_pre_post_processors``, and ``snapshot_download`` + ``orthoskill info`` of the snapshot.

Both run through ``tests/hub_server.py`` (``-m MODULE`` / ``-c CODE``), which routes huggingface_hub's one request
that ignores ``HF_ENDPOINT`` (``RepoCard.validate`` posts to https://huggingface.co/api/validate-yaml; LeRobot's
model card calls it before every push) to the hub too, with huggingface_hub's own ``set_client_factory``.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import datasets.config
import hub_server
import pytest
import torch
import yaml
from hub_server import LocalHub
from safetensors.torch import load_file
from train_cli import COMMON, ORTHOSKILL, dataset_args, last_checkpoint

from lerobot_orthoskill_envs import spec
from orthoskill_bench.fixtures.bases import lerobot_command, write_tiny_base
from orthoskill_bench.fixtures.tiny_bases import write_skill_dataset

#: Runs a module or code in the subprocess with huggingface_hub's one hard-coded huggingface.co call routed to the
#: hub (``RepoCard.validate``, which LeRobot's model card runs before the push): see :mod:`hub_server`.
ROUTED = [sys.executable, hub_server.__file__]
pytestmark = pytest.mark.slow  # ~50 s (a training run, a pull, a second stage): the slow set, which CI runs
REPO_ID = "local/orthoskill-flip"
TOKEN = "hf_local_test"
STEPS = 4
CHECKPOINT_FILES = (
    "config.json",
    "model.safetensors",
    "orthoskill_state.json",
    "orthoskill_state.safetensors",
    "policy_preprocessor.json",
    "policy_postprocessor.json",
    "README.md",
)

#: Run in a subprocess pointed at the hub: load the checkpoint from the hub (empty cache) and from its local folder,
#: compare them, load the processors from the hub, download a snapshot. Prints one JSON object.
PULL = r"""
import json, sys
from pathlib import Path

import torch
from huggingface_hub import constants, snapshot_download
from lerobot.policies.factory import make_pre_post_processors

from lerobot_policy_orthoskill.modeling_orthoskill import OrthoSkillPolicy

repo_id, local = sys.argv[1], sys.argv[2]
cache = Path(constants.HF_HUB_CACHE)
assert not cache.exists() or not any(cache.iterdir()), f"the cache is not empty: {list(cache.iterdir())}"
pulled = OrthoSkillPolicy.from_pretrained(repo_id)
reference = OrthoSkillPolicy.from_pretrained(local)
a, b = pulled.state_dict(), reference.state_dict()
pre, post = make_pre_post_processors(pulled.config, pretrained_path=repo_id)
local_pre, local_post = make_pre_post_processors(reference.config, pretrained_path=local)


def steps(pipeline):
    return [type(step).__name__ for step in pipeline.steps]


def tensors(pipeline):
    out = {}
    for i, step in enumerate(pipeline.steps):
        for key, value in (step.state_dict() if hasattr(step, "state_dict") else {}).items():
            out[f"{i}.{key}"] = value
    return out


pa, pb = tensors(pre), tensors(local_pre)
pre_differing = sorted(k for k in set(pa) | set(pb) if k not in pa or k not in pb or not torch.equal(pa[k], pb[k]))
snapshot = snapshot_download(repo_id)
print(json.dumps({
    "endpoint": constants.ENDPOINT,
    "keys_equal": sorted(a) == sorted(b),
    "differing": [k for k in a if k in b and not torch.equal(a[k], b[k])],
    "n_tensors": len(a),
    "skills": [r.name for r in pulled.adapter.skills],
    "in_skill": pulled.adapter.in_skill,
    "routing_bound": bool(pulled.adapter.decoder.has_routing_basis.all()),
    "base_type": pulled.config.base.type,
    "pretrained_path": str(pulled.config.pretrained_path),
    "pre_steps": [steps(pre), steps(local_pre)],
    "post_steps": [steps(post), steps(local_post)],
    "pre_tensors_differing": pre_differing,
    "snapshot": snapshot,
    "snapshot_files": sorted(str(p.relative_to(snapshot)) for p in Path(snapshot).rglob("*") if p.is_file()),
}))
"""


def _hub_env(hub: LocalHub, home: Path) -> dict[str, str]:
    """The environment of a process that talks to ``hub``: online, its own empty cache and a fake token."""
    env = {k: v for k, v in os.environ.items() if not k.startswith(("HF_", "HUGGING"))}
    env.update(
        HF_ENDPOINT=hub.endpoint,
        HF_HUB_OFFLINE="0",
        HF_HOME=str(home),
        HF_HUB_CACHE=str(home / "hub"),
        HF_LEROBOT_HOME=str(home / "lerobot"),
        HF_TOKEN=TOKEN,
        HF_HUB_DISABLE_TELEMETRY="1",
        HF_HUB_DISABLE_PROGRESS_BARS="1",
        TQDM_DISABLE="1",
        OMP_NUM_THREADS=os.environ.get("OMP_NUM_THREADS", "1"),
        MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"),
        NO_PROXY="127.0.0.1,localhost",
        no_proxy="127.0.0.1,localhost",
    )
    return env


def _run(args: list[str], env: dict[str, str], cwd: Path) -> subprocess.CompletedProcess:
    result = subprocess.run(args, capture_output=True, text=True, env=env, cwd=cwd, timeout=600)
    if result.returncode != 0:
        raise AssertionError(f"{args[:3]} failed ({result.returncode}):\n{result.stderr[-6000:]}")
    return result


@pytest.fixture(scope="module")
def pushed(tmp_path_factory):
    root = tmp_path_factory.mktemp("hub")
    data = root / "data"
    with pytest.MonkeyPatch.context() as mp:
        # LeRobot's dataset writer reads its parquet back through `datasets`, whose cache is ~/.cache otherwise
        mp.setattr(datasets.config, "HF_DATASETS_CACHE", root / "datasets_cache")
        base = write_tiny_base("xvla", root)
        for skill in ("flip", "pick"):
            write_skill_dataset(
                data / skill,
                skill,
                episodes=2,
                frames=16,
                state_dim=spec.STATE_DIM,
                action_dim=spec.ACTION_DIM,
                cameras=spec.CAMERAS,
            )
    out = root / "out"
    with LocalHub(token=TOKEN) as hub:
        train = _run(
            [
                *ROUTED,
                *lerobot_command("xvla", "train")[1:],  # -m lerobot.scripts.lerobot_train
                *COMMON,  # holds --policy.push_to_hub=false: the later flag below wins
                "--policy.type=orthoskill",
                f"--policy.base_path={base}",
                "--policy.skill=flip",
                *ORTHOSKILL,
                *dataset_args(data, "flip"),
                f"--output_dir={out / 'flip'}",
                f"--steps={STEPS}",
                f"--save_freq={STEPS}",
                "--policy.push_to_hub=true",
                f"--policy.repo_id={REPO_ID}",
            ],
            _hub_env(hub, root / "hf_train"),
            cwd=root,
        )
        pushed_requests = len(hub.requests)
        pull = _run(
            [*ROUTED, "-c", PULL, REPO_ID, str(last_checkpoint(out / "flip"))],
            _hub_env(hub, root / "hf_pull"),
            cwd=root,
        )
        snapshot = Path(json.loads(pull.stdout.strip().splitlines()[-1])["snapshot"])
        # the next skill from the hub: what a second user (or machine) does with the pushed checkpoint
        stage2 = _run(
            [
                *ROUTED,
                *lerobot_command("xvla", "train")[1:],
                *COMMON,
                f"--policy.path={REPO_ID}",
                "--policy.skill=pick",
                *dataset_args(data, "pick"),
                f"--output_dir={out / 'pick'}",
                f"--steps={STEPS}",
                f"--save_freq={STEPS}",
            ],
            _hub_env(hub, root / "hf_stage2"),
            cwd=root,
        )
        info = subprocess.run(
            [str(Path(sys.executable).with_name("orthoskill")), "info", "--json", str(snapshot)],
            capture_output=True,
            text=True,
            timeout=120,
        )
        yield {
            "hub": hub,
            "files": hub.files(REPO_ID),
            "commits": hub.commits(REPO_ID),
            "push_endpoints": hub.endpoints_hit(0, pushed_requests),
            "pull_endpoints": hub.endpoints_hit(pushed_requests),
            "train": train,
            "pull": json.loads(pull.stdout.strip().splitlines()[-1]),
            "info": info,
            "local": last_checkpoint(out / "flip"),
            "stage2": stage2,
            "stage2_checkpoint": last_checkpoint(out / "pick"),
            "root": root,
        }


def test_lerobot_train_pushes_the_whole_skill_checkpoint(pushed):
    files = pushed["files"]
    assert set(CHECKPOINT_FILES) | {"train_config.json"} <= set(files), sorted(files)
    # the processors' state files, each named by its pipeline
    for pipeline in ("policy_preprocessor.json", "policy_postprocessor.json"):
        for step in json.loads(files[pipeline])["steps"]:
            assert step.get("state_file") is None or step["state_file"] in files, step
    # LeRobot's own push path: push_model_to_hub's commit, then one per processor pipeline (push_to_hub)
    assert pushed["commits"] == [
        "initial commit",
        "Upload policy weights, train config and readme",
        "Upload DataProcessorPipeline",
        "Upload DataProcessorPipeline",
    ]
    assert f"Model pushed to {pushed['hub'].endpoint}/{REPO_ID}" in pushed["train"].stderr
    # huggingface_hub 1.33's upload: preupload says "regular" for every file, so the content rides in the commit
    assert {
        "POST /api/repos/create",
        "POST /api/models/{repo_id}/preupload/{revision}",
        "POST /api/models/{repo_id}/commit/{revision}",
    } <= set(pushed["push_endpoints"]), pushed["push_endpoints"]
    # the one request that ignores HF_ENDPOINT: the model card's validation (huggingface_hub's RepoCard.validate)
    assert set(pushed["hub"].rerouted) <= {"https://huggingface.co/api/validate-yaml"}, pushed["hub"].rerouted
    assert not pushed["hub"].unhandled, pushed["hub"].unhandled


def test_pushed_files_are_the_local_checkpoints(pushed):
    files, local = pushed["files"], pushed["local"]
    # The push saves the policy again after the last step: the same tensors and state as the step checkpoint, under
    # a new save id (so the bytes differ).
    path = pushed["root"] / "pushed_model.safetensors"
    path.write_bytes(files["model.safetensors"])
    pushed_weights, local_weights = load_file(path), load_file(local / "model.safetensors")
    assert sorted(pushed_weights) == sorted(local_weights)
    assert all(torch.equal(pushed_weights[k], local_weights[k]) for k in local_weights)
    pushed_state = json.loads(files["orthoskill_state.json"])
    local_state = json.loads((local / "orthoskill_state.json").read_text())
    assert pushed_state["save_id"] != local_state["save_id"]
    # (the digests differ with the save ids the tensor files carry; the sizes do not)
    assert {**pushed_state, "save_id": None, "integrity": None} == {**local_state, "save_id": None, "integrity": None}
    sizes = {name: digest["bytes"] for name, digest in pushed_state["integrity"]["files"].items()}
    assert sizes == {name: len(files[name]) for name in ("model.safetensors", "orthoskill_state.safetensors")}
    assert sizes == {name: digest["bytes"] for name, digest in local_state["integrity"]["files"].items()}
    assert pushed_state["stage"]["skill"] == "flip" and pushed_state["stage"]["steps"] == STEPS
    for name in ("config.json", "policy_preprocessor.json", "policy_postprocessor.json"):
        assert json.loads(files[name]) == json.loads((local / name).read_text()), name


def test_model_card_names_the_base_the_skills_and_their_datasets(pushed):
    card = pushed["files"]["README.md"].decode()
    _, front, body = card.split("---\n", 2)
    meta = yaml.safe_load(front)
    assert meta["datasets"] == ["orthoskill/flip"] and meta["library_name"] == "lerobot"
    assert meta["model_name"] == "orthoskill" and meta["pipeline_tag"] == "robotics"
    assert {"orthoskill", "lerobot", "robotics", "continual-learning", "xvla"} <= set(meta["tags"])
    assert "base_model" not in meta  # the base was a local folder: no hub id to name
    # LeRobot's own card stays (inputs/outputs, the dataset section), the orthoskill section adds what it cannot know
    assert "This is a **orthoskill** policy trained with [LeRobot]" in body
    assert "[orthoskill/flip](https://huggingface.co/datasets/orthoskill/flip)" in body
    assert "## OrthoSkill: skills in this checkpoint" in body and "A `xvla` base" in body
    assert re.search(r"^\| 0 \| flip \| orthoskill/flip \| 4 \| ", body, re.M), body
    assert "lerobot-train --policy.path=local/orthoskill-flip --policy.skill=<next skill>" in body


def test_from_pretrained_pulls_the_checkpoint_from_the_hub(pushed):
    pull = pushed["pull"]
    assert pull["endpoint"] == pushed["hub"].endpoint
    # bit-identical to the checkpoint loaded from the training run's folder, stage closed as for inference
    assert pull["keys_equal"] and pull["n_tensors"] > 0
    assert pull["differing"] == [], pull["differing"][:5]
    assert pull["skills"] == ["flip"] and not pull["in_skill"] and pull["routing_bound"]
    assert pull["base_type"] == "xvla" and pull["pretrained_path"] == REPO_ID
    # LeRobot's processors from the hub: the same steps and statistics as the local checkpoint's
    assert pull["pre_steps"][0] == pull["pre_steps"][1] and pull["post_steps"][0] == pull["post_steps"][1]
    assert pull["pre_tensors_differing"] == []
    assert set(pull["snapshot_files"]) == set(pushed["files"])
    # plain HTTP downloads (no Xet) and read-only API calls
    assert {
        "HEAD /{repo_id}/resolve/{revision}/{path}",
        "GET /{repo_id}/resolve/{revision}/{path}",
        "GET /api/models/{repo_id}/revision/{revision}",
        "GET /api/models/{repo_id}/tree/{revision}[/{path}]",
    } <= set(pushed["pull_endpoints"]), pushed["pull_endpoints"]
    assert not any(e.startswith("POST") for e in pushed["pull_endpoints"]), pushed["pull_endpoints"]


def test_orthoskill_info_reads_the_downloaded_snapshot(pushed):
    info = pushed["info"]
    assert info.returncode == 0, info.stderr[-3000:]
    summary = json.loads(info.stdout)
    assert summary["checkpoint"] == pushed["pull"]["snapshot"]
    assert summary["open_stage"] == "flip" and [s["name"] for s in summary["skills"]] == ["flip"]
    assert summary["skills"][0]["metadata"]["dataset"]["repo_id"] == "orthoskill/flip"
    assert summary["base"]["type"] == "xvla"
    assert all(steps for steps in summary["processors"].values())


#: huggingface_hub alone against the hub: the errors it must map to its own exceptions.
ERRORS = r"""
import json, sys
from huggingface_hub import HfApi, hf_hub_download
from huggingface_hub.errors import EntryNotFoundError, HfHubHTTPError, RepositoryNotFoundError, RevisionNotFoundError

api, seen = HfApi(), {}
def expect(name, call, error):
    try:
        call()
    except error as err:
        seen[name] = type(err).__name__
    else:
        seen[name] = None

api.create_repo("local/errors")
expect("exists", lambda: api.create_repo("local/errors"), HfHubHTTPError)
expect("no repo", lambda: hf_hub_download("local/missing", "config.json"), RepositoryNotFoundError)
expect("no file", lambda: hf_hub_download("local/errors", "config.json"), EntryNotFoundError)
expect("no revision", lambda: api.repo_info("local/errors", revision="v9"), RevisionNotFoundError)
expect("bad token", lambda: HfApi(token="hf_wrong").upload_file(
    path_or_fileobj=b"x", path_in_repo="x.txt", repo_id="local/errors"), HfHubHTTPError)
expect("bad card", lambda: api.upload_file(
    path_or_fileobj=b"---\nlicense: [\n---\n", path_in_repo="README.md", repo_id="local/errors"), ValueError)
print(json.dumps(seen))
"""


def test_local_hub_answers_errors_as_the_hub_does(tmp_path):
    with LocalHub(token=TOKEN) as hub:
        result = _run([*ROUTED, "-c", ERRORS], _hub_env(hub, tmp_path / "hf"), cwd=tmp_path)
        assert hub.files("local/errors") == {} and not hub.unhandled
    assert json.loads(result.stdout.strip().splitlines()[-1]) == {
        "exists": "HfHubHTTPError",  # 409, which create_repo(exist_ok=True) accepts
        "no repo": "RepositoryNotFoundError",
        "no file": "RemoteEntryNotFoundError",
        "no revision": "RevisionNotFoundError",
        "bad token": "HfHubHTTPError",  # 401
        "bad card": "ValueError",  # validate-yaml's 400: "Invalid metadata in README.md"
    }


def test_the_next_skill_trains_from_the_pushed_checkpoint(pushed):
    """``lerobot-train --policy.path=<repo id>``: the stage starts from the hub copy, with its saved pipelines."""
    assert "pre-skill gradient pass" in pushed["stage2"].stderr
    saved = json.loads((pushed["stage2_checkpoint"] / "orthoskill_state.json").read_text())
    assert [r["name"] for r in saved["skills"]] == ["flip"] and saved["stage"]["skill"] == "pick"
    assert saved["skills"][0]["metadata"]["dataset"]["repo_id"] == "orthoskill/flip"
