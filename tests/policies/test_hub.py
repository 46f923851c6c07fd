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
pytestmark = pytest.mark.slow  # ~65 s (a training run, a pull, a second stage, the races): the slow set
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
        stage2_requests = len(hub.requests)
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
        stage2_requests = hub.requests[stage2_requests:]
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
            "stage2_requests": stage2_requests,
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


#: Run in a subprocess pointed at the hub: loads from repos that get a second save pushed between two of the load's
#: downloads (huggingface_hub's ``hf_hub_download`` wrapped to push it right after a given file), with the commit
#: pinned and, for comparison, with the pin taken out (``checkpoint.resolve_commit`` answering the revision asked
#: for, as the load did before it resolved one). Prints one JSON object.
RACE = r"""
import contextlib, json, logging, shutil, sys
from pathlib import Path

import huggingface_hub
import lerobot.configs.policies
import torch
from huggingface_hub import HfApi
from lerobot.configs.policies import PreTrainedConfig
from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
from lerobot.policies.factory import make_pre_post_processors
from safetensors.torch import load_file, save_file

from lerobot_orthoskill.state import OrthoSkillStateError
from lerobot_policy_orthoskill import checkpoint
from lerobot_policy_orthoskill.modeling_orthoskill import OrthoSkillPolicy

logging.basicConfig()
logging.getLogger("lerobot_policy_orthoskill").setLevel(logging.INFO)  # the commit each load reads
v1, stage2, data, work = (Path(arg) for arg in sys.argv[1:5])
v2 = work / "v2"
api = HfApi()

# v2: the same model saved again with one weight changed, beside other normalization statistics
policy = OrthoSkillPolicy.from_pretrained(v1)
name, weight = next((k, p) for k, p in policy.named_parameters() if k.startswith("base.") and k.endswith(".bias"))
with torch.no_grad():
    weight.add_(0.5)
policy.save_pretrained(v2)
for file in v1.glob("policy_*"):
    if file.suffix == ".safetensors":
        save_file({key: tensor + 1 for key, tensor in load_file(file).items()}, v2 / file.name)
    else:
        shutil.copy2(file, v2 / file.name)


def weights(policy):
    return {key: value.clone() for key, value in policy.state_dict().items()}


def processors(path, revision=None):
    pipelines = make_pre_post_processors(policy.config, pretrained_path=str(path), pretrained_revision=revision)
    return {
        f"{n}.{i}.{key}": value
        for n, pipeline in enumerate(pipelines)
        for i, step in enumerate(pipeline.steps)
        for key, value in (step.state_dict() if hasattr(step, "state_dict") else {}).items()
    }


def which(got, refs):
    equal = lambda ref: sorted(ref) == sorted(got) and all(torch.equal(got[k], ref[k]) for k in ref)  # noqa: E731
    same = [tag for tag, ref in refs.items() if equal(ref)]
    return same[0] if same else "neither"


saves = {tag: weights(OrthoSkillPolicy.from_pretrained(path)) for tag, path in (("v1", v1), ("v2", v2))}
saved_processors = {"v1": processors(v1), "v2": processors(v2)}
assert which(saves["v2"], saves) == "v2" and which(saved_processors["v2"], saved_processors) == "v2"


def new_repo(repo):
    api.create_repo(repo)
    return api.upload_folder(repo_id=repo, folder_path=v1, commit_message="v1").oid


@contextlib.contextmanager
def push_after(repo, filename):
    # huggingface_hub's download, with v2 pushed to `repo` right after the load's first read of `filename`
    original, pushed = huggingface_hub.hf_hub_download, []

    def download(*args, **kwargs):
        path = original(*args, **kwargs)
        repo_id = kwargs.get("repo_id", args[0] if args else None)
        name = kwargs.get("filename", args[1] if len(args) > 1 else None)
        if (repo_id, name) == (repo, filename) and not pushed:
            pushed.append(api.upload_folder(repo_id=repo, folder_path=v2, commit_message="v2").oid)
        return path

    modules = (huggingface_hub, lerobot.configs.policies)  # LeRobot's config reader imported it by name
    for module in modules:
        module.hf_hub_download = download
    try:
        yield pushed
    finally:
        for module in modules:
            module.hf_hub_download = original


@contextlib.contextmanager
def unpinned():
    resolve = checkpoint.resolve_commit
    checkpoint.resolve_commit = lambda repo_id, revision=None, **kwargs: revision
    try:
        yield
    finally:
        checkpoint.resolve_commit = resolve


out = {}
for pin in ("pinned", "unpinned"):
    for after in ("config.json", "model.safetensors"):
        repo = f"local/race-{pin}-{after.split('.')[0]}"
        row = out[repo] = {"v1": new_repo(repo)}
        with push_after(repo, after) as pushed, contextlib.nullcontext() if pin == "pinned" else unpinned():
            try:
                loaded = OrthoSkillPolicy.from_pretrained(repo)
            except OrthoSkillStateError as err:
                loaded, row["error"] = None, str(err)
        row["v2"], row["main"] = (pushed or [None])[0], api.model_info(repo).sha
        if loaded is not None:
            row["revision"] = loaded.config.pretrained_revision
            row["weights"] = which(weights(loaded), saves)
            row["processors"] = which(processors(repo, loaded.config.pretrained_revision), saved_processors)

# lerobot-train's order: its parser reads config.json, a push lands, then make_policy starts the stage
repo = "local/race-stage"
row = out[repo] = {"v1": new_repo(repo)}
config = PreTrainedConfig.from_pretrained(repo, cli_overrides=["--skill=pick"])
config.pretrained_path = Path(repo)
row["v2"] = api.upload_folder(repo_id=repo, folder_path=v2, commit_message="v2").oid
meta = LeRobotDatasetMetadata("orthoskill/pick", root=data / "pick")
staged = OrthoSkillPolicy.from_pretrained(repo, config=config, dataset_meta=meta, revision=config.pretrained_revision)
row["revision"], row["skill"] = config.pretrained_revision, staged._stage.skill
row["weight"] = which({name: staged.state_dict()[name]}, {tag: {name: save[name]} for tag, save in saves.items()})
row["processors"] = which(processors(repo, config.pretrained_revision), saved_processors)  # as lerobot_train.py

print(json.dumps(out))
"""


