"""Correspondences between two feature point clouds: cosine nearest neighbours both ways, ratio test.

Every pixel of a view is a point (invalid-depth pixels are masked, never dropped, so batches stay
even). For each source point we need its two nearest target features (cosine distance D = 1 - cos)
for Lowe's ratio r = D1 / D2 and the weight w = 1 - r; the top k / 2 weights of each direction are kept.

Three ways to find the two nearest neighbours (``mode``):

- ``full``: exact, chunked dense similarity. About 1 s per pair at 96 x 128 on one core.
- ``coarse_to_fine`` (default): the similarity of s x s-pooled features (``shortlist_dtype``) shortlists
  ``c`` coarse cells per source cell; the exact top-2 is then taken over the full-resolution pixels of those cells.
  Every full-resolution pixel is still a source, and D1, D2 are exact float32 distances to
  full-resolution features, so the ratio keeps the statistics of full matching (stride-2 matching
  hid the trained model's gain in the feasibility run). It is exact whenever the true two nearest
  neighbours lie in the shortlisted cells.
- ``random_grid``: exact matching restricted to a random stride-2 subgrid of both views (sources
  and targets): the feasibility run's cheap training mode.

The search runs without autograd; the kept k correspondences' weights are then recomputed from the
features with autograd, which is all the gradient that flows (the top-k selection is not differentiable).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import torch

logger = logging.getLogger(__name__)

MODES = ("full", "coarse_to_fine", "random_grid")
_INVALID_PENALTY = 4.0  # cosine similarity is >= -1: subtracting 4 ranks invalid targets last
_OFFSET = 5.0  # added to the fine similarities by the matmul itself: valid targets' in [4, 6], invalid in [0, 2]
_FIXED = float(1 << 20)  # fixed-point steps per unit of similarity in the nearest-neighbour searches (``_top2``)
_CHUNK = 2048  # source rows per dense block: bounds memory at CHUNK x N floats
_CANDIDATE_FLOATS = 1 << 20  # gathered candidate features per block of source cells in ``_refine`` (4 MB)


@dataclass
class Correspondences:
    """k correspondences per batch element, the first k/2 from a -> b, the rest from b -> a.

    idx_a, idx_b: (B, k) int64 flat pixel indices (row-major in the (H, W) feature map) of views a and b.
    weight: (B, k) float32 in [0, 1], differentiable w.r.t. the features; 0 for padding (too few valid
    points) so that it drops out of every weighted sum.
    """

    idx_a: torch.Tensor
    idx_b: torch.Tensor
    weight: torch.Tensor


def find_correspondences(
    feat_a: torch.Tensor,
    valid_a: torch.Tensor,
    feat_b: torch.Tensor,
    valid_b: torch.Tensor,
    k: int = 400,
    mode: str = "coarse_to_fine",
    ratio_test: bool = True,
    coarse_factor: int = 2,
    coarse_candidates: int = 8,
    generator: torch.Generator | None = None,
    shortlist_dtype: torch.dtype = torch.float32,
) -> Correspondences:
    """Top-k correspondences between views a and b, k / 2 from each direction.

    feat_a, feat_b: (B, F, H, W) unit-norm features. valid_a, valid_b: (B, H, W) bool, valid depth.
    ``ratio_test`` False is the paper's ablation: weight by feature similarity, w = 1 - D1 = cos.
    ``generator`` draws the subgrid offset of ``random_grid``. ``shortlist_dtype``: the coarse similarity's
    precision (bfloat16 is precise enough for a shortlist, and faster where the CPU has it natively).
    """
    if mode not in MODES:
        raise ValueError(f"unknown matching mode {mode!r} (one of {', '.join(MODES)})")
    B, F, H, W = feat_a.shape
    flat_a = feat_a.flatten(2).transpose(1, 2).contiguous()  # (B, N, F): rows gathered many times
    flat_b = feat_b.flatten(2).transpose(1, 2).contiguous()
    va, vb = valid_a.flatten(1), valid_b.flatten(1)
    with torch.no_grad():
        if mode == "coarse_to_fine":
            src_ab, nn_ab, src_ba, nn_ba = _coarse_to_fine(
                feat_a, valid_a, feat_b, valid_b, coarse_factor, coarse_candidates, shortlist_dtype
            )
        else:
            if mode == "random_grid":
                oy, ox = (int(v) for v in torch.randint(0, 2, (2,), generator=generator))
                grid = _subgrid(H, W, 2, oy, ox, feat_a.device)
            else:
                grid = torch.arange(H * W, device=feat_a.device)
            src_ab = src_ba = grid.expand(B, -1)
            nn_ab = grid[_dense_top2(flat_a[:, grid].detach(), flat_b[:, grid].detach(), vb[:, grid])]
            nn_ba = grid[_dense_top2(flat_b[:, grid].detach(), flat_a[:, grid].detach(), va[:, grid])]
    half = k // 2
    a1, b1, w1 = _select(flat_a, va, flat_b, vb, src_ab, nn_ab, half, ratio_test)
    b2, a2, w2 = _select(flat_b, vb, flat_a, va, src_ba, nn_ba, k - half, ratio_test)
    return Correspondences(torch.cat([a1, a2], 1), torch.cat([b1, b2], 1), torch.cat([w1, w2], 1))


def _weights(src: torch.Tensor, nn1: torch.Tensor, nn2: torch.Tensor, ratio_test: bool) -> torch.Tensor:
    """w = 1 - D1 / D2 (ratio test) or 1 - D1, D = 1 - cos; src, nn1, nn2: (..., F) unit vectors."""
    d1 = 1.0 - (src * nn1).sum(-1)
    if not ratio_test:
        return (1.0 - d1).clamp(0.0, 1.0)
    d2 = 1.0 - (src * nn2).sum(-1)
    return (1.0 - d1 / d2.clamp_min(1e-6)).clamp(0.0, 1.0)


def _gather(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """x: (B, N, C), idx: (B, M) -> (B, M, C).

    Whole rows by ``index_select`` of the flattened (contiguous) batch, not an element-wise ``gather``: with the
    features flattened contiguous once, a pair's matching takes 67 ms instead of 72 on one CPU thread.
    """
    B, N, C = x.shape
    rows = (idx + torch.arange(B, device=idx.device).unsqueeze(1) * N).flatten()
    return x.reshape(B * N, C).index_select(0, rows).view(B, -1, C)


def _select(
    flat_s: torch.Tensor,
    valid_s: torch.Tensor,
    flat_d: torch.Tensor,
    valid_d: torch.Tensor,
    src: torch.Tensor,
    nn: torch.Tensor,
    count: int,
    ratio_test: bool,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The ``count`` best-weighted of the candidate matches src -> nn[..., 0].

    flat_s, flat_d: (B, N, F); valid_s, valid_d: (B, N) bool; src: (B, M) source pixel indices;
    nn: (B, M, 2) nearest and second-nearest target pixel indices. Returns source indices, target
    indices (B, count) and weights (B, count) recomputed with autograd.
    """
    with torch.no_grad():
        ok = torch.gather(valid_s, 1, src) & torch.gather(valid_d, 1, nn[..., 0])
        w = _weights(_gather(flat_s, src), _gather(flat_d, nn[..., 0]), _gather(flat_d, nn[..., 1]), ratio_test)
        w = torch.where(ok, w, torch.full_like(w, -1.0))
        count = min(count, w.shape[1])
        top = w.topk(count, dim=1).indices
        ok_top = torch.gather(ok, 1, top)
    s_idx = torch.gather(src, 1, top)
    d1 = torch.gather(nn[..., 0], 1, top)
    d2 = torch.gather(nn[..., 1], 1, top)
    weight = _weights(_gather(flat_s, s_idx), _gather(flat_d, d1), _gather(flat_d, d2), ratio_test)
    return s_idx, d1, weight * ok_top


