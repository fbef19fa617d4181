"""Memory pyramid (spec §2, paper IV-B, Algorithm 1): 7 -> 5 -> 3 -> 1 history tokens.

Level l+1 from level l with a sliding window (a, b, c) = (m_{i-1}, m_i, m_{i+1}):
  algorithm1:  m_hat = CrossAttn(query=b, context=a); m' = CrossAttn(query=c, context=m_hat)
  window3:     m'    = CrossAttn(query=c, context=[a, b, c] + position embeddings)
Each level has its own weights; the read-out is the last element of every level.
"""

from __future__ import annotations

import torch
from torch import nn

from stamp_ms.models.config import PolicyConfig


class CrossAttentionBlock(nn.Module):
    """Pre-LN multi-head cross-attention with a residual to the query, then an MLP (a decoder block).

    With `context_len == 1` (Algorithm 1) softmax over the single key is exactly 1, so the attention is
    out_proj(v_proj(LN(context))) whatever the query: the block is built as that map (spec §2's note),
    without query/key projections that could never receive a gradient.
    """

    def __init__(self, dim: int, heads: int, context_len: int) -> None:
        super().__init__()
        self.single_key = context_len == 1
        self.norm_kv = nn.LayerNorm(dim)
        if self.single_key:
            self.value = nn.Linear(dim, dim)
            self.out = nn.Linear(dim, dim)
        else:
            self.norm_q = nn.LayerNorm(dim)
            self.attn = nn.MultiheadAttention(dim, heads, batch_first=True)
        self.norm_mlp = nn.LayerNorm(dim)
        self.mlp = nn.Sequential(nn.Linear(dim, 4 * dim), nn.GELU(), nn.Linear(4 * dim, dim))

    def forward(self, query: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        # query (B, 1, D), context (B, C, D) -> (B, 1, D)
        kv = self.norm_kv(context)
        if self.single_key:
            attended = self.out(self.value(kv))
        else:
            attended = self.attn(self.norm_q(query), kv, kv, need_weights=False)[0]
        x = query + attended
        return x + self.mlp(self.norm_mlp(x))


class PyramidLevel(nn.Module):
    """One level: (B, L, D) -> (B, L - 2, D), every window of three computed in parallel."""

    def __init__(self, dim: int, heads: int, variant: str) -> None:
        super().__init__()
        self.variant = variant
        if variant == "algorithm1":
            self.couple = CrossAttentionBlock(dim, heads, context_len=1)  # contextual coupling
            self.abstract = CrossAttentionBlock(dim, heads, context_len=1)  # pyramidal abstraction
        else:
            self.fuse = CrossAttentionBlock(dim, heads, context_len=3)
            self.position = nn.Parameter(torch.zeros(3, dim))
            nn.init.normal_(self.position, std=0.02)

    def forward(self, m: torch.Tensor) -> torch.Tensor:
        B, L, D = m.shape
        a, b, c = m[:, :-2], m[:, 1:-1], m[:, 2:]  # (B, L-2, D) each
        flat = lambda x: x.reshape(B * (L - 2), 1, D)  # one window per row
        if self.variant == "algorithm1":
            m_hat = self.couple(flat(b), flat(a))
            out = self.abstract(flat(c), m_hat)
        else:
            window = torch.stack([a, b, c], dim=2).reshape(B * (L - 2), 3, D) + self.position
            out = self.fuse(flat(c), window)
        return out.reshape(B, L - 2, D)


class MemoryPyramid(nn.Module):
    def __init__(self, cfg: PolicyConfig) -> None:
        super().__init__()
        self.num_levels = (cfg.history_len - 1) // 2  # K in Algorithm 1
        self.levels = nn.ModuleList(PyramidLevel(cfg.frame_dim, cfg.attn_heads, cfg.pyramid_variant) for _ in range(self.num_levels))

    def forward(self, history: torch.Tensor) -> list[torch.Tensor]:
        """(B, L_0, D) history tokens -> every level of the pyramid, bottom first: [(B, L_0, D), (B, L_0-2, D), ...]."""
        banks = [history]
        for level in self.levels:
            banks.append(level(banks[-1]))
        return banks

    @staticmethod
    def readout(banks: list[torch.Tensor]) -> list[torch.Tensor]:
        """r^(l) = Last(M^(l)) for every level l (eq. 8)."""
        return [bank[:, -1] for bank in banks]
