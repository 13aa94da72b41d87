"""Structure-Appearance Attention (paper §DualDiff, SAA): the processors compute the paper's equations."""

import math

import pytest
import torch
from diffusers.models.attention import BasicTransformerBlock
from diffusers.models.attention_processor import Attention, AttnProcessor2_0

from dualdiff3d_ns.refiner.attention import (
    AppearanceProcessor,
    SAAStore,
    StructureProcessor,
    attn1_layers,
)
from dualdiff3d_ns.refiner.testing import tiny_refiner

DIM, HEADS, HEAD_DIM = 16, 2, 8


pytestmark = pytest.mark.usefixtures("one_cpu_thread")


def _attention(seed: int = 0) -> Attention:
    torch.manual_seed(seed)
    return Attention(query_dim=DIM, heads=HEADS, dim_head=HEAD_DIM, bias=False, out_bias=True).eval()


def _hand_saa(attn: Attention, h_str: torch.Tensor, h_app: torch.Tensor) -> torch.Tensor:
    """Q = W_q H_str, K/V = W_k/W_v H_mix, softmax(Q K^T / sqrt(d)) V per head, then W_o (paper Eq. SAA)."""
    h_mix = torch.cat([h_str, h_app], dim=1)
    q = h_str @ attn.to_q.weight.T
    k = h_mix @ attn.to_k.weight.T
    v = h_mix @ attn.to_v.weight.T
    heads = []
    for h in range(HEADS):
        sl = slice(h * HEAD_DIM, (h + 1) * HEAD_DIM)
        weights = torch.softmax(q[..., sl] @ k[..., sl].transpose(1, 2) / math.sqrt(HEAD_DIM), dim=-1)
        heads.append(weights @ v[..., sl])
    return torch.cat(heads, dim=-1) @ attn.to_out[0].weight.T + attn.to_out[0].bias


def _structure(attn: Attention, store: SAAStore) -> Attention:
    attn.set_processor(StructureProcessor(store, "layer"))
    return attn


def test_saa_equals_hand_computed_softmax_attention():
    attn, store = _attention(), SAAStore()
    _structure(attn, store)
    h_str, h_app = torch.randn(2, 5, DIM), torch.randn(2, 7, DIM)
    with torch.no_grad(), store.attend("saa", {"layer": h_app}):
        out = attn(h_str)
        expected = _hand_saa(attn, h_str, h_app)
    assert out.shape == h_str.shape  # queries come from the structure tokens only: m outputs
    torch.testing.assert_close(out, expected, atol=1e-5, rtol=1e-5)


def test_one_reference_is_shared_by_all_its_samples():
    attn, store = _attention(1), SAAStore()
    _structure(attn, store)
    h_str, h_app = torch.randn(6, 5, DIM), torch.randn(2, 4, DIM)  # 2 references x 3 samples each
    with torch.no_grad(), store.attend("saa", {"layer": h_app}):
        out = attn(h_str)
        expected = _hand_saa(attn, h_str, h_app.repeat_interleave(3, dim=0))
    torch.testing.assert_close(out, expected, atol=1e-5, rtol=1e-5)
    with torch.no_grad(), store.attend("saa", {"layer": torch.randn(4, 4, DIM)}), pytest.raises(ValueError):
        attn(h_str)  # 6 samples cannot be split over 4 references


def test_without_appearance_tokens_the_structure_branch_is_plain_self_attention():
    attn, store = _attention(2), SAAStore()
    h_str = torch.randn(3, 9, DIM)
    with torch.no_grad():
        attn.set_processor(AttnProcessor2_0())
        reference = attn(h_str)
        _structure(attn, store)
        plain = attn(h_str)  # store has no tokens: "self" mode
        with store.attend("saa", {"layer": h_str}):
            # Appearance tokens identical to the structure tokens duplicate every key: softmax is unchanged.
            duplicated = attn(h_str)
    torch.testing.assert_close(plain, reference, atol=1e-6, rtol=1e-6)
    torch.testing.assert_close(duplicated, reference, atol=1e-5, rtol=1e-5)


def test_joint_view_mode_is_difix_attention_over_both_views():
    attn, store = _attention(3), SAAStore()
    _structure(attn, store)
    views = torch.randn(4, 6, DIM)  # 2 samples x (view, reference), b-major as Difix stacks them
    with torch.no_grad():
        with store.attend("joint", num_views=2):
            out = attn(views)
        attn.set_processor(AttnProcessor2_0())
        expected = attn(views.reshape(2, 12, DIM)).reshape(4, 6, DIM)  # (b v) n d -> b (v n) d
    torch.testing.assert_close(out, expected, atol=1e-6, rtol=1e-6)


def test_processors_sit_on_attn1_only_and_diffusers_classes_stay_stock():
    refiner = tiny_refiner()
    for unet, cls in ((refiner.structure_unet, StructureProcessor), (refiner.appearance_unet, AppearanceProcessor)):
        procs = unet.attn_processors
        attn1 = [p for n, p in procs.items() if n.endswith("attn1.processor")]
        others = [p for n, p in procs.items() if not n.endswith("attn1.processor")]
        assert attn1 and all(type(p) is cls for p in attn1)
        assert others and all(type(p) is AttnProcessor2_0 for p in others)
        blocks = [m for m in unet.modules() if isinstance(m, BasicTransformerBlock)]
        assert blocks and all(type(b).forward is BasicTransformerBlock.forward for b in blocks)


def test_appearance_pass_records_each_attn1_input_of_the_appearance_unet():
    refiner = tiny_refiner()
    seen: dict[str, torch.Tensor] = {}
    hooks = []
    for name in attn1_layers(refiner.appearance_unet):
        module = refiner.appearance_unet.get_submodule(name)
        hooks.append(module.register_forward_pre_hook(lambda m, args, kw, name=name: seen.__setitem__(name, args[0]),
                                                      with_kwargs=True))
    refs = torch.rand(2, 3, 16, 24)
    features = refiner.cache_appearance(refs)
    for h in hooks:
        h.remove()
    assert features.num_refs == 2
    assert set(features.tokens) == set(seen) == set(attn1_layers(refiner.structure_unet))
    for name, tokens in features.tokens.items():
        assert tokens.shape[0] == 2 and tokens.ndim == 3
        assert torch.equal(tokens, seen[name])
