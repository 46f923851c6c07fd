"""Two continual stages through the real ``lerobot-train`` CLI on each base with a role map: xvla, smolvla, pi0, pi05.

Per base (tiny, random-init, offline: ``orthoskill_bench.fixtures.bases``), with the bundled env's robot I/O so that
the result deploys there, the module's fixture runs: stage 1 (flip, from ``--policy.base_path``), stage 2 (pick, from
the stage-1 checkpoint), a resume of stage 1 from its mid-stage checkpoint, the same resume of the plain base
(LeRobot's own resume, the reference for exactness), ``lerobot-eval`` of the stage-2 checkpoint in the bundled env and
``orthoskill info`` of it. The tests then check each run's files and behaviour.
"""

from __future__ import annotations

import copy
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from lerobot.configs import NormalizationMode
from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
from train_cli import (
    copy_checkpoint_for_resume,
    dataset_args,
    last_checkpoint,
    run_exact_resume,
    run_lerobot,
    run_train,
    state,
    train_two_stages,
    weights,
)

from lerobot_orthoskill.lora import OrthogonalLoraLinear
from lerobot_orthoskill_envs import spec
from lerobot_policy_orthoskill.modeling_orthoskill import OrthoSkillPolicy
from lerobot_policy_orthoskill.stage import (
    GradientPassData,
    checkpoint_statistics,
    keep_checkpoint_statistics,
    normalized_features,
)
from orthoskill_bench.fixtures.bases import BASES, building, write_tiny_base
from orthoskill_bench.fixtures.tiny_bases import write_skill_dataset

pytestmark = pytest.mark.slow  # ~100 s per base: the slow set, which CI runs
STAGE_STEPS = 40
IMAGE_SIZE = 32
#: How far below sequential LoRA's old-skill drift orthoskill's must stay, on every base. pi0.5 meets it with its
#: default bases grown from the layers' inputs (role_maps: with the paper's gradient bases it measured 0.34x, see
#: `python -m orthoskill_bench.studies.base_protection --ablations` and docs/usage.md, "Bases").
DRIFT_RATIO = 0.25


@pytest.fixture(scope="module", params=BASES)
def runs(request, tmp_path_factory):
    kind = request.param
    root = tmp_path_factory.mktemp(kind)
    base = write_tiny_base(kind, root, image_size=IMAGE_SIZE)
    data = root / "data"
    for skill in ("flip", "pick"):
        write_skill_dataset(
            data / skill,
            skill,
            episodes=4,
            frames=16,
            image_size=IMAGE_SIZE,
            state_dim=spec.STATE_DIM,
            action_dim=spec.ACTION_DIM,
            cameras=spec.CAMERAS,
        )
    out = root / "out"
    steps = [f"--steps={STAGE_STEPS}", f"--save_freq={STAGE_STEPS // 2}"]
    stage1, stage2 = train_two_stages(base, data, out, *steps, kind=kind)
    half = f"{STAGE_STEPS // 2:06d}"
    resumed = run_train(
        "--resume=true",
        f"--config_path={copy_checkpoint_for_resume(out / 'flip', half, out / 'flip_resumed')}",
        f"--output_dir={out / 'flip_resumed'}",
        kind=kind,
    )
    # the same resume with LeRobot's two resume gaps closed (exact_resume_cli.py): what is left is the plugin's own
    run_exact_resume(
        "--resume=true",
        f"--config_path={copy_checkpoint_for_resume(out / 'flip', half, out / 'flip_exact')}",
        f"--output_dir={out / 'flip_exact'}",
        kind=kind,
    )
    # LeRobot's own resume of the plain base on the same data: the exactness reference.
    run_train(
        f"--policy.path={base}",
        "--policy.optimizer_lr=1e-3",
        *dataset_args(data, "flip"),
        f"--output_dir={out / 'plain'}",
        *steps,
        kind=kind,
    )
    run_train(
        "--resume=true",
        f"--config_path={copy_checkpoint_for_resume(out / 'plain', half, out / 'plain_resumed')}",
        f"--output_dir={out / 'plain_resumed'}",
        kind=kind,
    )
    evaluated = run_lerobot(
        "eval",
        f"--policy.path={last_checkpoint(out / 'pick')}",
        "--env.type=orthoskill",
        "--env.task=press",
        f"--env.image_size={IMAGE_SIZE}",
        "--env.episode_length=5",
        "--eval.n_episodes=1",
        "--eval.batch_size=1",
        "--policy.device=cpu",
        f"--output_dir={out / 'eval'}",
        kind=kind,
    )
    orthoskill = Path(sys.executable).with_name("orthoskill")
    info = subprocess.run(
        [str(orthoskill), "info", "--json", str(last_checkpoint(out / "pick"))], capture_output=True, text=True
    )
    return {
        "kind": kind,
        "base": base,
        "data": data,
        "out": out,
        "half": half,
        "logs": {"stage1": stage1.stderr, "stage2": stage2.stderr, "resumed": resumed.stderr},
        "eval": evaluated,
        "info": info,
        "verify": subprocess.run(
            [str(orthoskill), "verify", str(last_checkpoint(out / "pick"))], capture_output=True, text=True
        ),
    }