def _source(feat: torch.Tensor, scale: float = 1.0) -> torch.Tensor:
    """(B, N, F) source features -> (B, N, F + 1): scaled, and a column of ``scale`` to meet ``_target``'s last one."""
    return torch.cat([feat * scale if scale != 1.0 else feat, torch.full_like(feat[..., :1], scale)], -1)


def _target(feat: torch.Tensor, valid: torch.Tensor, offset: float = _OFFSET) -> torch.Tensor:
    """(B, N, F) target features, (B, N) bool -> (B, N, F + 1), so that one matmul with ``_source(x, scale)`` gives
    ``scale * (cos + offset)`` for valid targets and ``scale * (cos + offset - 4)`` for invalid ones: every invalid
    target below every valid one and, with the default offset, every similarity >= 0, with no pass over the
    similarities after the matmul."""
    extra = offset - _INVALID_PENALTY * (~valid).to(feat.dtype).unsqueeze(-1)
    return torch.cat([feat, extra], -1)


def _dense_top2(src: torch.Tensor, dst: torch.Tensor, valid_dst: torch.Tensor) -> torch.Tensor:
    """Exact two nearest neighbours by cosine: src (B, Ns, F), dst (B, Nd, F) -> (B, Ns, 2) indices into dst."""
    s_ext, d_ext = _source(src, _FIXED), _target(dst, valid_dst)
    out = torch.empty(src.shape[0], src.shape[1], 2, dtype=torch.int64, device=src.device)
    for b in range(src.shape[0]):
        for start in range(0, src.shape[1], _CHUNK):
            sim = s_ext[b, start : start + _CHUNK] @ d_ext[b].T
            out[b, start : start + _CHUNK] = _top2(sim)
    return out


