"""SuperPoint keypoint detector and descriptor (DeTone et al., CVPR-W 2018).

A re-implementation of the network and post-processing used by the GlueStick reference
front-end, loading the Magic Leap ``superpoint_v1.pth`` weights unchanged (flat state
dict, keys ``conv1a.weight`` ... ``convDb.bias``).

Coordinate convention: keypoints are (x, y) = (column, row) of the full-resolution score
map, i.e. integer pixel coordinates with pixel centres at integers (hloc convention).
"""

from __future__ import annotations

import os
from typing import Any, Mapping

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ..config import merge_options

DEFAULT_CONF: dict[str, Any] = {
    "has_detector": True,
    "has_descriptor": True,
    "descriptor_dim": 256,
    "return_all": False,
    "sparse_outputs": True,
    "nms_radius": 4,
    "detection_threshold": 0.005,
    "max_num_keypoints": -1,  # -1: no limit; 0: dense descriptors only
    "force_num_keypoints": False,
    "remove_borders": 4,
}
# Keys of the reference conf that do not change inference; accepted and ignored.
_IGNORED_KEYS = {"name", "trainable", "freeze_batch_normalization"}

_ENCODER = [("conv1a", 1, 64), ("conv1b", 64, 64), ("conv2a", 64, 64), ("conv2b", 64, 64),
            ("conv3a", 64, 128), ("conv3b", 128, 128), ("conv4a", 128, 128), ("conv4b", 128, 128)]


def max_pool_2x2(x: torch.Tensor) -> torch.Tensor:
    """``F.max_pool2d(x, 2, 2)`` of [B, C, H, W] -> [B, C, H // 2, W // 2], bit for bit, as the
    maximum of the four strided views: on CPU that skips the int64 indices max_pool2d writes too
    (about half the time at full resolution). Odd trailing rows / columns are dropped, as there."""
    h, w = x.shape[-2] // 2 * 2, x.shape[-1] // 2 * 2
    x = x[..., :h, :w]
    return torch.maximum(torch.maximum(x[..., 0::2, 0::2], x[..., 1::2, 0::2]),
                         torch.maximum(x[..., 0::2, 1::2], x[..., 1::2, 1::2]))


def _max_pool_torch(x: torch.Tensor, radius: int) -> torch.Tensor:
    # max_pool2d pads with -inf, so the padding never wins.
    return F.max_pool2d(x, kernel_size=2 * radius + 1, stride=1, padding=radius)


def _simple_nms_torch(scores: torch.Tensor, radius: int) -> torch.Tensor:
    zeros = torch.zeros_like(scores)
    max_mask = scores == _max_pool_torch(scores, radius)
    for _ in range(2):
        supp_mask = _max_pool_torch(max_mask.float(), radius) > 0
        supp_scores = torch.where(supp_mask, zeros, scores)
        new_max_mask = supp_scores == _max_pool_torch(supp_scores, radius)
        max_mask = max_mask | (new_max_mask & ~supp_mask)
    return torch.where(max_mask, scores, zeros)


def _simple_nms_opencv(scores: np.ndarray, radius: int) -> np.ndarray:
    # Same algorithm with cv2.dilate as the (exact) max filter: ~50x faster than
    # max_pool2d on CPU. The -inf constant border plays the role of the pooling padding.
    kernel = np.ones((2 * radius + 1, 2 * radius + 1), np.uint8)

    def max_filter(x: np.ndarray) -> np.ndarray:
        return cv2.dilate(x, kernel, borderType=cv2.BORDER_CONSTANT, borderValue=-np.inf)

    max_mask = scores == max_filter(scores)
    for _ in range(2):
        supp_mask = cv2.dilate(max_mask.view(np.uint8), kernel, borderType=cv2.BORDER_CONSTANT,
                               borderValue=0) > 0
        supp_scores = np.where(supp_mask, np.float32(0), scores)
        new_max_mask = supp_scores == max_filter(supp_scores)
        max_mask |= new_max_mask & ~supp_mask
    return np.where(max_mask, scores, np.float32(0))


