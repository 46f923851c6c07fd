"""Feature-aware MoE velocity decoder and its training-free router (paper Sec. 4.3).

``v = x (W_base + W_k)``: the base decoder is frozen, each skill owns an expert ``W_k`` (zero at
birth, trainable only during its skill), and a routing basis ``U_k`` (the top left singular vectors of
the expert's accumulated gradient, ``n_basis ≤ d_action`` of them). At inference the router picks an
expert per sample, with no skill id, by one of two rules (:mod:`.routing`): ``paper``,
``k* = argmax_i ‖x U_i‖²``, or ``affine`` (the default), the skill whose affine feature subspace
(mean ``μ_k`` and principal directions ``V_k`` of its own decoder inputs) leaves the smallest residual.

Pooling over tokens. A flow-matching decoder sees ``x`` of shape ``(B, T, d)`` (T action tokens of one
chunk). A chunk belongs to one skill, so the router pools the per-token scores over the chunk (the
paper's energies ``‖x_t U_i‖²`` summed, the affine residuals averaged) and picks one expert per sample;
per-token votes would let a few ambiguous tokens split a chunk between experts. Scores are computed in
float32 with one matmul against all stacked bases.

What the affine rule reads. ``routing_features="decoder"``: the decoder's own input, at every call (every
denoising step). ``routing_features="probe"``: features handed over with :meth:`set_routing_context`
before the decoder runs (the adapter hands over the input of a frozen layer at the start of the network,
which no skill's training changes; see :class:`~lerobot_orthoskill.OrthoSkillAdapter`); the decision is
made once per context, so every denoising step of a chunk uses the same expert.

The base decoder may be any module whose forward takes the features first (``nn.Linear``, X-VLA's
``DomainAwareLinear(x, domain_id)``, ...): extra arguments are passed through to it untouched, and
with no expert the output is exactly the base's.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field

import torch
from torch import Tensor, nn

from .options import RoutingFeatures, RoutingRule, choice
from .routing import (
    affine_scores_from_terms,
    affine_terms,
    routing_basis_from_gradient,
    routing_energies_side_by_side,
)
from .subspace import input_space_gradient


def linear_dims(module: nn.Module) -> tuple[int, int]:
    """``(in_features, out_features)`` of a linear-like decoder module."""
    for names in (("in_features", "out_features"), ("input_size", "output_size")):
        if all(hasattr(module, n) for n in names):
            return int(getattr(module, names[0])), int(getattr(module, names[1]))
    raise TypeError(
        f"cannot read the input/output sizes of decoder {type(module).__name__}: give it `in_features`/"
        "`out_features` attributes or pass in_features/out_features to FeatureAwareMoEDecoder explicitly"
    )


def train_walking_parameter_lists_flat(module: nn.Module, mode: bool) -> nn.Module:
    """``module.train(mode)``, with the flag of each ``nn.ParameterList`` child set directly instead of by a ``train``
    call of its own (a parameter list has no behaviour that depends on the mode, and no children). LeRobot's policies
    call ``self.eval()`` at every chunk: with a ``train`` call per list, that walk visits three modules per routed
    layer where the base has one (docs/performance.md measures what that cost)."""
    if not isinstance(mode, bool):
        raise ValueError("training mode is expected to be boolean")
    module.__dict__["training"] = mode  # what nn.Module.__setattr__ does with a plain value, without its checks
    for child in module._modules.values():
        if type(child) is nn.ParameterList:
            child.__dict__["training"] = mode
        elif child is not None:
            child.train(mode)
    return module


@dataclass
class RoutingDecision:
    """The router's choice for one decoder call: expert index per sample and the energies behind it.

    A decision made once per chunk (``routing_features="probe"``) serves every decoder call of the chunk, so what
    serving it needs of the host is resolved once, on first use, and kept here: whether one expert serves the whole
    batch (:meth:`single_expert`, one host sync per decision instead of one per call)."""

    experts: Tensor  # (B,) long
    energies: Tensor | None  # (B, K) float32; None when the expert was forced (training / oracle)
    forced: bool
    single: int | None = None  # the expert serving every sample, when known without reading ``experts``
    _resolved: bool = field(default=False, repr=False, compare=False)

    def single_expert(self) -> int | None:
        """The one expert that serves every sample, or None for a mixed batch."""
        if self.single is None and not self._resolved:
            ids = self.experts.tolist()
            self.single = ids[0] if ids and all(i == ids[0] for i in ids) else None
        self._resolved = True
        return self.single

    def per_sample_weights(self, bank: nn.ParameterList, dtype: torch.dtype) -> Tensor:
        """``(B, d_in, d_out)``: each sample's expert, transposed for ``x @ W`` (only the experts chosen are
        copied, not the whole bank; a chunk's serving plan keeps it while none of them changes)."""
        return torch.stack([bank[i] for i in self.experts.tolist()]).transpose(1, 2).to(dtype)