def _load(runs, checkpoint: Path) -> OrthoSkillPolicy:
    with building(runs["kind"]):
        return OrthoSkillPolicy.from_pretrained(checkpoint)


def _meta(runs, skill):
    return LeRobotDatasetMetadata(f"orthoskill/{skill}", root=runs["data"] / skill)


def _batches(policy, runs, skill, n=4, as_trained=False):
    """Batches of ``skill`` through the policy's preprocessor: with the skill's own statistics, or ``as_trained``, as
    a stage started from ``policy``'s checkpoint reads them (its statistics kept, ``normalization_stats``)."""
    meta = _meta(runs, skill)
    if as_trained:
        keep_checkpoint_statistics(policy.config, meta)
    return list(GradientPassData(policy.config, meta).batches(shard=False))[:n]


def _decoder_inputs(policy, batches):
    """The action head's output features (the decoder's input) on each batch, same noise for every model."""
    seen = []
    handle = policy.adapter.decoder.register_forward_pre_hook(lambda _m, args: seen.append(args[0].detach().clone()))
    try:
        with torch.no_grad():
            for i, batch in enumerate(batches):
                torch.manual_seed(i)
                policy.forward(
                    batch
                )  # (the wrapper: its router reads the probe first where the base embeds actions first)
    finally:
        handle.remove()
    return torch.cat([x.flatten(0, -2) for x in seen])


def test_each_stage_leaves_a_consolidated_skill_checkpoint(runs):
    flip, pick = last_checkpoint(runs["out"] / "flip"), last_checkpoint(runs["out"] / "pick")
    s1, s2 = state(flip), state(pick)
    assert s1["skills"] == [] and s1["stage"]["skill"] == "flip" and s1["stage"]["steps"] == STAGE_STEPS
    assert [r["name"] for r in s2["skills"]] == ["flip"] and s2["stage"]["skill"] == "pick"
    record = s2["skills"][0]
    assert record["metadata"]["dataset"]["repo_id"] == "orthoskill/flip" and record["metadata"]["steps"] == STAGE_STEPS
    # the default recipe: the VLM's adapters orthogonal and merged (its bases grow), the ActionHead's routed per skill
    assert record["added_dims_by_role"]["vlm"] > 0 and record["added_dims_by_role"]["action_head"] == 0
    # the run's bookkeeping cost is on record: both gradient passes, the SVDs, the adapters' install, the headroom
    # report and the training loop it is set against
    timing = record["metadata"]["timing_s"]
    assert set(timing) == {
        "pre_gradient_pass",
        "pre_svd",
        "adapter_install",
        "gradient_headroom",
        "post_gradient_pass",
        "post_svd",
        "training_loop",
    }
    assert all(v > 0 for v in timing.values()) and record["metadata"]["post_skill_passes"] >= 1
    assert 0 < record["sor_by_role"]["vlm"] < 1 and record["sor_by_role"]["action_head"] == 0  # no shared head basis
    for name in ("config.json", "model.safetensors", "policy_preprocessor.json", "orthoskill_state.safetensors"):
        assert (pick / name).is_file()
    # what the bases grew from is resolved once (the recipe's: the layers' inputs) and written into the config
    written = json.loads((flip / "config.json").read_text())
    assert (written["recipe"], written["skill_adapters"], written["basis_source"]) == (
        "routed",
        "action_head",
        "activation",
    )
    # Loaded for inference the stage is closed: merged, both skills routable, nothing trainable.
    policy = _load(runs, pick)
    assert policy.config.base.type == runs["kind"]
    assert [r.name for r in policy.adapter.skills] == ["flip", "pick"] and not policy.adapter.in_skill
    assert bool(policy.adapter.decoder.has_routing_basis.all())
    assert not any(isinstance(m, OrthogonalLoraLinear) for m in policy.modules())
    assert "pre-skill gradient pass" in runs["logs"]["stage2"]
    # A base that normalizes with dataset statistics keeps the checkpoint's (stage 1's) at stage 2: the run says so,
    # and the stage-2 checkpoint's processors hold stage 1's statistics, not pick's.
    normalizes = any(mode is not NormalizationMode.IDENTITY for mode in policy.config.normalization_mapping.values())
    assert ("keeping the checkpoint's normalization statistics" in runs["logs"]["stage2"]) == normalizes
    kept, first = checkpoint_statistics(pick), checkpoint_statistics(flip)
    pick_stats = _meta(runs, "pick").stats
    for key in normalized_features(policy.config):
        assert all(np.array_equal(kept[key][stat], first[key][stat]) for stat in first[key])
        assert not np.allclose(kept[key]["mean"], np.asarray(pick_stats[key]["mean"]))


