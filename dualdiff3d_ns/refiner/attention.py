"""Structure-Appearance Attention (paper §DualDiff, SAA) as a pair of diffusers attention processors.

In every self-attention (attn1) of the structure UNet

    Q = W_q H_str,   K = W_k H_mix,   V = W_v H_mix,   H_mix = concat(H_str, H_app) along the sequence,
    Attn = softmax(Q K^T / sqrt(d)) V,

where H_app is the attn1 input of the same block in the appearance UNet. The appearance UNet's processors write
H_app into an `SAAStore` keyed by layer name; the structure UNet's processors read it. Both UNets keep stock
diffusers modules and weights: only `unet.set_attn_processor({...})` changes.

The same structure processor also runs Difix's reference mixing (Difix-mode with a reference): views of one
sample sit next to each other in the batch and attn1 attends jointly over all of their tokens, as Difix's
patched `BasicTransformerBlock` does with `(b v) n d -> b (v n) d`.
"""

from __future__ import annotations

from contextlib import contextmanager
from typing import Iterator

import torch
import torch.nn.functional as F
from diffusers.models.attention_processor import Attention, AttnProcessor2_0

STRUCTURE_MODES = ("self", "saa", "joint")


class SAAStore:
    """Appearance tokens H_app per attn1 layer, shared by the two branches' processors.

    `tokens[layer]` is the appearance branch's attn1 input of that layer, shape (B_ref, n, d). The structure pass
    may run B_ref * G samples (G views per reference and/or K samples per view, sample-major within a
    reference); each reference's tokens are broadcast to its G samples by `expand`, never copied.
    """

    def __init__(self) -> None:
        self.tokens: dict[str, torch.Tensor] = {}
        self.recording: bool = False
        """While True the appearance processors write their attn1 inputs into `tokens`."""
        self.structure_mode: str = "self"
        """How the structure processors attend: "self" (plain), "saa" (with `tokens`), "joint" (Difix views)."""
        self.num_views: int = 2
        """Views per sample in "joint" mode (Difix: the image to fix, then its reference)."""

    @contextmanager
    def record(self) -> Iterator[dict[str, torch.Tensor]]:
        """Collect fresh appearance tokens during one appearance-UNet pass; yields the filled dict."""
        self.tokens = {}
        self.recording = True
        try:
            yield self.tokens
        finally:
            self.recording = False

    @contextmanager
    def attend(self, mode: str, tokens: dict[str, torch.Tensor] | None = None, num_views: int = 2) -> Iterator[None]:
        """Run structure passes in `mode` (reading `tokens` in "saa" mode); restores the previous state after."""
        if mode not in STRUCTURE_MODES:
            raise ValueError(f"structure attention mode must be one of {STRUCTURE_MODES}, got {mode!r}")
        if mode == "saa" and not tokens:
            raise ValueError("SAA needs appearance tokens: run the appearance pass first (refiner.cache_appearance)")
        saved = (self.structure_mode, self.tokens, self.num_views)
        self.structure_mode, self.num_views = mode, num_views
        if tokens is not None:
            self.tokens = tokens
        try:
            yield
        finally:
            self.structure_mode, self.tokens, self.num_views = saved


def _check_self_attention(attn: Attention, hidden_states: torch.Tensor, encoder_hidden_states, attention_mask) -> None:
    # SAA replaces transformer self-attention only; these inputs would mean the processor sits on the wrong layer.
    if encoder_hidden_states is not None:
        raise ValueError("SAA processors belong on self-attention (attn1) layers, got encoder_hidden_states")
    if attention_mask is not None:
        raise ValueError("SAA processors do not support attention masks")
    if attn.spatial_norm is not None or attn.group_norm is not None or hidden_states.ndim != 3:
        raise ValueError("SAA processors expect transformer attn1 layers with (batch, tokens, channels) input")


def multihead_attention(
    attn: Attention, hidden_states: torch.Tensor, key_states: torch.Tensor, value_states: torch.Tensor
) -> torch.Tensor:
    """softmax(Q K^T / sqrt(d)) V per head with Q = W_q hidden_states, given already projected keys/values.

    Output projection, residual and rescale follow diffusers' `AttnProcessor2_0`.
    """
    batch, _, inner = key_states.shape
    head_dim = inner // attn.heads
    query = attn.to_q(hidden_states).view(batch, -1, attn.heads, head_dim).transpose(1, 2)
    key = key_states.view(batch, -1, attn.heads, head_dim).transpose(1, 2)
    value = value_states.view(batch, -1, attn.heads, head_dim).transpose(1, 2)
    if attn.norm_q is not None:
        query = attn.norm_q(query)
    if attn.norm_k is not None:
        key = attn.norm_k(key)
    out = F.scaled_dot_product_attention(query, key, value, dropout_p=0.0, is_causal=False, scale=attn.scale)
    out = out.transpose(1, 2).reshape(batch, -1, attn.heads * head_dim).to(query.dtype)
    out = attn.to_out[1](attn.to_out[0](out))
    if attn.residual_connection:
        out = out + hidden_states
    return out / attn.rescale_output_factor


