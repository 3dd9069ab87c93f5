"""Mixture-of-Transformers trunk: a video expert and a narrower action expert sharing attention.

Following the reference design (Fast-WAM / Wan2.2-TI2V-5B): both experts have the same depth
and head layout (nh heads x hd), each has its own weights for adaLN modulation, Q/K/V, RMSNorm on
Q and K, output projection, text cross-attention and FFN; per layer the Q/K/V of both experts go
through ONE attention under the first-frame-causal mask, then split. Block internals follow
Wan2.2's DiT block (self-attn with adaLN, un-gated cross-attn after an affine LayerNorm, FFN with
adaLN); the action expert with width Da projects Da -> nh*hd for Q/K/V.

Token groups and the first-frame-causal mask (True = may attend):

    query \\ key      CUR (frame 0 + state)   FUT (frames 1..K)   ACT (H actions)
    CUR                      yes                   no                  no
    FUT                      yes                   yes                 no
    ACT                      yes                   no                  yes

Every row of the mask is "CUR, plus the query's own group". The blocks apply it by structure
instead of as a boolean matrix: the tokens travel as `Part`s, one per group, and each part's
queries attend to the keys of CUR and of itself. That is the same attention as the masked one
(masked entries carry zero weight), without the (N, N) mask, the FLOPs of the masked blocks or
the per-group splitting and concatenation of one long sequence. `attention_mask` spells the
matrix out for the tests and the docs.

Current-frame representations therefore never depend on future frames or actions, so at
inference the CUR part is run once (prefill), its per-layer K/V cached, and the action tokens
are denoised alone against that cache (`ExpertBlock.cached_step`).

Shapes: B batch, n tokens of a part, D expert width, nh heads, hd head width, L text tokens.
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
    return (k == CUR) | ((q == k) & (q != CUR))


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
class Part:
    """A run of one expert's tokens that share a noise level and a row of the mask.

    x (B, n, D); mod (B, 1, 6, D) the adaLN base of their noise level; rope (n, 1, hd/2, 2) the
    (cos, sin) rotations of their positions (layers.rope_rotations).
    """

    x: torch.Tensor
    mod: torch.Tensor
    rope: torch.Tensor


def _linear(m: nn.Linear, x):
    return F.linear(x, m.weight, m.bias)


def _norm(m: nn.LayerNorm, x):
    return F.layer_norm(x, m.normalized_shape, m.weight, m.bias, m.eps)


def _rms(m: RMSNorm, x):
    return F.rms_norm(x, (x.shape[-1],), m.weight, m.eps)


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
        self.norm2 = nn.LayerNorm(dim, eps=1e-6, elementwise_affine=False)
        self.ffn = FeedForward(dim, ffn)
        # Per-block learned modulation added to the expert's shared projection (Wan's block.modulation).
        self.modulation = nn.Parameter(torch.zeros(6, dim))

    def _heads(self, t):
        return t.unflatten(-1, (self.heads, self.head_dim)).transpose(1, 2)  # (B, nh, n, hd)

    def modulation_of(self, mod: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """adaLN base (..., 6, D) -> 6 x (..., D): shift, 1 + scale, gate for attention, then the
        same for the FFN."""
        m = (mod + self.modulation).unbind(-2)
        return m[0], m[1] + 1, m[2], m[3], m[4] + 1, m[5]

    def step_modulations(self, mod: torch.Tensor) -> list[tuple[torch.Tensor, ...]]:
        """Modulations of every denoising step at once: mod (S, B, 1, 6, D) -> S tuples as
        `modulation_of` returns them (the inference loop's are fixed by the schedule)."""
        return list(zip(*(t.unbind(0) for t in self.modulation_of(mod))))

    # The block's submodules are called in their functional form: the same parameters and math
    # without nn.Module's call machinery, which the Euler loop would pay ~40 x 10 times per chunk.
    def self_qkv(self, x, mod, rope) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Tokens (B, n, D) -> rotated, normalized q, k and v (B, nh, n, hd) for the shared attention."""
        h = torch.addcmul(mod[0], _norm(self.norm1, x), mod[1])  # x * (1 + scale) + shift
        q, k, v = _linear(self.qkv, h).split(self.inner, dim=-1)  # 3 x (B, n, nh*hd)
        q = apply_rope(_rms(self.q_norm, q).unflatten(-1, (self.heads, self.head_dim)), rope).transpose(1, 2)
        k = apply_rope(_rms(self.k_norm, k).unflatten(-1, (self.heads, self.head_dim)), rope).transpose(1, 2)
        return q, k, self._heads(v)

    def context_kv(self, ctx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Projected text (B, L, D) -> cross-attention k, v (B, nh, L, hd)."""
        k, v = _linear(self.cross_kv, ctx).split(self.inner, dim=-1)
        return self._heads(_rms(self.cross_k_norm, k)), self._heads(v)

    def finish(self, x, o, mod, ctx_kv, text_mask) -> torch.Tensor:
        """The rest of the block after the shared attention: o (B, nh, n, hd) -> new x (B, n, D)."""
        x = torch.addcmul(x, _linear(self.o, o.transpose(1, 2).flatten(2)), mod[2])  # gated residual
        cq = self._heads(_rms(self.cross_q_norm, _linear(self.cross_q, _norm(self.norm_cross, x))))  # (B, nh, n, hd)
        c = F.scaled_dot_product_attention(cq, ctx_kv[0], ctx_kv[1], attn_mask=text_mask)  # (B, nh, n, hd)
        x = x + _linear(self.cross_o, c.transpose(1, 2).flatten(2))
        h = torch.addcmul(mod[3], _norm(self.norm2, x), mod[4])
        ffn = _linear(self.ffn.fc2, F.gelu(_linear(self.ffn.fc1, h), approximate="tanh"))  # layers.FeedForward
        return torch.addcmul(x, ffn, mod[5])

    def cached_step(self, x, mod, rope, kv_prefix, ctx_kv, text_mask) -> torch.Tensor:
        """This expert alone against cached CUR K/V (an Euler step of the action tokens): the
        math of MoTBlock.forward for one part that attends to the prefix and itself.
        x (B, n, D); mod from `step_modulations`; kv_prefix (B, nh, Np, hd) each."""
        q, k, v = self.self_qkv(x, mod, rope)
        k = torch.cat([kv_prefix[0], k], dim=2)  # (B, nh, Np + n, hd)
        v = torch.cat([kv_prefix[1], v], dim=2)
        return self.finish(x, F.scaled_dot_product_attention(q, k, v), mod, ctx_kv, text_mask)


class MoTBlock(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        self.video = ExpertBlock(cfg.video_dim, cfg.video_ffn, cfg.heads, cfg.head_dim)
        self.action = ExpertBlock(cfg.action_dim_model, cfg.action_ffn, cfg.heads, cfg.head_dim)

    def forward(self, video: list[Part], action: Part | None, ctx_kv: dict, text_mask: torch.Tensor | None,
                cur_out: bool = True):
        """One layer of the joint pass (or of the prefill, with action None).

        video: the video expert's parts, CUR first, then FUT if any (for the first b <= B samples of
        the batch: it then attends to theirs); action: the ACT part or None.
        ctx_kv: {"video": (k, v), "action": (k, v)} this block's cross-attention keys and values.
        CUR attends to itself; every other part attends to CUR and to itself (module docstring).
        cur_out False: CUR's new x is not needed (the last block, where the other parts need only
        CUR's keys and values): the rest of its block (output projection, cross-attention, FFN)
        is skipped and its x comes back as None.
        Returns (new x of each video part, new action x or None, CUR's (k, v) for a cache).
        """
        parts = [(self.video, p, ctx_kv["video"]) for p in video]
        if action is not None:
            parts.append((self.action, action, ctx_kv["action"]))
        mods = [e.modulation_of(p.mod) for e, p, _ in parts]
        qkv = [e.self_qkv(p.x, m, p.rope) for (e, p, _), m in zip(parts, mods)]
        kc, vc = qkv[0][1], qkv[0][2]  # CUR: the keys every part sees
        new = []
        for i, ((e, p, ckv), m, (q, k, v)) in enumerate(zip(parts, mods, qkv)):
            if i == 0 and not cur_out:
                new.append(None)
                continue
            b, kp, vp, tm = p.x.shape[0], kc, vc, text_mask
            if b < kc.shape[0]:  # FUT of the batch's first b samples only (LossConfig.future_fraction)
                kp, vp, ckv = kc[:b], vc[:b], (ckv[0][:b], ckv[1][:b])
                tm = None if text_mask is None else text_mask[:b]
            if i > 0:
                k, v = torch.cat([kp, k], dim=2), torch.cat([vp, v], dim=2)  # (b, nh, n_cur + n, hd)
            o = F.scaled_dot_product_attention(q, k, v)  # (b, nh, n, hd)
            new.append(e.finish(p.x, o, m, ckv, tm))
        xv = new[: len(video)]
        xa = new[-1] if action is not None else None
        return xv, xa, (kc, vc)