def test_stage_one_expert_and_actionhead_adapters_are_bit_identical_after_stage_two(runs):
    w1 = weights(last_checkpoint(runs["out"] / "flip"))
    w2 = weights(last_checkpoint(runs["out"] / "pick"))
    key = next(k for k in w1 if k.endswith("experts.0"))
    assert torch.equal(w1[key], w2[key])
    routed = [k for k in w1 if k.endswith((".lora_A.0", ".lora_B.0"))]
    assert routed and all(torch.equal(w1[k], w2[k]) for k in routed)
    assert all(k[:-1] + "1" in w2 for k in routed)  # pick has its own slot beside it
    assert not torch.equal(
        w2[key.replace("experts.0", "experts.1")], torch.zeros_like(w2[key.replace("experts.0", "experts.1")])
    )


def test_old_skill_features_drift_far_less_than_with_sequential_lora(runs):
    after_flip = _load(runs, last_checkpoint(runs["out"] / "flip"))
    after_pick = _load(runs, last_checkpoint(runs["out"] / "pick"))
    flip_batches = _batches(after_flip, runs, "flip")
    reference = _decoder_inputs(after_flip, flip_batches)
    ortho_drift = (_decoder_inputs(after_pick, flip_batches) - reference).norm() / reference.norm()

    # Plain sequential LoRA from the same stage-1 model, same layers, rank, lr and steps on pick's data.
    from peft import LoraConfig, inject_adapter_in_model

    seq = copy.deepcopy(after_flip)
    targets = [spec.name for spec in seq.adapter.layers] + [f"{s.name}.base_layer" for s in seq.adapter.routed_layers]
    inject_adapter_in_model(LoraConfig(r=4, lora_alpha=4, target_modules=targets, lora_dropout=0.0), seq.base)
    params = [p for n, p in seq.base.named_parameters() if ".default." in n]  # peft's adapter, not the bank
    assert params and all(p.requires_grad for p in params)
    optimizer = torch.optim.AdamW(params, lr=1e-3, weight_decay=0.0)
    pick_batches = _batches(seq, runs, "pick", n=32, as_trained=True)  # what orthoskill's stage 2 trained on
    seq.train()
    torch.manual_seed(0)
    for step in range(STAGE_STEPS):
        loss, _ = seq.forward(pick_batches[step % len(pick_batches)])
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    seq.eval()
    seq_drift = (_decoder_inputs(seq, flip_batches) - reference).norm() / reference.norm()
    assert seq_drift > 0.02, f"the baseline barely trained (drift {seq_drift:.4f}); the comparison would be void"
    assert ortho_drift < DRIFT_RATIO * seq_drift, (
        f"orthoskill drift {ortho_drift:.4f} vs sequential LoRA {seq_drift:.4f}"
    )


