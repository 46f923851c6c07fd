"""The string options of the core API, as enums (``StrEnum``: each member is its own string value, so plain strings
keep working, configs serialize as the value, and draccus decodes them from the command line). Dependency-free:
the envs and the benchmark share :func:`choice` without importing torch or peft."""

from __future__ import annotations

from enum import StrEnum

from .compat import legacy_value


class _Option(StrEnum):
    """An option whose old spellings (:data:`.compat.LEGACY_VALUES`) still decode."""

    @classmethod
    def _missing_(cls, value: object):
        current = legacy_value(cls.__name__, value)
        return None if current is None else cls(current)


class RoutingRule(_Option):
    """Which expert serves a sample at inference (:mod:`lerobot_orthoskill.routing`), with no skill id."""

    AFFINE = "affine"  # nearest affine subspace: each skill's feature mean and principal directions
    PAPER = "paper"  # the paper's argmax_i ‖x U_i‖² over the experts' gradient bases
    ORACLE = "oracle"  # ablation: each sample's own skill id (FeatureAwareMoEDecoder.oracle), no router


#: The rules the router computes from features (``ORACLE`` takes skill ids instead).
ROUTER_RULES = (RoutingRule.AFFINE, RoutingRule.PAPER)


class RoutingFeatures(_Option):
    """What the affine rule reads."""

    # the input of a probe layer early in the network (default: the first adapted layer), computed by frozen modules
    # only, so no later skill moves it; handed to the decoder with ``set_routing_context``
    PROBE = "probe"
    DECODER = "decoder"  # the decoder's own input, at every denoising step


class BasisSource(StrEnum):
    """What the post-skill pass grows a layer's basis ``M`` from."""

    GRADIENT = "gradient"  # the paper: the accumulated weight gradient G_k (input directions the loss used)
    ACTIVATION = "activation"  # GPM-style: the layer's inputs themselves (every direction the skill's inputs take)


class LoraInitSvd(StrEnum):
    """The SVD behind LoRA ``A`` (top-r of the projected ``G′``)."""

    AUTO = "auto"  # randomized where its sketch is small against the layer, exact elsewhere
    EXACT = "exact"
    RANDOMIZED = "randomized"


def choice[E: StrEnum](enum: type[E], value: str, what: str, allowed: tuple[E, ...] | None = None) -> E:
    """``value`` as a member of ``enum`` (of ``allowed``, if given), or a ValueError that names ``what`` and the
    allowed values."""
    members = tuple(enum) if allowed is None else allowed
    try:
        member = enum(value)
    except ValueError:
        member = None
    if member not in members:
        names = [f"'{m.value}'" for m in members]
        listing = f"{', '.join(names[:-1])} or {names[-1]}" if len(names) > 1 else names[0]
        raise ValueError(f"{what} must be one of {listing}, got {value!r}") from None
    return member


class Recipe(StrEnum):
    """The method's recipe: the defaults of the options it sets (each can still be set on its own)."""

    # the plugin's default: the ActionHead's adapters routed per skill (SkillAdapters.ACTION_HEAD), the VLM's
    # orthogonal and merged with bases grown from the layers' inputs (BasisSource.ACTIVATION) at ε 0.99
    ROUTED = "routed"
    # the paper's: every adapter orthogonal and merged, gradient bases (the base's built-in choice), ε 0.99 / 0.9999
    PAPER = "paper"


class SkillAdapters(StrEnum):
    """Which roles' layers get routed skill adapters (:mod:`lerobot_orthoskill.bank`): one adapter per skill, picked by
    the router with the decoder expert and never merged, instead of orthogonal adapters merged into shared weights."""

    NONE = "none"  # the paper: every adapted layer orthogonal and merged
    ACTION_HEAD = "action_head"  # the ActionHead's layers routed per skill, the VLM's orthogonal and merged
    ALL = "all"  # every adapted layer routed per skill (a routed LoRA bank: the shared weights never change)
