"""Tiny, random-init, fully offline builders for LeRobot 0.6.1 SmolVLA / pi0 / pi0.5 policies.

Nothing here touches the Hugging Face hub:

* SmolVLA: ``vlm_model_name`` is pointed at a local folder written by :func:`write_tiny_smolvlm_dir`
  (tiny ``SmolVLMConfig`` + byte-level BPE tokenizer built with ``tokenizers`` + ``SmolVLMProcessor``
  assembled in code).  ``load_vlm_weights=False`` so the VLM is random-init from that config.
* pi0 / pi0.5: the gemma sizes are hard-coded (``get_gemma_config`` only knows gemma_300m / gemma_2b,
  SigLIP vision + vocab 257152 + projection_dim 2048 are hard-coded in ``PaliGemmaWithExpertModel``).
  :func:`tiny_pi_patches` monkeypatches three module globals of ``modeling_pi0`` / ``modeling_pi05``
  during construction so a tiny instance can be built on CPU; with ``tiny=False`` the real-size model
  is built on the ``meta`` device (no memory) for inspecting names / shapes.

Used by tests/test_role_maps_lerobot.py.
"""

from __future__ import annotations

import contextlib
import pathlib
from collections import OrderedDict

import torch

IMG_KEY = "observation.images.wrist"
STATE_DIM = 8
ACTION_DIM = 6
IMG_SIZE = 32  # tiny SigLIP: image_size 32, patch 8 -> 16 patches; SmolVLM pixel-shuffle x2 -> 4 tokens


# ----------------------------------------------------------------------------------------------------
# Shared helpers
# ----------------------------------------------------------------------------------------------------
SMOLVLM_SPECIAL = {
    "bos_token": "<|im_start|>",
    "eos_token": "<end_of_utterance>",
    "pad_token": "<|im_end|>",
    "unk_token": "<|endoftext|>",
}
SMOLVLM_EXTRA = {  # named extra special tokens -> tokenizer.<name> / tokenizer.<name>_id attributes
    "fake_image_token": "<fake_token_around_image>",
    "image_token": "<image>",
    "global_image_token": "<global-img>",
    "end_of_utterance_token": "<end_of_utterance>",
}