def test_router_sends_each_skill_to_its_own_expert(runs):
    policy = _load(runs, last_checkpoint(runs["out"] / "pick"))
    for expert, skill in enumerate(("flip", "pick")):
        with policy.record_routing() as log:
            for batch in _batches(policy, runs, skill):
                policy.predict_action_chunk({k: v for k, v in batch.items() if k != "action"})
        decisions = torch.cat([d.experts for d in log])
        share = (decisions == expert).float().mean().item()
        assert share >= 0.9, f"{skill}: only {share:.0%} of decoder calls routed to expert {expert}"


def test_checkpoint_reloads_and_predicts_the_same_actions(runs, tmp_path):
    policy = _load(runs, last_checkpoint(runs["out"] / "pick"))
    batch = {k: v for k, v in _batches(policy, runs, "flip", n=1)[0].items() if k != "action"}
    torch.manual_seed(0)
    expected = policy.predict_action_chunk(batch)
    policy.save_pretrained(tmp_path / "again")
    reloaded = _load(runs, tmp_path / "again")
    torch.manual_seed(0)
    assert torch.equal(reloaded.predict_action_chunk(batch), expected)


def test_resume_continues_the_stage_as_exactly_as_lerobot_resumes_its_own_policies(runs):
    out, half = runs["out"], runs["half"]
    log = runs["logs"]["resumed"]
    assert "resuming skill 'flip'" in log and "pre-skill gradient pass" not in log
    mid = weights(out / "flip" / "checkpoints" / half / "pretrained_model")
    resumed = weights(last_checkpoint(out / "flip_resumed"))
    straight = weights(last_checkpoint(out / "flip"))
    lora_a = [k for k in mid if "lora_A" in k]
    assert lora_a and all(torch.equal(mid[k], resumed[k]) for k in lora_a), "resume changed A"
    assert state(last_checkpoint(out / "flip_resumed"))["stage"]["steps"] == STAGE_STEPS

    def gap(a, b):
        return max((a[k].float() - b[k].float()).abs().max().item() for k in a)

    moved = gap(straight, mid)
    ours = gap(resumed, straight)
    # LeRobot 0.6.1's resume is not exact for any policy (its RNG ends one draw ahead and accelerate restarts the
    # data order at epoch 0: docs/design.md, "Resume exactness"); ours must be no worse than its plain resume ...
    lerobot = gap(weights(last_checkpoint(out / "plain_resumed")), weights(last_checkpoint(out / "plain")))
    assert moved > 0
    assert ours <= max(2 * lerobot, 1e-6), (
        f"resume gap {ours:.2e} vs LeRobot's own {lerobot:.2e} (training moved {moved:.2e})"
    )
    # ... and with those two closed, bit-exact: the plugin restores everything it owns, and draws nothing
    exact = weights(last_checkpoint(out / "flip_exact"))
    assert exact.keys() == straight.keys()
    differ = [k for k in straight if not torch.equal(exact[k], straight[k])]
    assert not differ, (
        f"{len(differ)} tensors differ after an exact resume, e.g. {differ[:3]} (gap {gap(exact, straight):.2e})"
    )


def test_lerobot_eval_runs_the_stage_two_checkpoint_in_the_bundled_env(runs):
    info = json.loads((runs["out"] / "eval" / "eval_info.json").read_text())
    overall = info.get("overall", info)
    assert overall["n_episodes"] == 1 and 0.0 <= overall["pc_success"] <= 100.0


def test_orthoskill_info_describes_the_stage_two_checkpoint(runs):
    assert runs["info"].returncode == 0, runs["info"].stderr
    summary = json.loads(runs["info"].stdout)
    assert [s["name"] for s in summary["skills"]] == ["flip", "pick"]
    assert summary["base"]["type"] == runs["kind"]
    assert all(steps and "device_processor" in steps for steps in summary["processors"].values())


def test_the_stage_two_checkpoint_verifies_complete(runs):
    """lerobot-train's checkpoint: both tensor files match their digests and save id, processors present."""
    verify = runs["verify"]
    assert verify.returncode == 0, verify.stdout + verify.stderr
    assert "ok model.safetensors" in verify.stdout and "ok orthoskill_state.safetensors" in verify.stdout
    assert "INCOMPLETE" not in verify.stdout
