"""Batches of pairs for ``GlueStick.forward``: each image's size, and pairs of different sizes
in one padded batch with its masks.

Training pads several pairs per step; inference matches one pair at a time (a padded batch of a
query's pairs is slower on the CPU: ``benchmarks.speed --localization --batched-pairs``).
"""

from __future__ import annotations

from typing import Any, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor


def image_size_wh(data: dict[str, Any], i: int, ref: Tensor) -> Tensor:
    """[B, 2] (w, h) size of image ``i`` of a batch: ``image_size{i}`` (a [B, 2] tensor, or a shape
    (..., h, w)), else the shape of ``image{i}``. ``ref``: keypoints [B, N, 2] (dtype, device, B)."""
    size = data.get(f"image_size{i}")
    if size is None:
        if f"image{i}" not in data:
            raise KeyError(f"GlueStick needs 'image_size{i}' or 'image{i}'")
        size = data[f"image{i}"].shape
    if isinstance(size, (tuple, list)):  # a shape: (..., h, w); torch.Size is a tuple
        h, w = size[-2:]
        return ref.new_tensor([[w, h]]).expand(ref.shape[0], 2)
    return size.to(ref).reshape(-1, 2)


PAD_KEYS = ("keypoints", "keypoint_scores", "descriptors", "lines", "lines_junc_idx", "line_scores")


def pad_pairs(batches: Sequence[dict[str, Tensor]]) -> dict[str, Tensor]:
    """Pairs of different sizes -> one padded batch for ``GlueStick.forward``.

    Each input is a batch of one pair with the keys of ``GlueStick`` (keypoints{i} [1,N_i,2],
    keypoint_scores{i}, descriptors{i} [1,C,N_i], lines{i}, lines_junc_idx{i}, line_scores{i},
    image_size{i} [1,2]). Image ``i`` is padded to the largest N_i / L_i of the batch with zeros
    (keypoints at pixel (0, 0), padded lines joining node 0 to itself) and ``mask{i}`` /
    ``line_mask{i}`` mark the real entries. In eval mode every pair's prediction equals its own
    unpadded one up to float rounding; in training the BatchNorm statistics pool the real nodes
    of the whole batch.
    """
    if not batches:
        raise ValueError("pad_pairs needs at least one pair")
    out: dict[str, Tensor] = {}
    for i in (0, 1):
        n = [d[f"keypoints{i}"].shape[1] for d in batches]
        nl = [d[f"lines{i}"].shape[1] for d in batches]
        for key in PAD_KEYS:
            axis = 2 if key == "descriptors" else 1  # descriptors are [1, C, N]
            size = max(nl) if key.startswith("line") else max(n)
            parts = []
            for d in batches:
                t = d[f"{key}{i}"]
                pad = [0, 0] * (t.dim() - 1 - axis) + [0, size - t.shape[axis]]
                parts.append(F.pad(t, pad))
            out[f"{key}{i}"] = torch.cat(parts)
        ar, arl = torch.arange(max(n)), torch.arange(max(nl))
        device = batches[0][f"keypoints{i}"].device
        out[f"mask{i}"] = (ar[None] < torch.tensor(n)[:, None]).to(device)
        out[f"line_mask{i}"] = (arl[None] < torch.tensor(nl)[:, None]).to(device)
        out[f"image_size{i}"] = torch.cat([image_size_wh(d, i, d[f"keypoints{i}"]) for d in batches])
    return out


def padding_masks(data: dict[str, Tensor], b: int, n: tuple[int, int], n_lines: tuple[int, int],
                  device: torch.device) -> tuple[tuple[Tensor, Tensor] | None, tuple[Tensor, Tensor] | None]:
    """The padding masks of a padded batch (``mask{i}``, ``line_mask{i}``; a missing one is all
    True), or (None, None) for an unpadded batch. Every pair needs a real node in each image."""
    keys = ("mask0", "mask1", "line_mask0", "line_mask1")
    if not any(data.get(k) is not None for k in keys):
        return None, None
    shapes = ((b, n[0]), (b, n[1]), (b, n_lines[0]), (b, n_lines[1]))
    masks = []
    for k, shape in zip(keys, shapes):
        m = data.get(k)
        m = torch.ones(shape, dtype=torch.bool, device=device) if m is None else m.to(device, torch.bool)
        if tuple(m.shape) != shape:
            raise ValueError(f"GlueStick: {k} has shape {tuple(m.shape)}, expected {shape}")
        masks.append(m)
    # a pair with no line in one image has no line layers at all (as unbatched): no line of it is real
    with_lines = masks[2].any(1, keepdim=True) & masks[3].any(1, keepdim=True)
    masks[2], masks[3] = masks[2] & with_lines, masks[3] & with_lines
    for i in (0, 1):
        empty = torch.nonzero(~masks[i].any(1)).flatten().tolist()
        if empty:
            raise ValueError(f"GlueStick: pairs {empty} of the padded batch have no real node in image {i} "
                             f"(match them alone: an image without nodes gets the empty prediction)")
    return (masks[0], masks[1]), (masks[2], masks[3])
