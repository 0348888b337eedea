"""Padded batches for ``GlueStick.forward``: pairs of different sizes in one batch, with masks.

Used by training (several pairs per step); inference matches one pair at a time.
"""

from __future__ import annotations

from typing import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor

from .gluestick import image_size_wh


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
