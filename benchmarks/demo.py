"""``orthoskill-demo``: learn skills one after another on a small offline X-VLA, with no replay.

A one-minute tour of the lifecycle without the sim (the benchmark on the bundled MuJoCo envs is
``orthoskill-bench``): it builds a tiny random-init LeRobot X-VLA (offline, CPU), makes one synthetic
dataset per skill (each skill has its own instruction, camera tint and action trajectory, i.e. its own
action distribution) and runs the OrthoSkill lifecycle on each in turn — pre-skill gradient pass,
orthogonal LoRA + new decoder expert, training of B and the expert only, merge, post-skill pass,
basis growth. After every stage it measures the action error of every skill learned so far on
held-out samples (an offline retention matrix: row = after stage i, column = skill j, lower is
better) and how the router assigns them, then prints SOR and m_k per role. Everything printed is
measured by this run.

    orthoskill-demo                 # defaults: 3 skills, 300 steps each, routing basis of 3
    orthoskill-demo --steps 200 --skills 3 --seed 1 --json out.json
"""

from __future__ import annotations

import argparse
import math
import tempfile
import time
from pathlib import Path

import torch
from tqdm.auto import tqdm

from .common import write_json

SKILLS = (
    ("flip", "flip the cup upright", (1.0, 0.2, 0.2)),
    ("pick", "pick up the apple and place it on the plate", (0.2, 1.0, 0.2)),
    ("push", "push the tripod onto the sponge", (0.2, 0.2, 1.0)),
    ("press", "press two buttons in sequence", (1.0, 1.0, 0.2)),
)


def skill_trajectory(index: int, chunk: int, action_dim: int) -> torch.Tensor:
    """A distinct smooth action pattern per skill (chunk × action_dim)."""
    t = torch.linspace(0, 1, chunk).unsqueeze(1)
    dims = torch.arange(action_dim, dtype=torch.float32).unsqueeze(0)
    return 0.8 * torch.sin(2 * math.pi * (t * (index + 1) + dims / action_dim + 0.25 * index))


def make_batch(index: int, cfg, batch_size: int, generator: torch.Generator, preprocessor) -> dict:
    _, instruction, tint = SKILLS[index]
    image_key = next(iter(cfg.image_features))
    _, h, w = cfg.image_features[image_key].shape
    color = torch.tensor(tint).view(1, 3, 1, 1)
    images = (0.6 * color + 0.4 * torch.rand(batch_size, 3, h, w, generator=generator)).clamp(0, 1)
    action_dim = cfg.output_features["action"].shape[0]
    state_dim = cfg.robot_state_feature.shape[0]
    actions = skill_trajectory(index, cfg.chunk_size, action_dim).expand(batch_size, -1, -1)
    raw = {
        image_key: images,
        "observation.state": 0.1 * torch.randn(batch_size, state_dim, generator=generator) + 0.3 * index,
        "action": actions + 0.02 * torch.randn(actions.shape, generator=generator),
        "task": [instruction] * batch_size,
    }
    return preprocessor(raw)


def evaluate(policy, adapter, batches: list[dict], index: int, chunk: int, action_dim: int) -> tuple[float, float]:
    """Action MSE against the skill's trajectory, and the share of decoder calls routed to its expert."""
    target = skill_trajectory(index, chunk, action_dim)
    errors, routed, calls = [], 0, 0
    with adapter.decoder.record_routing() as log:
        for batch in batches:
            inputs = {k: v for k, v in batch.items() if k != "action"}
            actions = policy.predict_action_chunk(inputs)[..., :action_dim]
            errors.append((actions - target).square().mean().item())
    for decision in log:
        routed += int((decision.experts == index).sum())
        calls += decision.experts.numel()
    return sum(errors) / len(errors), (routed / calls if calls else float("nan"))


