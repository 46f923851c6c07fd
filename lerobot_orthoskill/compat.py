"""Reading what earlier versions wrote: every compatibility path for older checkpoints and option spellings.

What a current save writes never goes through here. Each entry says which version wrote what it reads:

* option values renamed since (:data:`LEGACY_VALUES`, read by the enums' ``_missing_``, so draccus, config.json
  and plain-string callers all accept them);
* state format 1, before the integrity block (:data:`UNDIGESTED_VERSIONS`: save ids only, no digests);
* checkpoints from before the affine routing rule: no feature-statistics buffers in the weights
  (:data:`OPTIONAL_WEIGHT_SUFFIXES`) nor in a saved consolidation; their experts route by the paper's rule;
* config.json files from before ``routing_features`` or ``skill_adapters`` existed: the state's fingerprint says what
  the bank's routing statistics were measured on, and that no adapter was routed (:func:`settings_missing_from_config`).

Dependency-free, like :mod:`.options`.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

#: Old spellings of option values, by enum class name → {old: current}.
LEGACY_VALUES: dict[str, dict[str, str]] = {
    # "router" was the paper's rule, the only one before the affine rule
    "RoutingRule": {"router": "paper"},
    # "frozen" (the input of a layer only frozen modules compute) became "probe": "frozen" also names a decoder mode
    "RoutingFeatures": {"frozen": "probe"},
}


def legacy_value(enum_name: str, value: object) -> str | None:
    """The current value an old spelling stands for, or None."""
    return LEGACY_VALUES.get(enum_name, {}).get(value) if isinstance(value, str) else None


#: State format versions without the integrity block (version 2 added the digests).
UNDIGESTED_VERSIONS = (1,)

#: Weights a checkpoint written before the affine routing rule lacks (that rule's statistics, per expert).
OPTIONAL_WEIGHT_SUFFIXES = (".routing_means", ".routing_affine_bases", ".has_routing_stats")


def required_weights(missing: set[str]) -> set[str]:
    """The keys of ``missing`` that every checkpoint has: the others are :data:`OPTIONAL_WEIGHT_SUFFIXES`."""
    return {key for key in missing if not key.endswith(OPTIONAL_WEIGHT_SUFFIXES)}


def settings_missing_from_config(config_json: Mapping[str, Any], fingerprint: Mapping[str, Any]) -> dict[str, Any]:
    """Settings a checkpoint's config.json does not carry because it was written before they existed, read from its
    state's fingerprint: a state without a routing probe routed on the decoder's input, and one without routed layers
    had every adapter orthogonal and merged (the paper's recipe, the only one then)."""
    missing: dict[str, Any] = {}
    if "routing_features" not in config_json:
        probe = fingerprint.get("routing_probe")
        missing.update(
            {"routing_features": "decoder", "routing_probe": None}
            if probe is None
            else {"routing_features": "probe", "routing_probe": probe[0]}
        )
    if "skill_adapters" not in config_json and "routed_layers" not in fingerprint:
        missing.update({"recipe": "paper", "skill_adapters": "none"})
    return missing