def self_attention(attn: Attention, hidden_states: torch.Tensor) -> torch.Tensor:
    """Plain self-attention (what `AttnProcessor2_0` computes for attn1)."""
    return multihead_attention(attn, hidden_states, attn.to_k(hidden_states), attn.to_v(hidden_states))


def broadcast_concat(structure: torch.Tensor, appearance: torch.Tensor) -> torch.Tensor:
    """concat(structure, appearance) along the sequence, appearance (B_ref, n, c) broadcast to B_ref * G samples."""
    batch, m, channels = structure.shape
    refs, n, _ = appearance.shape
    if batch % refs:
        raise ValueError(f"SAA: {batch} structure samples cannot be split over {refs} references")
    group = batch // refs
    mixed = torch.cat(
        [structure.view(refs, group, m, channels), appearance[:, None].expand(refs, group, n, channels)], dim=2
    )
    return mixed.view(batch, m + n, channels)


class AppearanceProcessor:
    """attn1 of the appearance UNet: plain self-attention that records its input H_app while the store records."""

    def __init__(self, store: SAAStore, layer: str) -> None:
        self.store = store
        self.layer = layer

    def __call__(self, attn, hidden_states, encoder_hidden_states=None, attention_mask=None, temb=None, **kwargs):
        _check_self_attention(attn, hidden_states, encoder_hidden_states, attention_mask)
        if self.store.recording:
            self.store.tokens[self.layer] = hidden_states
        return self_attention(attn, hidden_states)


class StructureProcessor:
    """attn1 of the structure UNet: SAA with the store's H_app, Difix joint-view attention, or plain attention."""

    def __init__(self, store: SAAStore, layer: str) -> None:
        self.store = store
        self.layer = layer

    def __call__(self, attn, hidden_states, encoder_hidden_states=None, attention_mask=None, temb=None, **kwargs):
        _check_self_attention(attn, hidden_states, encoder_hidden_states, attention_mask)
        mode = self.store.structure_mode
        if mode == "saa":
            h_app = self.store.tokens.get(self.layer)
            if h_app is None:
                raise KeyError(f"SAA: no appearance tokens for layer {self.layer!r}; the two UNets' layouts differ")
            h_app = h_app.to(hidden_states.dtype)
            key = broadcast_concat(attn.to_k(hidden_states), attn.to_k(h_app))
            value = broadcast_concat(attn.to_v(hidden_states), attn.to_v(h_app))
            return multihead_attention(attn, hidden_states, key, value)
        if mode == "joint":
            views = self.store.num_views
            batch, n, channels = hidden_states.shape
            if batch % views:
                raise ValueError(f"joint-view attention: batch {batch} is not a multiple of {views} views")
            # (b v) n d -> b (v n) d: every view's queries see all views' keys (Difix mv_unet), then back.
            joint = hidden_states.reshape(batch // views, views * n, channels)
            return self_attention(attn, joint).reshape(batch, n, channels)
        return self_attention(attn, hidden_states)


def attn1_layers(unet: torch.nn.Module) -> list[str]:
    """Names (without `.processor`) of the self-attention layers of a diffusers UNet."""
    return [name[: -len(".processor")] for name in unet.attn_processors if name.endswith("attn1.processor")]


def set_saa_processors(unet: torch.nn.Module, store: SAAStore, role: str) -> None:
    """Put SAA processors of `role` ("structure" | "appearance") on every attn1 of `unet`; SDPA elsewhere."""
    if role not in ("structure", "appearance"):
        raise ValueError(f"role must be 'structure' or 'appearance', got {role!r}")
    cls = StructureProcessor if role == "structure" else AppearanceProcessor
    processors = {}
    for name in unet.attn_processors:
        layer = name[: -len(".processor")]
        processors[name] = cls(store, layer) if name.endswith("attn1.processor") else AttnProcessor2_0()
    unet.set_attn_processor(processors)
