"""The string options of the core API, as enums (``StrEnum``: each member is its own string value, so plain strings
keep working, configs serialize as the value, and draccus decodes them from the command line)."""

from __future__ import annotations

from enum import StrEnum


class RoutingRule(StrEnum):
    """The router's rule at inference (:mod:`lerobot_orthoskill.routing`)."""

    AFFINE = "affine"  # nearest affine subspace: each skill's feature mean and principal directions
    PAPER = "paper"  # the paper's argmax_i ‖x U_i‖² over the experts' gradient bases


class RoutingFeatures(StrEnum):
    """What the affine rule reads."""

    FROZEN = "frozen"  # the input of the first adapted layer: computed by frozen modules only
    DECODER = "decoder"  # the decoder's input, at every denoising step


class FeatureSource(StrEnum):
    """Where the decoder takes its routing features from."""

    DECODER = "decoder"  # its own input
    EXTERNAL = "external"  # features handed over with ``set_routing_context``


class BasisSource(StrEnum):
    """What the post-skill pass grows a layer's basis ``M`` from."""

    GRADIENT = "gradient"  # the paper: the accumulated weight gradient G_k (input directions the loss used)
    ACTIVATION = "activation"  # GPM-style: the layer's inputs themselves (every direction the skill's inputs take)


class LoraInitSvd(StrEnum):
    """The SVD behind LoRA ``A`` (top-r of the projected ``G′``)."""

    AUTO = "auto"  # randomized where its sketch is small against the layer, exact elsewhere
    EXACT = "exact"
    RANDOMIZED = "randomized"


def choice[E: StrEnum](enum: type[E], value: str, what: str) -> E:
    """``value`` as a member of ``enum``, or a ValueError that names ``what`` and the allowed values."""
    try:
        return enum(value)
    except ValueError:
        names = [f"'{member.value}'" for member in enum]
        listing = f"{', '.join(names[:-1])} or {names[-1]}" if len(names) > 1 else names[0]
        raise ValueError(f"{what} must be one of {listing}, got {value!r}") from None
