"""Mixture-of-Transformers trunk: a video expert and a narrower action expert sharing attention.

Following the reference design (Fast-WAM / Wan2.2-TI2V-5B): both experts have the same depth
and head layout (nh heads x hd), each has its own weights for adaLN modulation, Q/K/V, RMSNorm on
Q and K, output projection, text cross-attention and FFN; per layer the Q/K/V of both experts are
concatenated and go through ONE scaled-dot-product attention under a boolean mask, then split.
Block internals follow Wan2.2's DiT block (self-attn with adaLN, un-gated cross-attn after an
affine LayerNorm, FFN with adaLN); the action expert with width Da projects Da -> nh*hd for Q/K/V.

Token groups and the first-frame-causal mask (True = may attend):

    query \\ key      CUR (frame 0 + state)   FUT (frames 1..K)   ACT (H actions)
    CUR                      yes                   no                  no
    FUT                      yes                   yes                 no
    ACT                      yes                   no                  yes

Current-frame representations therefore never depend on future frames or actions, so at
inference the CUR group is run once (prefill), its per-layer K/V cached, and the action tokens
are denoised alone against that cache (`MoTBlock.forward` with `kv_prefix`).

Shapes: B batch, Nv / Na video / action tokens, Dv / Da widths, nh heads, hd head width,
L text tokens, G timestep groups.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F

from .layers import FeedForward, RMSNorm, apply_rope, modulate, timestep_features

# Token groups of the joint sequence, in sequence order.
CUR, FUT, ACT = 0, 1, 2


def attention_mask(groups: torch.Tensor) -> torch.Tensor:
    """(N,) group ids (CUR / FUT / ACT) -> (N, N) bool, True where query row may attend key column."""
    q, k = groups[:, None], groups[None, :]
    cur_k = k == CUR
    return torch.where(
        q == CUR,
        cur_k,
        torch.where(q == FUT, cur_k | (k == FUT), cur_k | (k == ACT)),
    )


class TimeEmbedding(nn.Module):
    """Noise level -> (embedding (..., D) for the head, adaLN base (..., 6, D) for the blocks).

    Wan shares one time MLP + projection per model and adds a per-block learned modulation; each
    expert has its own (the reference design: separate adaLN weights).
    """

    def __init__(self, freq_dim: int, dim: int):
        super().__init__()
        self.freq_dim = freq_dim
        self.mlp = nn.Sequential(nn.Linear(freq_dim, dim), nn.SiLU(), nn.Linear(dim, dim))
        self.proj = nn.Linear(dim, 6 * dim)

    def forward(self, s: torch.Tensor):
        emb = self.mlp(timestep_features(s, self.freq_dim))  # (..., D)
        return emb, self.proj(F.silu(emb)).unflatten(-1, (6, -1))  # (..., 6, D)


class FinalLayer(nn.Module):
    """adaLN-modulated output head (Wan's Head / DiT's FinalLayer): (B, N, D) -> (B, N, out)."""

    def __init__(self, dim: int, out: int):
        super().__init__()
        self.norm = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.modulation = nn.Parameter(torch.zeros(2, dim))
        self.linear = nn.Linear(dim, out)

    def forward(self, x, emb):
        """emb: time embedding (B, N or 1, D) of these tokens."""
        shift, scale = (self.modulation + emb.unsqueeze(-2)).unbind(-2)  # 2 x (B, N, D)
        return self.linear(modulate(self.norm(x), shift, scale))


class TextProjection(nn.Module):
    """Text-encoder states -> expert width (Wan's text_embedding: Linear-GELU(tanh)-Linear)."""

    def __init__(self, text_dim: int, dim: int):
        super().__init__()
        self.fc1 = nn.Linear(text_dim, dim)
        self.fc2 = nn.Linear(dim, dim)

    def forward(self, t):
        return self.fc2(F.gelu(self.fc1(t), approximate="tanh"))


@dataclass
class Stream:
    """One expert's tokens entering a block.

    x (B, N, D); mod (B, G, 6, D) adaLN base per timestep group; sizes: the G contiguous group
    lengths along N (None: G == 1, broadcast); rope: complex rotations (N, 1, hd/2); ctx: text
    (B, L, D) projected to this expert, or a per-block list of precomputed cross-attention (k, v).
    """

    x: torch.Tensor
    mod: torch.Tensor
    sizes: tuple[int, ...] | None
    rope: torch.Tensor
    ctx: object


def _per_group(x, sizes, fn, *vectors):
    """fn(x, *vectors) with per-group (B, G, D) vectors on the G contiguous token groups of x.

    Modulating per group with (B, 1, D) vectors avoids materializing (B, N, 6, D) per-token
    modulation, which profiling showed cost as much as the FFN at tiny sizes.
    """
    if sizes is None:
        return fn(x, *vectors)
    parts = x.split(sizes, dim=1)
    return torch.cat([fn(p, *(v[:, g : g + 1] for v in vectors)) for g, p in enumerate(parts)], dim=1)


def _modulate(x, shift, scale1):
    return torch.addcmul(shift, x, scale1)  # x * (1 + scale) + shift, scale1 = 1 + scale


def _gate(y, gate):
    return y * gate


class ExpertBlock(nn.Module):
    """One expert's weights in one MoT layer (everything but the attention op itself)."""

    def __init__(self, dim: int, ffn: int, heads: int, head_dim: int):
        super().__init__()
        inner = heads * head_dim
        self.heads, self.head_dim, self.inner = heads, head_dim, inner
        self.norm1 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.qkv = nn.Linear(dim, 3 * inner)  # Q, K, V fused in one matmul (DiT / timm layout)
        self.q_norm, self.k_norm = RMSNorm(inner), RMSNorm(inner)
        self.o = nn.Linear(inner, dim)
        self.norm_cross = nn.LayerNorm(dim, eps=1e-6)  # Wan: cross_attn_norm=True (affine)
        self.cross_q = nn.Linear(dim, inner)
        self.cross_kv = nn.Linear(dim, 2 * inner)
        self.cross_q_norm, self.cross_k_norm = RMSNorm(inner), RMSNorm(inner)
        self.cross_o = nn.Linear(inner, dim)
        self.norm2 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.ffn = FeedForward(dim, ffn)
        # Per-block learned modulation added to the expert's shared projection (Wan's block.modulation).
        self.modulation = nn.Parameter(torch.zeros(6, dim))

    def _heads(self, t):
        return t.unflatten(-1, (self.heads, self.head_dim)).transpose(1, 2)  # (B, nh, N, hd)

    def modulation_of(self, s: Stream) -> tuple[torch.Tensor, ...]:
        """6 x (B, G, D): shift, 1 + scale, gate for attention, then the same for the FFN."""
        m = (s.mod + self.modulation).unbind(-2)
        return m[0], m[1] + 1, m[2], m[3], m[4] + 1, m[5]

    def attn_inputs(self, s: Stream, mod) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        h = _per_group(self.norm1(s.x), s.sizes, _modulate, mod[0], mod[1])  # (B, N, D)
        q, k, v = self.qkv(h).split(self.inner, dim=-1)  # 3 x (B, N, nh*hd)
        q = apply_rope(self.q_norm(q).unflatten(-1, (self.heads, self.head_dim)), s.rope).transpose(1, 2)
        k = apply_rope(self.k_norm(k).unflatten(-1, (self.heads, self.head_dim)), s.rope).transpose(1, 2)
        return q, k, self._heads(v)  # (B, nh, N, hd) each

    def context_kv(self, ctx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Projected text (B, L, D) -> cross-attention k, v (B, nh, L, hd)."""
        k, v = self.cross_kv(ctx).split(self.inner, dim=-1)
        return self._heads(self.cross_k_norm(k)), self._heads(v)

    def step_modulations(self, mod: torch.Tensor) -> list[tuple[torch.Tensor, ...]]:
        """Precomputed modulation of every denoising step: mod (S, B, 1, 6, D) -> S tuples as
        `modulation_of` returns them (used by `cached_step`)."""
        m = (mod + self.modulation).unbind(-2)  # 6 x (S, B, 1, D)
        m = (m[0], m[1] + 1, m[2], m[3], m[4] + 1, m[5])
        return list(zip(*(t.unbind(0) for t in m)))

    def cached_step(self, x, mod, rot, kv_prefix, ctx_kv, text_mask) -> torch.Tensor:
        """This expert alone against cached prefix K/V: the same math as MoTBlock.forward with a
        single stream and `kv_prefix`, in fewer Python steps, since the Euler loop runs it
        steps x depth times per chunk. x (B, N, D); mod from `step_modulations`."""
        shift, scale1, gate, shift2, scale2, gate2 = mod
        q, k, v = self.qkv(torch.addcmul(shift, self.norm1(x), scale1)).split(self.inner, dim=-1)
        q = apply_rope(self.q_norm(q).unflatten(-1, (self.heads, self.head_dim)), rot).transpose(1, 2)
        k = apply_rope(self.k_norm(k).unflatten(-1, (self.heads, self.head_dim)), rot).transpose(1, 2)
        k = torch.cat([kv_prefix[0], k], dim=2)  # (B, nh, Np + N, hd)
        v = torch.cat([kv_prefix[1], self._heads(v)], dim=2)
        o = F.scaled_dot_product_attention(q, k, v)  # (B, nh, N, hd): sees the prefix and itself
        x = torch.addcmul(x, self.o(o.transpose(1, 2).flatten(2)), gate)
        cq = self._heads(self.cross_q_norm(self.cross_q(self.norm_cross(x))))
        c = F.scaled_dot_product_attention(cq, ctx_kv[0], ctx_kv[1], attn_mask=text_mask)
        x = x + self.cross_o(c.transpose(1, 2).flatten(2))
        return torch.addcmul(x, self.ffn(torch.addcmul(shift2, self.norm2(x), scale2)), gate2)

    def attn_outputs(self, s: Stream, mod, o: torch.Tensor, ctx_kv, text_mask) -> torch.Tensor:
        """o (B, nh, N, hd) from the joint attention -> updated x (B, N, D)."""
        y = self.o(o.transpose(1, 2).flatten(2))  # (B, N, D)
        x = s.x + _per_group(y, s.sizes, _gate, mod[2])
        ck, cv = ctx_kv
        cq = self._heads(self.cross_q_norm(self.cross_q(self.norm_cross(x))))  # (B, nh, N, hd)
        c = F.scaled_dot_product_attention(cq, ck, cv, attn_mask=text_mask)  # (B, nh, N, hd)
        x = x + self.cross_o(c.transpose(1, 2).flatten(2))
        h = _per_group(self.norm2(x), s.sizes, _modulate, mod[3], mod[4])
        return x + _per_group(self.ffn(h), s.sizes, _gate, mod[5])


class MoTBlock(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        self.video = ExpertBlock(cfg.video_dim, cfg.video_ffn, cfg.heads, cfg.head_dim)
        self.action = ExpertBlock(cfg.action_dim_model, cfg.action_ffn, cfg.heads, cfg.head_dim)

    def forward(
        self,
        layer: int,
        video: Stream | None,
        action: Stream | None,
        text_mask: torch.Tensor | None,
        mask: torch.Tensor | None = None,
        kv_prefix: tuple[torch.Tensor, torch.Tensor] | None = None,
    ):
        """One layer. Returns (video x, action x, video (k, v)); absent streams give None.

        mask: (Nq, Nk) bool over [kv_prefix, video, action] keys and [video, action] queries;
        None means full attention. kv_prefix: cached (k, v) (B, nh, Np, hd) of the CUR group.
        """
        experts = [(e, s) for e, s in ((self.video, video), (self.action, action)) if s is not None]
        mods = [e.modulation_of(s) for e, s in experts]
        qkv = [e.attn_inputs(s, m) for (e, s), m in zip(experts, mods)]
        qs = [t[0] for t in qkv]
        ks = ([kv_prefix[0]] if kv_prefix is not None else []) + [t[1] for t in qkv]
        vs = ([kv_prefix[1]] if kv_prefix is not None else []) + [t[2] for t in qkv]
        q = qs[0] if len(qs) == 1 else torch.cat(qs, dim=2)  # (B, nh, Nv+Na, hd)
        k = ks[0] if len(ks) == 1 else torch.cat(ks, dim=2)  # (B, nh, Np+Nv+Na, hd)
        v = vs[0] if len(vs) == 1 else torch.cat(vs, dim=2)
        o = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)  # (B, nh, Nv+Na, hd): the one joint attention
        outs = o.split([s.x.shape[1] for _, s in experts], dim=2)
        new = []
        for (e, s), m, oi in zip(experts, mods, outs):
            ctx_kv = s.ctx[layer] if isinstance(s.ctx, (list, tuple)) else e.context_kv(s.ctx)
            new.append(e.attn_outputs(s, m, oi, ctx_kv, text_mask))
        it = iter(new)
        xv = next(it) if video is not None else None
        xa = next(it) if action is not None else None
        video_kv = (qkv[0][1], qkv[0][2]) if video is not None else None
        return xv, xa, video_kv