def _subgrid(H: int, W: int, stride: int, oy: int, ox: int, device: torch.device) -> torch.Tensor:
    """Flat indices (M,) of pixels (oy + stride i, ox + stride j) of an (H, W) image."""
    rows = torch.arange(oy, H, stride, device=device)
    cols = torch.arange(ox, W, stride, device=device)
    return (rows[:, None] * W + cols[None, :]).flatten()


def _pool(feat: torch.Tensor, valid: torch.Tensor, s: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean of the valid unit features in each s x s cell, renormalised.

    feat: (B, F, H, W), valid: (B, H, W) -> (B, Nc, F) coarse features and (B, Nc) bool (any valid).
    """
    v = valid.unsqueeze(1).to(feat.dtype)
    total = torch.nn.functional.avg_pool2d(feat * v, s)
    count = torch.nn.functional.avg_pool2d(v, s)
    pooled = torch.nn.functional.normalize(total / count.clamp_min(1e-6), dim=1)
    return pooled.flatten(2).transpose(1, 2), (count > 0).flatten(1)


def _blocks(feat: torch.Tensor, s: int) -> torch.Tensor:
    """(B, C, H, W) -> (B, Nc, s * s, C): the full-resolution pixels of each coarse cell."""
    B, C, H, W = feat.shape
    x = feat.reshape(B, C, H // s, s, W // s, s).permute(0, 2, 4, 3, 5, 1)
    return x.reshape(B, (H // s) * (W // s), s * s, C)


def _cell_pixels(H: int, W: int, s: int, device: torch.device) -> torch.Tensor:
    """(Nc, s * s) flat full-resolution indices of each coarse cell's pixels, in ``_blocks`` order."""
    base = _subgrid(H, W, s, 0, 0, device)
    offs = (torch.arange(s, device=device)[:, None] * W + torch.arange(s, device=device)[None, :]).flatten()
    return base[:, None] + offs[None, :]


def _coarse_to_fine(
    feat_a: torch.Tensor,
    valid_a: torch.Tensor,
    feat_b: torch.Tensor,
    valid_b: torch.Tensor,
    s: int,
    c: int,
    dtype: torch.dtype = torch.float32,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Two nearest neighbours of every pixel, both directions, via a shortlist of coarse cells.

    feat_*: (B, F, H, W) unit; valid_*: (B, H, W). Returns (src_ab (B, N), nn_ab (B, N, 2),
    src_ba, nn_ba): source pixel indices and their nearest / second-nearest target pixel indices.
    """
    B, F, H, W = feat_a.shape
    if H % s or W % s:
        raise ValueError(f"image size {H}x{W} is not divisible by the coarse factor {s}")
    ca, cva = _pool(feat_a, valid_a, s)
    cb, cvb = _pool(feat_b, valid_b, s)
    c = min(c, ca.shape[1])
    # The shortlist may be in bf16 (the exact float32 top-2 follows). Two matmuls rather than one shared
    # matrix: transposing the (Nc, Nc) matrix for column-wise top-c costs 4x a matmul on CPU.
    top_ab = _shortlist(torch.bmm(_source(ca).to(dtype), _target(cb, cvb, 1.0).to(dtype).transpose(1, 2)), c)
    top_ba = _shortlist(torch.bmm(_source(cb).to(dtype), _target(ca, cva, 1.0).to(dtype).transpose(1, 2)), c)
    cells = _cell_pixels(H, W, s, feat_a.device)  # (Nc, s*s)
    src = cells.flatten().expand(B, -1)  # block order of the sources
    # Each view's pixels in block order once, as the source of one direction and the target of the other.
    blocks_a, blocks_b = _blocks(feat_a, s).flatten(1, 2), _blocks(feat_b, s).flatten(1, 2)
    valid_blocks_a = _blocks(valid_a.unsqueeze(1), s).flatten(1, 2)[..., 0]
    valid_blocks_b = _blocks(valid_b.unsqueeze(1), s).flatten(1, 2)[..., 0]
    nn_ab = _refine(blocks_a, blocks_b, valid_blocks_b, top_ab, cells)
    nn_ba = _refine(blocks_b, blocks_a, valid_blocks_a, top_ba, cells)
    return src, nn_ab, src, nn_ba


def _shortlist(sim: torch.Tensor, c: int) -> torch.Tensor:
    """(B, Nc, c) indices of the ``c`` largest of each row of ``sim`` (B, Nc, Nc'): cosines + 1 of the valid cells
    (>= 0), negative for cells without valid depth (``_target(x, valid, 1.0)``).

    Non-negative IEEE floats order as their bits read as integers, and ``topk`` over integers is a third faster than
    over floats (no NaN to order): the same cells, 2.9 -> 1.9 ms a direction here. Negative floats read as negative
    integers, below every valid cell (in reverse order among themselves: any cell without depth is as useless as
    another). An offset of 1, not more, keeps the similarities' precision where the shortlist is in bfloat16.
    """
    bits = {torch.float32: torch.int32, torch.bfloat16: torch.int16, torch.float16: torch.int16}[sim.dtype]
    return sim.view(bits).topk(c, dim=2).indices


def _refine(
    blocks_s: torch.Tensor, blocks_d: torch.Tensor, valid_d: torch.Tensor, top: torch.Tensor, cells: torch.Tensor
) -> torch.Tensor:
    """Exact top-2 of every source pixel over the pixels of its cell's shortlisted target cells.

    blocks_s, blocks_d: (B, Nc * s * s, F) features in block order (``_blocks``); valid_d: (B, Nc * s * s) bool, the
    same order; top: (B, Nc, c) shortlisted target cells per source cell; cells: (Nc, s*s). Returns
    (B, Nc * s * s, 2) target pixel indices, sources in block order.
    """
    B, Nc, c = top.shape
    s2 = cells.shape[1]
    src = _source(blocks_s, _FIXED).view(B, Nc, s2, -1)  # (B, Nc, s2, F+1)
    dst = _target(blocks_d, valid_d).view(B * Nc, -1)  # one row per cell
    # Whole cells are contiguous rows: index_select copies them 10x faster than an element-wise gather.
    rows = top + torch.arange(B, device=top.device).view(B, 1, 1) * Nc
    cand = cells[top].flatten(2)  # (B, Nc, M) pixel indices, in the order of the gathered candidates
    # A few source cells at a time: each block's candidates (a 96 x 128 view's all at once: 26 MB) stay in cache and
    # reuse freed memory, where all of them at once are fresh pages to fault in on every call.
    step = max(1, _CANDIDATE_FLOATS // (B * c * s2 * src.shape[-1]))
    nn = []
    for a in range(0, Nc, step):
        gathered = dst.index_select(0, rows[:, a : a + step].flatten()).view(B, -1, c * s2, src.shape[-1])
        best = _top2(torch.matmul(src[:, a : a + step], gathered.transpose(-1, -2)))  # (B, n, s2, 2) positions
        nn.append(torch.gather(cand[:, a : a + step].unsqueeze(2).expand(-1, -1, s2, -1), 3, best))
    return torch.cat(nn, 1).flatten(1, 2)


_PACKED_BITS = 8  # up to 256 candidates: their position in the low bits of the similarity (``_top2``)


def _top2(sim: torch.Tensor) -> torch.Tensor:
    """Indices (..., 2) of the two largest entries along the last dim of ``sim``: similarities in fixed-point steps,
    non-negative floats below 2^23 (``_source(x, _FIXED)`` against ``_target``).

    Up to 256 entries (the coarse-to-fine candidates), each similarity becomes an integer with its position in the low
    8 bits, and two ``amax`` passes over the integers find both: a pair's matching 63 -> 53 ms on one CPU thread,
    against two ``argmax`` passes (``topk(2)`` is no faster). The fixed point's step, 2^-20 of a cosine, can only
    reorder candidates that close (float32 cosines of unit vectors are no more precise). The matmul itself scales and
    offsets the similarities, so no pass over them comes before the integer conversion. Longer rows: ``topk``. A
    single entry is both.
    """
    n = sim.shape[-1]
    if n == 1:
        return torch.zeros(*sim.shape[:-1], 2, dtype=torch.int64, device=sim.device)
    if n > 1 << _PACKED_BITS:
        return sim.topk(2, dim=-1).indices
    low = (1 << _PACKED_BITS) - 1
    # At most 6 * 2^20 steps, shifted 8 bits left: still within an int32.
    packed = sim.to(torch.int32).bitwise_left_shift_(_PACKED_BITS)
    packed.bitwise_or_(torch.arange(n, dtype=torch.int32, device=sim.device))
    i1 = (packed.amax(-1, keepdim=True) & low).long()
    packed.scatter_(-1, i1, -1)
    i2 = (packed.amax(-1, keepdim=True) & low).long()
    return torch.cat([i1, i2], -1)