@pytest.fixture(scope="module")
def raced(pushed):
    hub, root = pushed["hub"], pushed["root"]
    (root / "race").mkdir()
    start = len(hub.requests)
    result = _run(
        [
            *ROUTED,
            "-c",
            RACE,
            str(pushed["local"]),
            str(pushed["stage2_checkpoint"]),
            str(root / "data"),
            str(root / "race"),
        ],
        _hub_env(hub, root / "hf_race"),
        cwd=root,
    )
    return {
        "out": json.loads(result.stdout.strip().splitlines()[-1]),
        "requests": hub.requests[start:],
        "stderr": result.stderr,
    }


def _reads(requests: list[tuple[str, str]], repo_id: str) -> list[tuple[str, str]]:
    """``(revision, file)`` of every download request for ``repo_id``, in order."""
    prefix = f"/{repo_id}/resolve/"
    return [
        tuple(path.removeprefix(prefix).split("/", 1))
        for method, path in requests
        if method in ("GET", "HEAD") and path.startswith(prefix)
    ]


@pytest.mark.parametrize("after", ["config", "model"])
def test_a_push_between_two_reads_leaves_the_load_on_one_commit(raced, after):
    """``from_pretrained(<repo id>)`` resolves the commit first: v2, pushed right after the load's first read (of
    ``config.json``, or of ``model.safetensors``), changes nothing it reads, nor the processors read at that commit."""
    repo = f"local/race-pinned-{after}"
    row = raced["out"][repo]
    assert row["v2"] is not None and row["main"] == row["v2"] != row["v1"]  # the push landed during the load
    assert "error" not in row, row["error"]
    assert row["revision"] == row["v1"]
    assert row["weights"] == "v1" and row["processors"] == "v1"
    reads = _reads(raced["requests"], repo)
    assert {revision for revision, _ in reads} == {row["v1"]}, reads
    assert set(CHECKPOINT_FILES) - {"README.md"} <= {file for _, file in reads}
    assert f"{repo}: reading config, weights, state and processors from commit {row['v1']} (main)" in raced["stderr"]


def test_without_the_pin_the_same_race_mixes_two_saves(raced):
    """The same races with ``resolve_commit`` taken out (every file at ``main``, as before): a push after
    ``config.json`` silently hands the v1 config v2's weights, state and processors; one after
    ``model.safetensors`` is refused, the state being of another save than the weights."""
    row = raced["out"]["local/race-unpinned-config"]
    assert row["main"] == row["v2"] and row["revision"] is None
    assert row["weights"] == "v2" and row["processors"] == "v2"
    reads = _reads(raced["requests"], "local/race-unpinned-config")
    assert {revision for revision, _ in reads} == {"main"} and reads[0][1] == "config.json"
    row = raced["out"]["local/race-unpinned-model"]
    assert row["main"] == row["v2"]
    assert "model.safetensors is from another save" in row["error"], row["error"]


def test_the_stage_start_reads_the_commit_its_config_was_read_from(raced):
    """lerobot-train's order: its parser reads ``config.json`` (at ``main``), a push lands, then ``make_policy``
    starts the stage: the weights, the stage's gradient-pass pipeline and LeRobot's processors come from the commit
    the config came from (the hub cache's snapshot of it), which ``config.pretrained_revision`` now names."""
    row = raced["out"]["local/race-stage"]
    assert row["revision"] == row["v1"] != row["v2"] and row["skill"] == "pick"
    assert row["weight"] == "v1" and row["processors"] == "v1"
    reads = _reads(raced["requests"], "local/race-stage")
    assert {read for read in reads if read[0] != row["v1"]} == {("main", "config.json")}, reads
    assert {"model.safetensors", "orthoskill_state.json", "policy_preprocessor.json"} <= {f for _, f in reads}


def test_the_next_skill_reads_one_commit(pushed):
    """The real ``lerobot-train --policy.path=<repo id>``: every file after the parser's ``config.json`` is read at
    the commit that config came from; the stage's checkpoint does not carry that pin (loaded later, LeRobot would
    pass it on as the revision to read the new checkpoint at)."""
    head = pushed["hub"].repos[f"model:{REPO_ID}"].refs["main"]
    reads = _reads(pushed["stage2_requests"], REPO_ID)
    assert {read for read in reads if read[0] != head} == {("main", "config.json")}, reads
    assert {"model.safetensors", "orthoskill_state.json", "policy_preprocessor.json", "policy_postprocessor.json"} <= {
        file for revision, file in reads if revision == head
    }
    assert pushed["stage2"].stderr.count(f"{REPO_ID}: reading config, weights, state and processors from commit") == 1
    saved = json.loads((pushed["stage2_checkpoint"] / "config.json").read_text())
    assert saved["pretrained_revision"] is None