@dataclass(frozen=True)
class DecoderFold:
    """How a base decoder serves ``v = x (W_base + W_k)`` as its own single linear op at inference.

    ``weight(base, expert)`` folds an expert (torch layout ``d_out × d_in``) into the base's weight, once per expert
    and weight version (the decoder caches the result); ``forward(base, folded, features, *args, **kwargs)`` is the
    base's forward on that folded weight. Serving an expert then costs what the base decoder costs, instead of a
    second GEMM and an add at every denoising step. Folds are keyed by the base decoder's class name
    (``module.QualName``), so a plugin registers them for its bases' decoders without the core importing them."""

    weight: Callable[[nn.Module, Tensor], Tensor]
    forward: Callable[..., Tensor]


FOLDS: dict[str, DecoderFold] = {}


def _class_key(cls: type) -> str:
    return f"{cls.__module__}.{cls.__qualname__}"


def register_fold(cls: type[nn.Module] | str, fold: DecoderFold) -> None:
    """Register ``fold`` for base decoders of class ``cls`` (a class or its ``"module.QualName"``)."""
    FOLDS[cls if isinstance(cls, str) else _class_key(cls)] = fold


register_fold(
    nn.Linear,
    DecoderFold(
        weight=lambda base, expert: base.weight + expert.to(base.weight.dtype),
        forward=lambda base, folded, features: nn.functional.linear(features, folded, base.bias),
    ),
)


def _version(tensor: Tensor) -> int:
    """In-place writes bump a tensor's version; an inference-mode tensor keeps none (-1: only ever equal to itself,
    and inference tensors cannot be written outside inference mode)."""
    return -1 if tensor.is_inference() else tensor._version