def build_byte_level_tokenizer(special: dict[str, str], extra: dict[str, str] | None = None, **kw):
    """Build a transformers PreTrainedTokenizerFast from scratch (byte-level BPE, 256 byte tokens,
    no merges, so it can encode any text) plus the given special tokens. Fully offline."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers
    from tokenizers.pre_tokenizers import ByteLevel
    from transformers import PreTrainedTokenizerFast

    alphabet = ByteLevel.alphabet()
    vocab = {ch: i for i, ch in enumerate(sorted(alphabet))}
    tok = Tokenizer(models.BPE(vocab=vocab, merges=[], unk_token=None))
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    all_special = list(OrderedDict.fromkeys([*special.values(), *(extra or {}).values()]))
    tok.add_special_tokens(all_special)
    kwargs = dict(special)
    if extra:
        kwargs["extra_special_tokens"] = dict(extra)
    kwargs.update(kw)
    return PreTrainedTokenizerFast(tokenizer_object=tok, **kwargs)


def random_batch(policy, bsize: int = 2, seq_len: int = 6, vocab: int | None = None, with_action=True):
    """Random already-preprocessed batch (what the policy pre-processor would emit)."""
    cfg = policy.config
    b = {
        IMG_KEY: torch.rand(bsize, 3, IMG_SIZE, IMG_SIZE),
        "observation.state": torch.randn(bsize, STATE_DIM),
        "observation.language.tokens": torch.randint(0, vocab or 200, (bsize, seq_len)),
        "observation.language.attention_mask": torch.ones(bsize, seq_len, dtype=torch.bool),
    }
    if with_action:
        b["action"] = torch.randn(bsize, cfg.chunk_size, ACTION_DIM)
    return b


def _features():
    from lerobot.configs import FeatureType, PolicyFeature

    inp = {
        IMG_KEY: PolicyFeature(type=FeatureType.VISUAL, shape=(3, IMG_SIZE, IMG_SIZE)),
        "observation.state": PolicyFeature(type=FeatureType.STATE, shape=(STATE_DIM,)),
    }
    out = {"action": PolicyFeature(type=FeatureType.ACTION, shape=(ACTION_DIM,))}
    return inp, out


# ----------------------------------------------------------------------------------------------------
# SmolVLA
# ----------------------------------------------------------------------------------------------------
def write_tiny_smolvlm_dir(
    out_dir: pathlib.Path,
    text_hidden: int = 64,
    text_layers: int = 4,
    heads: int = 4,
    kv_heads: int = 2,
    vision_hidden: int = 32,
    vision_layers: int = 2,
    image_size: int = IMG_SIZE,
    patch_size: int = 8,
    scale_factor: int = 2,
) -> pathlib.Path:
    """Write a local "hub-like" SmolVLM folder: config.json (SmolVLMConfig with tiny llama text config and
    tiny SmolVLM vision config), tokenizer files and processor/image-processor/video-processor configs.
    ``AutoConfig.from_pretrained``, ``AutoProcessor.from_pretrained`` and ``AutoTokenizer.from_pretrained``
    all load from it offline."""
    from transformers import LlamaConfig, SmolVLMConfig, SmolVLMProcessor
    from transformers.models.smolvlm.configuration_smolvlm import SmolVLMVisionConfig
    from transformers.models.smolvlm.image_processing_smolvlm import SmolVLMImageProcessor
    from transformers.models.smolvlm.video_processing_smolvlm import SmolVLMVideoProcessor

    out_dir = pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    tok = build_byte_level_tokenizer(SMOLVLM_SPECIAL, SMOLVLM_EXTRA, model_max_length=2048)
    vocab_size = len(tok)
    text_cfg = LlamaConfig(
        vocab_size=vocab_size,
        hidden_size=text_hidden,
        intermediate_size=2 * text_hidden,
        num_hidden_layers=text_layers,
        num_attention_heads=heads,
        num_key_value_heads=kv_heads,
        head_dim=text_hidden // heads,
        max_position_embeddings=512,
        rms_norm_eps=1e-5,
        pad_token_id=tok.pad_token_id,
        bos_token_id=tok.bos_token_id,
        eos_token_id=tok.eos_token_id,
    )
    vis_cfg = SmolVLMVisionConfig(
        hidden_size=vision_hidden,
        intermediate_size=2 * vision_hidden,
        num_hidden_layers=vision_layers,
        num_attention_heads=2,
        image_size=image_size,
        patch_size=patch_size,
    )
    cfg = SmolVLMConfig(
        text_config=text_cfg,
        vision_config=vis_cfg,
        scale_factor=scale_factor,
        image_token_id=tok.convert_tokens_to_ids("<image>"),
        pad_token_id=tok.pad_token_id,
    )
    cfg.save_pretrained(out_dir)
    image_seq_len = (image_size // patch_size) ** 2 // scale_factor**2
    img_proc = SmolVLMImageProcessor(
        do_resize=True,
        size={"longest_edge": image_size},
        max_image_size={"longest_edge": image_size},
        do_image_splitting=False,
    )
    vid_proc = SmolVLMVideoProcessor(
        size={"longest_edge": image_size}, max_image_size={"longest_edge": image_size}
    )
    proc = SmolVLMProcessor(
        image_processor=img_proc, tokenizer=tok, video_processor=vid_proc, image_seq_len=image_seq_len
    )
    proc.save_pretrained(out_dir)
    return out_dir


def tiny_smolvla_config(vlm_dir: pathlib.Path, **overrides):
    """SmolVLAConfig pointing at the local tiny VLM folder (random init, CPU, small chunk)."""
    from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig

    inp, out = _features()
    kw = dict(
        vlm_model_name=str(vlm_dir),
        load_vlm_weights=False,  # True would call AutoModelForImageTextToText.from_pretrained (needs weights)
        device="cpu",
        chunk_size=4,
        n_action_steps=4,
        num_steps=2,
        max_state_dim=32,
        max_action_dim=32,
        resize_imgs_with_padding=(IMG_SIZE, IMG_SIZE),  # must match vision_config.image_size
        num_vlm_layers=4,
        num_expert_layers=-1,
        self_attn_every_n_layers=2,
        expert_width_multiplier=0.75,
        tokenizer_max_length=16,
        input_features=inp,
        output_features=out,
    )
    kw.update(overrides)
    return SmolVLAConfig(**kw)


def build_tiny_smolvla(workdir: pathlib.Path, **overrides):
    """Build a tiny random-init SmolVLAPolicy on CPU, fully offline.

    Writes ``workdir/tiny_smolvlm`` (see :func:`write_tiny_smolvlm_dir`) and sets
    ``config.vlm_model_name`` to it. ``make_smolvla_pre_post_processors(policy.config)`` then works offline
    too (its TokenizerProcessorStep does ``AutoTokenizer.from_pretrained(vlm_model_name)``).
    """
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy

    vlm_dir = write_tiny_smolvlm_dir(pathlib.Path(workdir) / "tiny_smolvlm")
    cfg = tiny_smolvla_config(vlm_dir, **overrides)
    return SmolVLAPolicy(cfg)


# ----------------------------------------------------------------------------------------------------
# pi0 / pi0.5
# ----------------------------------------------------------------------------------------------------
# Tiny gemma sizes. VLM (paligemma LM) and expert must share depth, num_heads, num_kv_heads and head_dim
# (their q/k/v are concatenated in one joint attention); only width / mlp_dim may differ.
TINY_PI = dict(
    vlm_width=64, vlm_mlp=128, expert_width=32, expert_mlp=64, depth=2, heads=8, kv_heads=1, head_dim=8,  # heads=8, kv=1 hard-coded in compute_layer_complete
    vision_hidden=32, vision_mlp=64, vision_layers=2, vision_heads=2, patch=8, vocab=512,
)


@contextlib.contextmanager
def tiny_pi_patches(modeling_module, sizes: dict | None = None):
    """Temporarily monkeypatch ``modeling_pi0`` or ``modeling_pi05`` so that PI0Policy / PI05Policy build tiny.

    Patched module globals (restored on exit):
      * ``get_gemma_config``: "gemma_2b" -> tiny VLM gemma, "gemma_300m" -> tiny expert gemma.
      * ``PaliGemmaForConditionalGenerationWithPiGemma``: wrapper that, before construction, shrinks the
        hard-coded SigLIP vision config (1152 hidden / 27 layers / intermediate 4304 / patch 14), sets
        ``projection_dim`` = tiny VLM width (hard-coded 2048) and shrinks the 257152 vocab.
      * ``PiGemmaForCausalLM`` (expert): shrinks its 257152 vocab (its lm_head is vocab x width).
    The resulting module *names* are identical to the real model's.
    """
    s = dict(TINY_PI, **(sizes or {}))
    m = modeling_module
    orig = (m.get_gemma_config, m.PaliGemmaForConditionalGenerationWithPiGemma, m.PiGemmaForCausalLM)
    GemmaCfg = m.GemmaConfig

    def get_gemma_config(variant):
        if variant == "gemma_2b":
            return GemmaCfg(s["vlm_width"], s["depth"], s["vlm_mlp"], s["heads"], s["kv_heads"], s["head_dim"])
        if variant == "gemma_300m":
            return GemmaCfg(s["expert_width"], s["depth"], s["expert_mlp"], s["heads"], s["kv_heads"], s["head_dim"])
        raise ValueError(variant)

    def paligemma(config):
        v = config.vision_config
        v.hidden_size, v.intermediate_size = s["vision_hidden"], s["vision_mlp"]
        v.num_hidden_layers, v.num_attention_heads, v.patch_size = s["vision_layers"], s["vision_heads"], s["patch"]
        v.projection_dim = config.text_config.hidden_size
        config.projection_dim = config.text_config.hidden_size
        config.text_config.vocab_size = s["vocab"]
        config._vocab_size = s["vocab"]  # noqa: SLF001
        config.image_token_index = s["vocab"] - 1
        return orig[1](config=config)

    def expert(config):
        config.vocab_size = s["vocab"]
        return orig[2](config=config)

    m.get_gemma_config, m.PaliGemmaForConditionalGenerationWithPiGemma, m.PiGemmaForCausalLM = (
        get_gemma_config, paligemma, expert)
    try:
        yield s
    finally:
        m.get_gemma_config, m.PaliGemmaForConditionalGenerationWithPiGemma, m.PiGemmaForCausalLM = orig


def _pi_config(cfg_cls, device, tiny, **overrides):
    inp, out = _features()
    kw = dict(device="cpu" if device == "meta" else device, dtype="float32", input_features=inp,
              output_features=out)
    if tiny:
        kw.update(chunk_size=4, n_action_steps=4, num_inference_steps=2, image_resolution=(IMG_SIZE, IMG_SIZE),
                  tokenizer_max_length=16)
    kw.update(overrides)
    cfg = cfg_cls(**kw)
    # PreTrainedConfig.__post_init__ rejects "meta" (ValueError: Unknown device meta) -> set it afterwards so that PI0Policy.__init__'s `self.model.to(config.device)` is a no-op on meta.
    cfg.device = device
    return cfg


def _build_pi(kind: str, device: str, tiny: bool | None, **overrides):
    if kind == "pi0":
        from lerobot.policies.pi0 import modeling_pi0 as mod
        from lerobot.policies.pi0.configuration_pi0 import PI0Config as C

        P = mod.PI0Policy
    else:
        from lerobot.policies.pi05 import modeling_pi05 as mod
        from lerobot.policies.pi05.configuration_pi05 import PI05Config as C

        P = mod.PI05Policy
    if tiny is None:
        tiny = device != "meta"
    cfg = _pi_config(C, device, tiny, **overrides)
    ctx = tiny_pi_patches(mod) if tiny else contextlib.nullcontext()
    dev_ctx = torch.device("meta") if device == "meta" else contextlib.nullcontext()
    with ctx, dev_ctx:
        return P(cfg)


def build_pi0(device: str = "meta", tiny: bool | None = None, **overrides):
    """Build a PI0Policy offline.

    * ``device="meta"`` (default, ``tiny`` defaults to False): the REAL-size model (PaliGemma gemma_2b +
      SigLIP so400m + gemma_300m expert, ~3.5B params) on the meta device -- no memory, names/shapes only.
    * ``device="cpu"`` (``tiny`` defaults to True): tiny random-init model via :func:`tiny_pi_patches`,
      runnable (forward / select_action). Pass ``tiny=False`` to get the real size on a real device.
    """
    return _build_pi("pi0", device, tiny, **overrides)


def build_pi05(device: str = "meta", tiny: bool | None = None, **overrides):
    """Same as :func:`build_pi0` for PI05Policy (pi0.5: adaRMS-conditioned expert, no state_proj,
    ``time_mlp_in/out`` instead of ``action_time_mlp_in/out``, state is tokenized into the prompt)."""
    return _build_pi("pi05", device, tiny, **overrides)


def write_tiny_paligemma_tokenizer(out_dir: pathlib.Path) -> pathlib.Path:
    """Local stand-in for the "google/paligemma-3b-pt-224" tokenizer (byte-level, 260 ids < tiny vocab 512)."""
    tok = build_byte_level_tokenizer(
        {"bos_token": "<bos>", "eos_token": "<eos>", "pad_token": "<pad>", "unk_token": "<unk>"}
    )
    tok.save_pretrained(out_dir)
    return pathlib.Path(out_dir)


def make_pi_pre_post_processors_offline(kind: str, config, tokenizer_dir: pathlib.Path, dataset_stats=None):
    """``make_pi0_pre_post_processors`` / ``make_pi05_pre_post_processors`` hard-code
    ``tokenizer_name="google/paligemma-3b-pt-224"`` (hub). Temporarily swap the processor module's
    ``TokenizerProcessorStep`` for a factory that redirects tokenizer_name to ``tokenizer_dir``."""
    if kind == "pi0":
        from lerobot.policies.pi0 import processor_pi0 as pm

        make = pm.make_pi0_pre_post_processors
    else:
        from lerobot.policies.pi05 import processor_pi05 as pm

        make = pm.make_pi05_pre_post_processors
    orig = pm.TokenizerProcessorStep

    def factory(*a, **kw):
        kw["tokenizer_name"] = str(tokenizer_dir)
        return orig(*a, **kw)

    pm.TokenizerProcessorStep = factory
    try:
        return make(config, dataset_stats=dataset_stats)
    finally:
        pm.TokenizerProcessorStep = orig
