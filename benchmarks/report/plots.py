"""The report's pictures: matplotlib PNGs of the matrices and curves, and a rerun recording of sample rollouts."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from ..config import BenchConfig


# ---------------------------------------------------------------------- plots
def plot_all(summary: dict[str, Any], out: Path) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    continual = {k: v for k, v in summary["methods"].items() if "success_matrices" in v}
    if not continual:
        return written
    order = next(iter(continual.values()))["orderings"][0]
    for kind, key, cmap, fmt in (
        ("success", "success_matrices", "viridis", "{:.0%}"),
        ("retention", "retention_matrices", "magma_r", "{:.2f}"),
    ):
        fig, axes = plt.subplots(1, len(continual), figsize=(3.2 * len(continual), 3.2), squeeze=False)
        for ax, entry in zip(axes[0], continual.values(), strict=True):
            matrix = np.asarray(entry[key][0], dtype=float)
            ax.imshow(
                np.ma.masked_invalid(matrix),
                cmap=cmap,
                vmin=0 if kind == "success" else None,
                vmax=1 if kind == "success" else None,
            )
            for (i, j), v in np.ndenumerate(matrix):
                if not math.isnan(v):
                    ax.text(
                        j,
                        i,
                        fmt.format(v),
                        ha="center",
                        va="center",
                        fontsize=7,
                        color="w" if kind == "success" else "k",
                    )
            ax.set_title(entry["label"], fontsize=8)
            ax.set_xticks(range(len(order)), order, fontsize=7, rotation=30, ha="right")  # the suite's names are long
            ax.set_yticks(range(len(order)), [f"after {s}" for s in order], fontsize=7)
        fig.suptitle(
            "sim success R[i][j]" if kind == "success" else "held-out action FVU (lower is better)", fontsize=9
        )
        fig.tight_layout()
        path = out / f"{kind}_matrices.png"
        fig.savefig(path, dpi=120)
        plt.close(fig)
        written.append(path.name)
    fig, (left, right) = plt.subplots(1, 2, figsize=(9, 3.4))
    for entry in continual.values():
        sr = np.asarray(entry["success_matrices"], dtype=float)  # orderings × K × K
        mse = np.asarray(entry["retention_matrices"], dtype=float)
        stages = range(1, sr.shape[1] + 1)
        left.plot(stages, np.nanmean(np.nanmean(sr, axis=2), axis=0), marker="o", label=entry["label"])
        right.plot(stages, np.nanmean(np.nanmean(mse, axis=2), axis=0), marker="o", label=entry["label"])
    left.set(xlabel="stage", ylabel="mean success over learned skills", ylim=(-0.05, 1.05))
    right.set(xlabel="stage", ylabel="mean held-out FVU over learned skills")
    right.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "average_over_stages.png", dpi=120)
    plt.close(fig)
    written.append("average_over_stages.png")
    sor = {name: e["sor_curves"][0] for name, e in continual.items() if e["sor_curves"] and e["sor_curves"][0]}
    if sor:
        fig, ax = plt.subplots(figsize=(5, 3.4))
        for name, curves in sor.items():
            for role, values in curves.items():
                ax.plot(
                    range(1, len(values) + 1),
                    values,
                    marker="o",
                    linestyle="-" if role == "vlm" else "--",
                    label=f"{continual[name]['label']} · {role}",
                )
        ax.set(xlabel="stage", ylabel="SOR", ylim=(0, 1))
        ax.legend(fontsize=6)
        fig.tight_layout()
        fig.savefig(out / "sor_curves.png", dpi=120)
        plt.close(fig)
        written.append("sor_curves.png")
    routed = {name: e for name, e in continual.items() if "routing_confusion" in e}
    if routed:
        fig, axes = plt.subplots(1, len(routed), figsize=(3.4 * len(routed), 3.2), squeeze=False)
        for ax, entry in zip(axes[0], routed.values(), strict=True):
            matrix = np.asarray(entry["routing_confusion"][0])
            ax.imshow(matrix, cmap="Blues", vmin=0, vmax=1)
            for (i, j), v in np.ndenumerate(matrix):
                ax.text(j, i, f"{v:.0%}", ha="center", va="center", fontsize=7)
            ax.set_title(f"{entry['label']}: routing", fontsize=8)
            ax.set_xticks(range(len(order)), [f"expert {s}" for s in order], fontsize=6, rotation=30)
            ax.set_yticks(range(len(order)), order, fontsize=7)
        fig.tight_layout()
        fig.savefig(out / "routing_confusion.png", dpi=120)
        plt.close(fig)
        written.append("routing_confusion.png")
    return written


# ---------------------------------------------------------------------- rerun
def record_rollouts(checkpoint: Path, skills: list[str], cfg: BenchConfig, path: Path) -> int:
    """One sim episode per skill with the final orthoskill checkpoint, in rerun: both cameras, the tcp
    command, and the decoder expert the router picked at each step."""
    import rerun as rr
    import torch
    from lerobot.envs.utils import preprocess_observation

    from lerobot_orthoskill_envs.spec import EPISODE_LIMITS

    from ..evaluate import env_config, load_policy

    recording = rr.RecordingStream("orthoskill-bench")
    recording.save(str(path))
    frames = 0
    for skill in skills:
        env_cfg = env_config(skill, cfg.image_size, cfg.obs_type, cfg.spread)
        policy, pre, post = load_policy(checkpoint, env_cfg, cfg.device)
        env_pre, env_post = env_cfg.get_env_processors()
        vec = next(iter(next(iter(env_cfg.create_envs(n_envs=1).values())).values()))
        observation, _ = vec.reset(seed=cfg.eval_seed)
        policy.reset()
        instruction = vec.call("task_description")[0]
        decoder = policy.adapter.decoder
        for step in range(EPISODE_LIMITS[skill]):
            rr.set_time("step", sequence=step, recording=recording)
            for camera, image in observation["pixels"].items():
                recording.log(f"{skill}/cameras/{camera}", rr.Image(image[0]))
            batch = preprocess_observation(observation)
            batch["task"] = [instruction]
            with torch.no_grad(), decoder.record_routing() as log:
                action = post(policy.select_action(pre(env_pre(batch))))
            if log:
                recording.log(f"{skill}/routed_expert", rr.Scalars(float(log[-1].experts[0])))
            action = env_post({"action": action})["action"]
            recording.log(f"{skill}/tcp_command", rr.Points3D([action[0, :3].tolist()], radii=0.01))
            observation, _, terminated, truncated, info = vec.step(action.cpu().numpy())
            frames += 1
            if terminated[0] or truncated[0]:
                recording.log(f"{skill}/success", rr.TextDocument(str(bool(info.get("is_success", [False])[0]))))
                break
        vec.close()
    recording.flush()
    return frames