def simple_nms(scores: torch.Tensor, radius: int) -> torch.Tensor:
    """Non-maximum suppression on a dense score map [B, H, W] (values >= 0).

    A pixel survives if it equals the maximum of its (2r+1)^2 window; then twice: pixels
    within r of a survivor are suppressed, and maxima of the remaining scores that are
    not suppressed are added. Equal neighbouring maxima are all kept (no tie breaking).
    Returns the scores with non-surviving pixels set to 0. CPU float32 maps go through
    OpenCV (bit-identical result), other devices through torch max_pool2d.
    """
    if radius < 0:
        raise ValueError(f"nms_radius must be >= 0, got {radius}")
    if scores.device.type == "cpu" and scores.dtype == torch.float32 and scores.ndim == 3:
        out = [_simple_nms_opencv(np.ascontiguousarray(s.detach().numpy()), radius) for s in scores]
        return torch.from_numpy(np.stack(out)) if out else scores.clone()
    return _simple_nms_torch(scores, radius)


def sample_descriptors(keypoints: torch.Tensor, descriptors: torch.Tensor, s: int = 8) -> torch.Tensor:
    """Bilinearly sample L2-normalised descriptors at pixel keypoints.

    keypoints [B, N, 2] (x, y) full-resolution pixels; descriptors [B, C, Hc, Wc] coarse map.
    Returns [B, C, N]. Uses the reference convention: x is mapped to the grid_sample
    coordinate ``2 * (x - s/2 + 0.5) / (Wc*s - s/2 - 0.5) - 1`` with align_corners=True,
    i.e. pixel 3.5 hits coarse column 0 and pixel 8*Wc - 1 hits column Wc - 1 (not the
    plain (x + 0.5)/8 - 0.5). Outside the map the sample blends with zeros.
    """
    b, c, h, w = descriptors.shape
    kpts = keypoints - s / 2 + 0.5
    kpts = kpts / torch.tensor([w * s - s / 2 - 0.5, h * s - s / 2 - 0.5],
                               dtype=kpts.dtype, device=kpts.device)
    kpts = kpts * 2 - 1
    sampled = F.grid_sample(descriptors, kpts.view(b, 1, -1, 2).to(descriptors.dtype),
                            mode="bilinear", align_corners=True)
    return F.normalize(sampled.reshape(b, c, -1), p=2, dim=1)


def load_superpoint_state_dict(path: str | os.PathLike) -> dict[str, torch.Tensor]:
    """Read a ``superpoint_v1.pth``-style flat state dict (weights_only torch.load).

    Raises ValueError naming the file when it is not a SuperPoint state dict.
    """
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # corrupt file, pickle with code, ...
        raise ValueError(f"Cannot read SuperPoint weights from {path}: {err}") from err
    if not isinstance(state, Mapping) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise ValueError(f"{path} is not a flat state dict of tensors (SuperPoint superpoint_v1.pth layout)")
    from ..weights import check_finite  # a NaN tensor is refused naming it, as for the matchers

    check_finite(state, path)
    return dict(state)


