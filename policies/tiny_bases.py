"""Small LeRobot X-VLA bases built offline on CPU (random init, local tokenizer, no hub).

They are real ``XVLAPolicy`` instances with real Florence-2 / SoftPromptedTransformer modules, only
narrow and shallow, so tests, the demo and the CPU benchmark presets run in seconds on two cores.
:func:`write_xvla_base` saves one as a normal LeRobot pretrained folder (``config.json``,
``model.safetensors``, ``policy_preprocessor.json`` / ``policy_postprocessor.json``) that
``--policy.base_path`` and ``lerobot-train --policy.path`` accept.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

TOKENIZER_WORDS = (
    "flip the cup upright pick up apple and place it on plate push tripod onto sponge press two buttons "
    "in sequence reach touch target red green blue left right a to of with orange block fingers lift tap button"
)


def write_word_tokenizer(directory: str | Path, words: str = TOKENIZER_WORDS, vocab_size: int = 200) -> Path:
    """A BART-style word-level tokenizer built with the ``tokenizers`` library, saved for AutoTokenizer."""
    from tokenizers import Tokenizer, models, pre_tokenizers, processors, trainers
    from transformers import PreTrainedTokenizerFast

    directory = Path(directory)
    tokenizer = Tokenizer(models.WordLevel(unk_token="<unk>"))
    tokenizer.pre_tokenizer = pre_tokenizers.Whitespace()
    trainer = trainers.WordLevelTrainer(vocab_size=vocab_size, special_tokens=["<s>", "<pad>", "</s>", "<unk>"])
    tokenizer.train_from_iterator([words.lower(), words.upper(), words.title()], trainer)
    tokenizer.post_processor = processors.TemplateProcessing(
        single="<s> $A </s>", special_tokens=[("<s>", tokenizer.token_to_id("<s>")), ("</s>", tokenizer.token_to_id("</s>"))]
    )
    fast = PreTrainedTokenizerFast(
        tokenizer_object=tokenizer, bos_token="<s>", eos_token="</s>", pad_token="<pad>", unk_token="<unk>"
    )
    fast.save_pretrained(directory)
    return directory


TINY_XVLA: dict[str, Any] = {
    "hidden_size": 64,
    "depth": 2,
    "num_heads": 2,
    "num_domains": 2,
    "len_soft_prompts": 4,
    "chunk_size": 8,
    "n_action_steps": 8,
    "num_denoising_steps": 4,
    "tokenizer_max_length": 16,
    "max_len_seq": 128,
}


def tiny_florence_config(text_dim: int = 64, vision_dim: int = 32, vocab_size: int = 200) -> dict[str, Any]:
    return {
        "vision_config": {
            "embed_dim": [vision_dim] * 4,
            "depths": [1] * 4,
            "num_heads": [2] * 4,
            "num_groups": [2] * 4,
            "projection_dim": text_dim,
            "max_position_embeddings": 50,
            "max_temporal_embeddings": 10,
        },
        "text_config": {
            "d_model": text_dim,
            "encoder_layers": 1,
            "decoder_layers": 1,
            "encoder_attention_heads": 2,
            "decoder_attention_heads": 2,
            "encoder_ffn_dim": 2 * text_dim,
            "decoder_ffn_dim": 2 * text_dim,
            "vocab_size": vocab_size,
        },
    }


def tiny_xvla_config(
    tokenizer_dir: str | Path,
    input_features: dict | None = None,
    output_features: dict | None = None,
    image_size: int = 32,
    state_dim: int = 8,
    action_dim: int = 15,
    **overrides: Any,
):
    """An ``XVLAConfig`` for a ~0.4 M-parameter X-VLA (``action_mode='auto'``: real action dim kept)."""
    from lerobot.configs import FeatureType, PolicyFeature
    from lerobot.policies.xvla.configuration_xvla import XVLAConfig

    if input_features is None:
        input_features = {
            "observation.images.wrist": PolicyFeature(FeatureType.VISUAL, (3, image_size, image_size)),
            "observation.state": PolicyFeature(FeatureType.STATE, (state_dim,)),
        }
    if output_features is None:
        output_features = {"action": PolicyFeature(FeatureType.ACTION, (action_dim,))}
    kwargs = {
        **TINY_XVLA,
        "florence_config": tiny_florence_config(),
        "tokenizer_name": str(tokenizer_dir),
        "action_mode": "auto",
        "max_action_dim": 20,
        "max_state_dim": 32,
        "device": "cpu",
        "input_features": dict(input_features),
        "output_features": dict(output_features),
        **overrides,
    }
    return XVLAConfig(**kwargs)


def build_tiny_xvla(workdir: str | Path, seed: int = 0, **config_overrides: Any):
    """A random-init tiny ``XVLAPolicy``; writes its tokenizer under ``workdir/tokenizer``."""
    import torch
    from lerobot.policies.xvla.modeling_xvla import XVLAPolicy

    tokenizer_dir = Path(workdir) / "tokenizer"
    if not (tokenizer_dir / "tokenizer.json").exists():
        write_word_tokenizer(tokenizer_dir)
    torch.manual_seed(seed)
    return XVLAPolicy(tiny_xvla_config(tokenizer_dir, **config_overrides))


def write_xvla_base(policy, directory: str | Path, dataset_stats: dict | None = None,
                    embodiment_normalization: bool = False) -> Path:
    """Save ``policy`` with its LeRobot pre/post processors as a pretrained folder.

    ``embodiment_normalization`` adds the bundled robot's fixed state/action normalization
    (:mod:`lerobot_orthoskill_envs.normalization`) to the pipelines, for bases of the bundled envs."""
    from lerobot.policies.xvla.processor_xvla import make_xvla_pre_post_processors

    directory = Path(directory)
    policy.save_pretrained(directory)
    pre, post = make_xvla_pre_post_processors(policy.config, dataset_stats=dataset_stats)
    if embodiment_normalization:
        from lerobot_orthoskill_envs.normalization import add_embodiment_normalization

        state = policy.config.input_features["observation.state"].shape[0]
        action = policy.config.output_features["action"].shape[0]
        add_embodiment_normalization(pre, post, state, action)
    pre.save_pretrained(directory)
    post.save_pretrained(directory)
    return directory


#: Two synthetic skills for tests and the demo: distinct instructions, scenes and action patterns.
SYNTHETIC_SKILLS: dict[str, dict[str, Any]] = {
    "flip": {"task": "flip the cup upright", "color": (0.8, 0.2, 0.1), "seed": 11},
    "pick": {"task": "pick up apple and place it on plate", "color": (0.1, 0.3, 0.9), "seed": 22},
    "push": {"task": "push tripod onto sponge", "color": (0.2, 0.8, 0.2), "seed": 33},
}


def write_skill_dataset(
    root: str | Path,
    skill: str,
    repo_id: str | None = None,
    episodes: int = 4,
    frames: int = 16,
    image_size: int = 32,
    state_dim: int = 8,
    action_dim: int = 15,
    fps: int = 10,
):
    """A LeRobotDataset v3 (image frames, no video) of one synthetic skill, made with LeRobot's writer API.

    Each skill has its own instruction, scene colour and a fixed nonlinear state→action map
    (``a = tanh(W_k s) + c_k``), so skills differ clearly in both observations and actions.
    """
    import numpy as np
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    spec = SYNTHETIC_SKILLS[skill]
    features = {
        "observation.images.wrist": {"dtype": "image", "shape": (image_size, image_size, 3), "names": ["height", "width", "channels"]},
        "observation.state": {"dtype": "float32", "shape": (state_dim,), "names": None},
        "action": {"dtype": "float32", "shape": (action_dim,), "names": None},
    }
    dataset = LeRobotDataset.create(
        repo_id or f"orthoskill/{skill}", fps=fps, features=features, root=root, robot_type="synthetic", use_videos=False
    )
    rng = np.random.default_rng(spec["seed"])
    mixing = rng.normal(size=(action_dim, state_dim)).astype(np.float32)
    offset = rng.uniform(-0.8, 0.8, size=action_dim).astype(np.float32)
    color = np.asarray(spec["color"], dtype=np.float32)
    for _ in range(episodes):
        state = rng.normal(size=state_dim).astype(np.float32)
        for _ in range(frames):
            state = (0.9 * state + 0.3 * rng.normal(size=state_dim)).astype(np.float32)
            image = np.clip(color + 0.1 * rng.normal(size=(image_size, image_size, 3)), 0, 1)
            row = int((np.tanh(state[0]) + 1) / 2 * (image_size - 8))
            image[row : row + 8, 4:12] = 1.0 - color
            dataset.add_frame(
                {
                    "observation.images.wrist": (image * 255).astype(np.uint8),
                    "observation.state": state,
                    "action": (np.tanh(mixing @ state) + offset).astype(np.float32),
                    "task": spec["task"],
                }
            )
        dataset.save_episode()
    dataset.finalize()
    return dataset