class FeatureAwareMoEDecoder(nn.Module):
    """Wraps a base velocity decoder with a growing bank of per-skill experts and a router.

    Modes, in priority order: an oracle skill id set with :meth:`oracle` (ablations), the
    ``active_expert`` (the skill being trained: its expert is used for every sample), else the router
    over experts that have a routing basis. Experts without a basis are reachable only by the first two.
    ``rule`` picks the router's rule (:class:`~lerobot_orthoskill.options.RoutingRule`; ``oracle`` needs
    :meth:`oracle`'s ids); ``affine`` also needs each bound expert's feature statistics (:meth:`set_routing_stats`).
    """

    def __init__(
        self,
        base: nn.Module,
        n_basis: int | None = None,
        in_features: int | None = None,
        out_features: int | None = None,
        rule: str = RoutingRule.AFFINE,
        routing_rank: int | None = None,
        routing_features: str = RoutingFeatures.DECODER,
        routing_dim: int | None = None,
    ) -> None:
        """``routing_features`` and ``routing_dim`` (the width of the probe's features; default ``in_features``)
        choose what the affine rule reads (module docstring); the paper rule always reads the decoder's input."""
        super().__init__()
        # what the standing decision depends on, first: the rule's setter below already refreshes it
        self._active_expert: int | None = None
        self._oracle: Tensor | None = None
        self._base_only = False
        self._context_decision: RoutingDecision | None = None
        # the context's decision while nothing forces an expert, else None: what serving plans are checked against
        # at each call (a plain attribute, kept current by every change of what it depends on)
        self.standing_decision: RoutingDecision | None = None
        if in_features is None or out_features is None:
            in_features, out_features = linear_dims(base)
        self.base = base
        self.base.requires_grad_(False)
        self._base_key = _class_key(type(base))  # which fold (FOLDS) serves inference
        self._folded: tuple | None = None  # (key, W_base + W_k) of the expert last served at inference
        self._plan: _ServingPlan | None = None  # how the current chunk's decision is served (inference)
        self._base_parameters = tuple(base.parameters())  # their versions key the folded weight
        self.in_features = in_features
        self.out_features = out_features
        self.n_basis = out_features if n_basis is None else int(n_basis)
        if not 0 < self.n_basis <= out_features:
            raise ValueError(
                f"n_basis must be in [1, d_action={out_features}] (the expert gradient has rank ≤ d_action), "
                f"got {self.n_basis}"
            )
        # plain strings inside the module: torch.compile traces comparisons with them
        self.routing_features = str(choice(RoutingFeatures, routing_features, "routing_features"))
        self.routing_dim = in_features if routing_dim is None else int(routing_dim)
        if self.routing_features == "decoder" and self.routing_dim != in_features:
            raise ValueError(
                f"routing_dim {self.routing_dim} differs from the decoder's input width {in_features}: "
                "features of another width need routing_features='probe'"
            )
        self.experts = nn.ParameterList()
        self.register_buffer("routing_bases", torch.zeros(0, in_features, self.n_basis), persistent=True)
        self.register_buffer("has_routing_basis", torch.zeros(0, dtype=torch.bool), persistent=True)
        # the affine rule's statistics: per skill the mean and principal directions of its decoder inputs
        self.register_buffer("routing_means", torch.zeros(0, self.routing_dim), persistent=True)
        # principal directions kept per skill by the affine rule (its own size: it describes the features, not the
        # expert's d_action-bounded gradient); default n_basis, at most d
        self.routing_rank = min(self.routing_dim, self.n_basis if routing_rank is None else int(routing_rank))
        if self.routing_rank <= 0:
            raise ValueError(f"routing_rank must be positive, got {routing_rank}")
        self.register_buffer(
            "routing_affine_bases", torch.zeros(0, self.routing_dim, self.routing_rank), persistent=True
        )
        self.register_buffer("has_routing_stats", torch.zeros(0, dtype=torch.bool), persistent=True)
        self.rule = rule
        self.last_decision: RoutingDecision | None = None
        self.routing_log: list[RoutingDecision] | None = None
        self._routing_cache: tuple | None = None
        self._context: Tensor | None = None  # the probe's routing features (routing_features="probe")
        self._context_version: int | None = None
        self._context_input: Tensor | None = None  # the context's own tensor when it needs no graph (inference)

    @property
    def active_expert(self) -> int | None:
        """The expert every sample uses (the skill being trained), or None: the router decides."""
        return self._active_expert

    @active_expert.setter
    def active_expert(self, index: int | None) -> None:
        self.__dict__["_active_expert"] = index
        self._refresh_standing_decision()

    def _set_context_decision(self, decision: RoutingDecision | None) -> None:
        self.__dict__["_context_decision"] = decision
        self._refresh_standing_decision()

    def _refresh_standing_decision(self) -> None:
        forced = self._active_expert is not None or self._oracle is not None or self._base_only
        self.__dict__["standing_decision"] = None if forced else self._context_decision

    def set_routing_context(self, features: Tensor | None) -> None:
        """The features the affine rule reads for the next decoder calls (``routing_features="probe"``):
        ``(B, d_r)`` or ``(B, T, d_r)``; the choice is made at the first call and kept until the next context."""
        if features is not None and features is self._context_input and features._version == self._context_version:
            return  # the very tensor again, unwritten (a probe outside the denoising loop, at each step)
        if features is not None and features.shape[-1] != self.routing_dim:
            raise ValueError(
                f"routing features have {features.shape[-1]} dims, the router's statistics {self.routing_dim}"
            )
        if features is not None and self._context is not None and self._is_current_context(features):
            return  # the probe read the same tensor again (a probe outside the denoising loop): keep the decision
        self._context = None if features is None else features.detach()
        # inference-mode tensors keep no version counter: such a context is never taken for the current one
        self._context_version = None if features is None or features.is_inference() else features._version
        # the tensor itself, for the check above, where holding it holds no graph (the detached context shares it)
        kept = self._context_version is not None and not features.requires_grad
        self._context_input = features if kept else None
        self._set_context_decision(None)

    def _is_current_context(self, features: Tensor) -> bool:
        """Whether ``features`` is the very memory the current context reads, unwritten since it was set: the decoder
        keeps the context alive, so its storage cannot have been freed and reused, and an in-place write bumps the
        version the views share."""
        context = self._context
        return (
            self._context_version is not None
            and not features.is_inference()
            and features.data_ptr() == context.data_ptr()
            and features._version == self._context_version
            and features.shape == context.shape
            and features.stride() == context.stride()
            and features.dtype == context.dtype
            and features.device == context.device
        )

    def train(self, mode: bool = True) -> FeatureAwareMoEDecoder:
        return train_walking_parameter_lists_flat(self, mode)

    def _apply(self, fn, *args, **kwargs):
        self._routing_cache = None  # .to() / .cuda() / .half() make new buffers
        self._folded = None
        self._affine_terms = None
        self._plan = None
        self._set_context_decision(None)
        moved = super()._apply(fn, *args, **kwargs)
        self._base_parameters = tuple(self.base.parameters())  # new Parameter objects under some torch settings
        return moved

    @property
    def rule(self) -> str:
        return self._rule

    @rule.setter
    def rule(self, rule: str) -> None:
        self._rule = str(choice(RoutingRule, rule, "routing rule"))
        self._routing_cache = None
        self._set_context_decision(None)

    @property
    def num_experts(self) -> int:
        return len(self.experts)

    def add_expert(self, dtype: torch.dtype | None = None) -> int:
        """Append a zero expert (so the decoder output is unchanged) and return its index."""
        ref = next(self.base.parameters(), None)
        dtype = dtype or (ref.dtype if ref is not None else torch.float32)
        device = ref.device if ref is not None else self.routing_bases.device
        for expert in self.experts:
            expert.requires_grad_(False)
        self.experts.append(nn.Parameter(torch.zeros(self.out_features, self.in_features, dtype=dtype, device=device)))
        self.routing_bases = torch.cat(
            [self.routing_bases, self.routing_bases.new_zeros(1, *self.routing_bases.shape[1:])]
        )
        self.has_routing_basis = torch.cat([self.has_routing_basis, self.has_routing_basis.new_zeros(1)])
        self.routing_means = torch.cat([self.routing_means, self.routing_means.new_zeros(1, self.routing_dim)])
        self.routing_affine_bases = torch.cat(
            [self.routing_affine_bases, self.routing_affine_bases.new_zeros(1, *self.routing_affine_bases.shape[1:])]
        )
        self.has_routing_stats = torch.cat([self.has_routing_stats, self.has_routing_stats.new_zeros(1)])
        self._routing_cache = None
        self._set_context_decision(None)
        return self.num_experts - 1

    def routing_basis_for(self, expert_gradient: Tensor) -> Tensor:
        """``U`` (d_in × n_basis, float32) from an expert's accumulated gradient (torch layout ``d_out × d_in``)."""
        return routing_basis_from_gradient(input_space_gradient(expert_gradient), self.n_basis)

    def set_routing_basis(self, index: int, basis: Tensor) -> None:
        if tuple(basis.shape) != tuple(self.routing_bases.shape[1:]):
            raise ValueError(f"routing basis must be {tuple(self.routing_bases.shape[1:])}, got {tuple(basis.shape)}")
        self.routing_bases[index] = basis.to(self.routing_bases)
        self.has_routing_basis[index] = True
        self._set_context_decision(None)

    def set_routing_stats(self, index: int, mean: Tensor, basis: Tensor) -> None:
        """The affine rule's statistics of expert ``index``: its features' mean ``(d,)`` and principal
        directions ``(d, routing_rank)`` (see :class:`.routing.FeatureMoments`)."""
        if tuple(mean.shape) != (self.routing_dim,) or tuple(basis.shape) != tuple(self.routing_affine_bases.shape[1:]):
            raise ValueError(
                f"routing statistics must be a ({self.routing_dim},) mean and a "
                f"{tuple(self.routing_affine_bases.shape[1:])} "
                f"basis, got {tuple(mean.shape)} and {tuple(basis.shape)}"
            )
        if not (torch.isfinite(mean).all() and torch.isfinite(basis).all()):
            raise ValueError("routing statistics have non-finite entries")
        self.routing_means[index] = mean.to(self.routing_means)
        self.routing_affine_bases[index] = basis.to(self.routing_affine_bases)
        self.has_routing_stats[index] = True
        self._set_context_decision(None)

    def bind_routing_basis(self, index: int, expert_gradient: Tensor) -> Tensor:
        """Set ``U_index`` from the expert's accumulated gradient (torch layout ``d_out × d_in``)."""
        basis = self.routing_basis_for(expert_gradient)
        self.set_routing_basis(index, basis)
        return basis

    @contextmanager
    def oracle(self, skill_ids: Tensor | int) -> Iterator[None]:
        """Use the given expert(s) instead of the router (ablation: oracle routing)."""
        previous = self._oracle
        self._oracle = torch.as_tensor(skill_ids, dtype=torch.long)
        self._refresh_standing_decision()
        try:
            yield
        finally:
            self._oracle = previous
            self._refresh_standing_decision()

    @contextmanager
    def base_only(self) -> Iterator[None]:
        """The base decoder alone, every expert bypassed: what a new skill's decoder computes while its expert
        is still zero (the pre-skill gradient pass takes ``G′`` there, where that skill's training starts)."""
        previous, self._base_only = self._base_only, True
        self._refresh_standing_decision()
        try:
            yield
        finally:
            self._base_only = previous
            self._refresh_standing_decision()

    @contextmanager
    def record_routing(self) -> Iterator[list[RoutingDecision]]:
        """Collect every routing decision made inside the block (one per decoder call)."""
        log: list[RoutingDecision] = []
        previous, self.routing_log = self.routing_log, log
        try:
            yield log
        finally:
            self.routing_log = previous

    def select_experts(self, features: Tensor) -> RoutingDecision:
        batch = features.shape[0]
        device = features.device
        if self._oracle is not None:
            ids = self._oracle.to(device).expand(batch) if self._oracle.ndim == 0 else self._oracle.to(device)
            if ids.shape != (batch,):
                raise ValueError(f"oracle skill ids must be a scalar or shape ({batch},), got {tuple(ids.shape)}")
            if (ids < 0).any() or (ids >= self.num_experts).any():
                raise ValueError(f"oracle skill id out of range [0, {self.num_experts})")
            return RoutingDecision(ids, None, forced=True, single=int(self._oracle) if self._oracle.ndim == 0 else None)
        if self.active_expert is not None:
            return RoutingDecision(
                torch.full((batch,), self.active_expert, dtype=torch.long, device=device),
                None,
                True,
                single=self.active_expert,
            )
        if self.rule == "oracle":
            raise RuntimeError(
                "the routing rule is 'oracle', which serves each sample's own skill: run the decoder inside "
                "decoder.oracle(skill_ids), or set another rule"
            )
        if torch.compiler.is_compiling():
            return self._select_traceable(features)
        decided = self._context_decision
        if decided is not None and decided.experts.shape[0] == batch:
            return decided  # decided at the first call of this context (chunk); the rule has not changed since
        bound, flat, every_expert_bound = self._routing_matrix()
        if bound.numel() == 0:
            raise RuntimeError(
                "no decoder expert has a routing basis yet: set `active_expert` (training) or finish the skill "
                "(bind_routing_basis) before routing"
            )
        if self.rule == "affine":
            routed = self._features_to_route(features)
            scores = affine_scores_from_terms(routed, self._affine_cache(bound))
            winners = scores.argmax(dim=-1)
            decision = RoutingDecision(winners if every_expert_bound else bound[winners], scores, forced=False)
            if self.routing_features == "probe":
                self._set_context_decision(decision)
            return decision
        energies = routing_energies_side_by_side(features, flat, self.n_basis)  # against the bound bases only
        winners = energies.argmax(dim=-1)
        # with every expert bound (the usual case) the argmax already is the expert index: skip the gather
        return RoutingDecision(winners if every_expert_bound else bound[winners], energies, forced=False)

    def _select_traceable(self, features: Tensor) -> RoutingDecision:
        """The router without data-dependent shapes or host syncs, for ``torch.compile(fullgraph=True)``: every
        expert's basis in the matmul, unbound ones masked out of the argmax (same choice as the eager path)."""
        num_experts = self.num_experts
        if self.rule == "affine":
            terms = affine_terms(self.routing_means, self.routing_affine_bases)
            scores = affine_scores_from_terms(self._features_to_route(features), terms)
            scores = scores.masked_fill(~(self.has_routing_basis & self.has_routing_stats), float("-inf"))
            return RoutingDecision(scores.argmax(dim=-1), scores, forced=False)
        flat = (
            self.routing_bases.to(torch.float32).permute(1, 0, 2).reshape(self.in_features, num_experts * self.n_basis)
        )
        energies = routing_energies_side_by_side(features, flat, self.n_basis).masked_fill(
            ~self.has_routing_basis, float("-inf")
        )
        return RoutingDecision(energies.argmax(dim=-1), energies, forced=False)

    def _features_to_route(self, features: Tensor) -> Tensor:
        """``(B, T, d_r)``: what the affine rule scores, the decoder's input or the probe's context."""
        batch = features.shape[0]
        if self.routing_features == "decoder":
            return features.reshape(batch, -1, self.in_features)
        if self._context is None:
            raise RuntimeError(
                "the router reads the probe's features (routing_features='probe') but none were set before this "
                "call: the routing probe layer did not run first (check OrthoSkillAdapter's routing_probe; routed "
                "skill adapters must run after it)"
            )
        if self._context.shape[0] != batch:
            raise RuntimeError(
                f"the routing features are for a batch of {self._context.shape[0]}, the decoder got {batch}: "
                "the probe layer must run in the same forward pass as the decoder and read one sequence per sample "
                "(a layer that sees one row per image window or per view cannot route; pick another routing_probe)"
            )
        return self._context.reshape(batch, -1, self.routing_dim)

    def _affine_cache(self, bound: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """The affine rule's precomputed terms for the bound experts, cached like :meth:`_routing_matrix` (the
        statistics are checked once per change, not at every call)."""
        key = (
            self.routing_means._version,
            self.routing_affine_bases._version,
            self.has_routing_stats._version,
            self.has_routing_basis._version,
        )
        cached = getattr(self, "_affine_terms", None)
        if cached is None or cached[0] != key or cached[1] is not bound:
            missing = bound[~self.has_routing_stats[bound]]
            if missing.numel():
                raise RuntimeError(
                    f"experts {missing.tolist()} have no feature statistics for the affine routing rule (they were "
                    "bound by an older version, or by bind_routing_basis alone): route them by the paper's rule "
                    "(decoder.rule = 'paper'), or give them statistics with set_routing_stats"
                )
            cached = (key, bound, affine_terms(self.routing_means[bound], self.routing_affine_bases[bound]))
            self._affine_terms = cached
        return cached[2]

    def _routing_matrix(self) -> tuple[Tensor, Tensor, bool]:
        """(indices of experts with a routing basis, their bases side by side as one (d, K·n) float32 matrix,
        whether every expert is bound), cached until the bases change: in-place writes (set_routing_basis,
        load_state_dict, retiring a skill) bump the tensors' versions; add_expert and device/dtype moves drop
        the cache."""
        key = (self.routing_bases._version, self.has_routing_basis._version)
        cached = getattr(self, "_routing_cache", None)
        if cached is None or cached[0] != key:
            bound = torch.nonzero(self.has_routing_basis).flatten()
            bases = self.routing_bases[bound].to(torch.float32)  # (K, d, n)
            flat = bases.permute(1, 0, 2).reshape(self.in_features, bound.numel() * self.n_basis).contiguous()
            cached = (key, bound, flat, bound.numel() == self.num_experts)
            self._routing_cache = cached
        return cached[1], cached[2], cached[3]

    def _folded_weight(self, fold: DecoderFold, index: int) -> Tensor:
        """``fold.weight`` of expert ``index``, cached until that expert or a base weight changes (in-place writes
        bump versions; device and dtype moves drop the cache). One expert's folded copy is kept: a chunk, and
        usually an episode, is served by one skill."""
        expert = self.experts[index]
        key = (index, _version(expert), *[_version(p) for p in self._base_parameters])
        cached = self._folded
        if cached is None or cached[0] != key:
            with torch.no_grad():
                cached = (key, fold.weight(self.base, expert))
            self._folded = cached
        return cached[1]

    def forward(self, features: Tensor, *args, **kwargs) -> Tensor:
        if not self.experts or self._base_only:
            return self.base(features, *args, **kwargs)
        if torch.compiler.is_compiling():
            return self._forward_traceable(features, *args, **kwargs)
        plan = self._plan
        if plan is not None and plan.serves(self, features):
            decision = self.standing_decision
            if decision is not plan.decision:  # a later chunk whose decision picked the plan's expert again
                plan.decision = decision
                self.__dict__["last_decision"] = decision  # a plain value (what nn.Module.__setattr__ would do)
            return plan.serve(features, *args, **kwargs)  # every later call of a chunk: the decision's plan
        decision = self.select_experts(features)
        self.last_decision = decision
        if self.routing_log is not None:
            self.routing_log.append(
                RoutingDecision(
                    decision.experts.detach().cpu(),
                    None if decision.energies is None else decision.energies.detach().cpu(),
                    decision.forced,
                )
            )
        inference = not torch.is_grad_enabled()
        single = decision.single_expert()
        if single is not None:  # one expert for the whole batch (always at batch 1, and in training)
            expert = self.experts[single]
            fold = FOLDS.get(self._base_key) if inference else None
            if fold is None:
                return self.base(features, *args, **kwargs) + nn.functional.linear(features, expert.to(features.dtype))
            # inference: the base's own op on W_base + W_k (training keeps the two terms)
            serve = functools.partial(fold.forward, self.base, self._folded_weight(fold, single))
            read = (expert, *self._base_parameters)
        else:  # a mixed batch: each sample's expert, gathered once per decision
            serve = functools.partial(self._mixed, decision.per_sample_weights(self.experts, features.dtype))
            read = tuple(self.experts[i] for i in set(decision.experts.tolist()))
        if inference and decision is self._context_decision:
            self._plan = _ServingPlan(decision, serve, features.shape[0], read, single)
        return serve(features, *args, **kwargs)

    def _mixed(self, weights: Tensor, features: Tensor, *args, **kwargs) -> Tensor:
        """A mixed batch: the base, plus each sample's expert ``weights`` ``(B, d_in, d_out)``."""
        output = self.base(features, *args, **kwargs)
        x = features.reshape(features.shape[0], -1, self.in_features)
        return output + (x @ weights).reshape(output.shape)

    def _forward_traceable(self, features: Tensor, *args, **kwargs) -> Tensor:
        """Under ``torch.compile``: no host sync, no branch on data; each sample's expert gathered from the stacked
        bank."""
        decision = self.select_experts(features)
        self.last_decision = decision
        output = self.base(features, *args, **kwargs)
        weights = torch.stack(list(self.experts))[decision.experts].to(features.dtype)  # (B, d_a, d)
        x = features.reshape(features.shape[0], -1, self.in_features)
        return output + (x @ weights.transpose(1, 2)).reshape(output.shape)


class _ServingPlan:
    """How the decoder serves the rest of a chunk once its routing decision is made (once per chunk with
    ``routing_features="probe"``): the expert folded into the base, or the mixed batch's gathered weights, bound
    into one call. Valid while the decoder's current decision is this one, or (one expert's plan) a later chunk's
    decision that picks the same expert again, nothing forces another expert, no routing log records calls, autograd
    is off, and no weight it read has changed (their versions). Each later decoder call then costs what the base
    decoder costs."""

    __slots__ = ("batch", "decision", "serve", "single", "tensors", "versions")

    def __init__(
        self,
        decision: RoutingDecision,
        serve: Callable[..., Tensor],
        batch: int,
        tensors: tuple,
        single: int | None = None,
    ) -> None:
        self.decision = decision
        self.serve = serve
        self.batch = batch
        self.tensors = tensors
        self.single = single  # the one expert served (None: a mixed batch's plan serves its own decision only)
        self.versions = [_version(t) for t in tensors]

    def serves(self, decoder: FeatureAwareMoEDecoder, features: Tensor) -> bool:
        decision = decoder.standing_decision  # None while an expert is forced or the base serves alone
        return (
            decision is not None
            and (decision is self.decision or (self.single is not None and decision.single == self.single))
            and decoder.routing_log is None
            and features.shape[0] == self.batch
            and not torch.is_grad_enabled()
            and [_version(t) for t in self.tensors] == self.versions
        )