def run(
    steps: int, num_skills: int, seed: int, batch_size: int, rank: int, lr: float, n_basis: int | None, workdir: Path
) -> dict:
    from lerobot.policies.xvla.processor_xvla import make_xvla_pre_post_processors

    from lerobot_orthoskill import OrthoSkillAdapter
    from lerobot_policy_orthoskill.role_maps import resolve_roles
    from orthoskill_bench.fixtures.tiny_bases import build_tiny_xvla

    if not 1 <= num_skills <= len(SKILLS):
        raise SystemExit(f"--skills must be between 1 and {len(SKILLS)}")
    policy = build_tiny_xvla(workdir, seed=seed)
    cfg = policy.config
    preprocessor, _ = make_xvla_pre_post_processors(cfg)
    role_map, min_dims = resolve_roles("xvla", policy)
    # the plugin's default router: the affine rule on the frozen features (the first adapted layer's input)
    adapter = OrthoSkillAdapter.from_role_map(
        policy, role_map, min_dims, rank=rank, n_basis=n_basis, routing_features="probe"
    )
    action_dim = cfg.output_features["action"].shape[0]
    generator = torch.Generator().manual_seed(seed)
    held_out = {
        j: [make_batch(j, cfg, batch_size, generator, preprocessor) for _ in range(2)] for j in range(num_skills)
    }

    def loss_fn(batch):
        return policy.forward(batch)[0]

    errors = [[float("nan")] * num_skills for _ in range(num_skills)]
    routing = [[float("nan")] * num_skills for _ in range(num_skills)]
    stages = []
    for i in range(num_skills):
        name = SKILLS[i][0]
        train_data = [make_batch(i, cfg, batch_size, generator, preprocessor) for _ in range(8)]
        started = time.perf_counter()
        adapter.begin_skill(name, adapter.learn_skill_gradients("pre", train_data, loss_fn))
        optimizer = torch.optim.AdamW(adapter.trainable_parameters().values(), lr=lr, weight_decay=0.0)
        policy.train()
        for step in tqdm(range(steps), desc=f"skill {i + 1}/{num_skills}: {name}", leave=False):
            loss = loss_fn(train_data[step % len(train_data)])
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
        policy.eval()
        adapter.merge_adapters()
        record = adapter.end_skill(adapter.learn_skill_gradients("post", train_data, loss_fn), {"steps": steps})
        for j in range(i + 1):
            errors[i][j], routing[i][j] = evaluate(policy, adapter, held_out[j], j, cfg.chunk_size, action_dim)
        stages.append({**record.to_dict(), "seconds": time.perf_counter() - started, "final_train_loss": loss.item()})
    return {
        "skills": [s[0] for s in SKILLS[:num_skills]],
        "action_mse": errors,
        "routing_accuracy": routing,
        "stages": stages,
        "adapted_layers": {role.value: sum(1 for layer in adapter.layers if layer.role is role) for role in min_dims},
        "config": {"steps": steps, "seed": seed, "batch_size": batch_size, "rank": rank, "lr": lr, "n_basis": n_basis},
    }


def format_report(result: dict) -> str:
    names = result["skills"]
    lines = [
        "Offline retention matrix: action MSE on held-out samples (row: after stage, column: skill; lower is better)"
    ]
    lines.append("stage        " + "".join(f"{n:>10}" for n in names))
    for i, row in enumerate(result["action_mse"]):
        lines.append(f"{i + 1}: {names[i]:<9}" + "".join(f"{v:>10.4f}" if v == v else f"{'—':>10}" for v in row))
    lines.append("Router: share of decoder calls sent to the skill's own expert")
    for i, row in enumerate(result["routing_accuracy"]):
        lines.append(f"{i + 1}: {names[i]:<9}" + "".join(f"{v:>10.2f}" if v == v else f"{'—':>10}" for v in row))
    lines.append(f"Adapted layers per role: {result['adapted_layers']}")
    for stage in result["stages"]:
        lines.append(
            f"stage {stage['index'] + 1} ({stage['name']}): m_k per role {stage['added_dims_by_role']}, "
            f"SOR per role {{{', '.join(f'{k}: {v:.3f}' for k, v in stage['sor_by_role'].items())}}}, "
            f"routing rank {stage['routing_rank']}, {stage['seconds']:.1f}s"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--steps", type=int, default=300, help="training steps per skill (default 300)")
    parser.add_argument("--skills", type=int, default=3, help="number of skills, 1-4 (default 3)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--rank", type=int, default=8, help="LoRA rank (default 8; the tiny base is 64 wide)")
    parser.add_argument("--lr", type=float, default=3e-3)
    # 3 of the tiny base's 64 decoder-input dims per skill (~5 %), near the paper's 20 of 1024 (~2 %);
    # the default of the policy type (the action dim, here 15 = 23 % per skill) makes skills' bases overlap.
    parser.add_argument("--n-basis", type=int, default=3, help="routing basis size per skill (default 3)")
    parser.add_argument("--json", type=Path, default=None, help="also write the measured results here")
    args = parser.parse_args(argv)
    if args.steps <= 0 or args.batch_size <= 0:
        parser.error("--steps and --batch-size must be positive")
    with tempfile.TemporaryDirectory() as workdir:
        result = run(
            args.steps, args.skills, args.seed, args.batch_size, args.rank, args.lr, args.n_basis, Path(workdir)
        )
    print(format_report(result))
    if args.json is not None:
        write_json(args.json, result)  # atomic: no half-written file on interruption


if __name__ == "__main__":
    main()