class SuperPoint(nn.Module):
    """SuperPoint network with the reference post-processing.

    Input of ``forward``: image [B, 1, H, W] (or [B, 3, H, W], converted to grey with
    weights 0.299/0.587/0.114), float in [0, 1]. Outputs (sparse_outputs):
      keypoints [B, n, 2] float32 (x, y) integer pixels, keypoint_scores [B, n],
      descriptors [B, D, n] (L2-normalised); with return_all also
      dense_descriptors = all_descriptors [B, D, H//8, W//8] and dense_score
      [B, 8*(H//8), 8*(W//8)] (softmax scores before NMS).
    Batch outputs are stacked tensors when B == 1 or force_num_keypoints, else lists.
    """

    default_conf = DEFAULT_CONF

    def __init__(self, conf: Mapping[str, Any] | None = None, weights: str | os.PathLike | None = None):
        super().__init__()
        self.conf = merge_options(DEFAULT_CONF, conf, "SuperPoint conf keys", ignore=_IGNORED_KEYS)
        if self.conf["force_num_keypoints"] and self.conf["max_num_keypoints"] <= 0:
            raise ValueError("force_num_keypoints needs max_num_keypoints > 0")

        self.relu = nn.ReLU(inplace=True)
        for name, cin, cout in _ENCODER:
            setattr(self, name, nn.Conv2d(cin, cout, kernel_size=3, stride=1, padding=1))
        c4, c5 = 128, 256
        if self.conf["has_detector"]:
            self.convPa = nn.Conv2d(c4, c5, kernel_size=3, stride=1, padding=1)
            self.convPb = nn.Conv2d(c5, 65, kernel_size=1, stride=1, padding=0)
        if self.conf["has_descriptor"]:
            self.convDa = nn.Conv2d(c4, c5, kernel_size=3, stride=1, padding=1)
            self.convDb = nn.Conv2d(c5, self.conf["descriptor_dim"], kernel_size=1, stride=1, padding=0)
        # channels_last halves the CPU time of the full-resolution convolutions (oneDNN);
        # load_state_dict copies into these tensors and keeps their layout.
        self.to(memory_format=torch.channels_last)
        if weights is not None:
            self.load_weights(weights)
        self.eval()

    def load_weights(self, path: str | os.PathLike) -> None:
        """Load a ``superpoint_v1.pth`` file; ValueError listing mismatching keys/shapes."""
        state = load_superpoint_state_dict(path)
        expected = self.state_dict()
        missing = sorted(set(expected) - set(state))
        unexpected = sorted(set(state) - set(expected))
        bad_shape = sorted(k for k in set(expected) & set(state) if expected[k].shape != state[k].shape)
        if missing or unexpected or bad_shape:
            def fmt(keys: list[str]) -> str:
                return ", ".join(keys[:8]) + (f", ... ({len(keys)} in all)" if len(keys) > 8 else "")
            parts = []
            if missing:
                parts.append(f"missing keys: {fmt(missing)}")
            if unexpected:
                parts.append(f"unexpected keys: {fmt(unexpected)}")
            if bad_shape:
                parts.append("shape mismatch: " + fmt(
                    [f"{k} {tuple(state[k].shape)} != {tuple(expected[k].shape)}" for k in bad_shape]))
            raise ValueError(f"{path} is not a SuperPoint (superpoint_v1.pth) state dict: " + "; ".join(parts))
        self.load_state_dict(state, strict=True)

    def encode(self, image: torch.Tensor) -> torch.Tensor:
        """Shared VGG-style encoder: [B, 1, H, W] -> [B, 128, H//8, W//8]."""
        x = image.contiguous(memory_format=torch.channels_last)
        for i, (name, _, _) in enumerate(_ENCODER):
            x = getattr(self, name)(x)
            if i in (1, 3, 5):
                # relu and max-pool commute exactly; pooling first runs relu on 4x fewer values.
                x = max_pool_2x2(x)
            x = self.relu(x)
        return x

    def dense_scores(self, features: torch.Tensor) -> torch.Tensor:
        """Detector head: coarse features -> softmax scores [B, 8Hc, 8Wc] (dustbin dropped)."""
        logits = self.convPb(self.relu(self.convPa(features)))
        scores = F.softmax(logits, dim=1)[:, :-1]
        b, _, hc, wc = scores.shape
        # Depth-to-space: channel c of cell (i, j) -> pixel (8i + c // 8, 8j + c % 8).
        scores = scores.permute(0, 2, 3, 1).reshape(b, hc, wc, 8, 8)
        return scores.permute(0, 1, 3, 2, 4).reshape(b, hc * 8, wc * 8)

    def dense_descriptors(self, features: torch.Tensor) -> torch.Tensor:
        """Descriptor head: coarse features -> L2-normalised [B, D, Hc, Wc]."""
        desc = self.convDb(self.relu(self.convDa(features)))
        return F.normalize(desc, p=2, dim=1)

    def extract_keypoints(self, dense_score: torch.Tensor, image_hw: tuple[int, int],
                          generator: torch.Generator | None = None
                          ) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        """NMS, threshold, border removal, top-k (and forced filling) on [B, Hs, Ws] scores.

        Returns per-image lists of keypoints [n, 2] (x, y) float32 and scores [n].
        """
        conf = self.conf
        b, hs, ws = dense_score.shape
        nms = simple_nms(dense_score, conf["nms_radius"])
        k = conf["max_num_keypoints"]
        border = conf["remove_borders"]
        out_kpts, out_scores = [], []
        for i in range(b):
            if k == 0:
                kpts = torch.zeros((0, 2), dtype=dense_score.dtype, device=dense_score.device)
                scores = torch.zeros((0,), dtype=dense_score.dtype, device=dense_score.device)
            else:
                # Row-major candidates (torch.nonzero order), strictly above the threshold.
                ij = torch.nonzero(nms[i] > conf["detection_threshold"])
                if border:
                    keep = ((ij[:, 0] >= border) & (ij[:, 0] < hs - border)
                            & (ij[:, 1] >= border) & (ij[:, 1] < ws - border))
                    ij = ij[keep]
                scores = nms[i][ij[:, 0], ij[:, 1]]
                if 0 < k < len(scores):
                    scores, order = torch.topk(scores, k, dim=0, sorted=True)
                    ij = ij[order]
                kpts = ij.flip(1).to(dense_score.dtype)  # (row, col) -> (x, y)
                if conf["force_num_keypoints"] and len(kpts) < k:
                    h, w = image_hw
                    n_fill = k - len(kpts)
                    rand = torch.rand((n_fill, 2), generator=generator, dtype=kpts.dtype)
                    rand = rand.to(kpts.device) * torch.tensor([w - 1, h - 1], dtype=kpts.dtype,
                                                               device=kpts.device)
                    kpts = torch.cat([kpts, rand])
                    scores = torch.cat([scores, scores.new_zeros(n_fill)])
            out_kpts.append(kpts)
            out_scores.append(scores)
        return out_kpts, out_scores

    @torch.no_grad()
    def forward(self, image: torch.Tensor, generator: torch.Generator | None = None) -> dict[str, Any]:
        """Run the network; see the class docstring for inputs/outputs.

        ``generator`` seeds the random keypoints of force_num_keypoints (reproducible runs).
        """
        if image.ndim != 4 or image.shape[1] not in (1, 3):
            raise ValueError(f"SuperPoint expects an image tensor [B, 1 or 3, H, W], got {tuple(image.shape)}")
        if min(image.shape[-2:]) < 8:
            raise ValueError(f"SuperPoint needs images of at least 8x8 pixels, got {tuple(image.shape[-2:])}")
        if image.shape[1] == 3:
            weights = image.new_tensor([0.299, 0.587, 0.114]).view(1, 3, 1, 1)
            image = (image * weights).sum(1, keepdim=True)
        conf = self.conf
        features = self.encode(image)
        pred: dict[str, Any] = {}
        if conf["has_detector"]:
            dense_score = self.dense_scores(features)
            if conf["return_all"]:
                pred["dense_score"] = dense_score
        if conf["has_descriptor"]:
            dense_desc = self.dense_descriptors(features)
            if conf["return_all"]:
                pred["dense_descriptors"] = dense_desc
                pred["all_descriptors"] = dense_desc
        if conf["has_detector"] and conf["sparse_outputs"]:
            kpts, scores = self.extract_keypoints(dense_score, tuple(image.shape[-2:]), generator)
            pred["keypoints"], pred["keypoint_scores"] = kpts, scores
            if conf["has_descriptor"]:
                pred["descriptors"] = [sample_descriptors(k[None], d[None], 8)[0]
                                       for k, d in zip(kpts, dense_desc)]
            if len(kpts) == 1 or conf["force_num_keypoints"]:
                for key in ("keypoints", "keypoint_scores", "descriptors"):
                    if key in pred:
                        pred[key] = torch.stack(pred[key], 0)
        return pred
