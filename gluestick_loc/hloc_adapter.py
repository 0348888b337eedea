"""Use gluestick_loc's matchers from hloc's ``match_features``.

hloc finds a matcher by module name under ``hloc.matchers`` and takes the ``BaseModel``
subclass *defined in that module*. To plug ours in, create ``hloc/matchers/gluestick_loc.py``:

.. code-block:: python

    from ..utils.base_model import BaseModel
    from gluestick_loc.hloc_adapter import HlocMatcherMixin

    class GlueStickLoc(HlocMatcherMixin, BaseModel):
        pass

and name it in a match conf (features from ``gluestick_loc.extract``, which hloc reads as is)::

    conf = {"output": "matches-gluestick_loc",
            "model": {"name": "gluestick_loc", "config": "sift_gluestick"}}
    match_features.main(conf, pairs, features="features", export_dir=outputs)

hloc passes each image's datasets with a ``0``/``1`` suffix as batched tensors; the mixin
rebuilds FeatureDicts, runs the configured matcher and returns batched tensors with the
names hloc and other joint matchers use (``matches0``, ``matching_scores0``,
``line_matches0``, ``line_matching_scores0``).
"""

from __future__ import annotations

import numpy as np
import torch

from .config import DEFAULT_CONFIG, load_config
from .features import FEATURE_KEYS, to_storage
from .models import build_matcher


class HlocMatcherMixin:
    default_conf = {"config": DEFAULT_CONFIG, "overrides": []}
    required_inputs = ["keypoints0", "keypoints1", "descriptors0", "descriptors1", "lines0", "lines1",
                       "lines_junc_idx0", "lines_junc_idx1"]

    def _init(self, conf):
        full = load_config(conf["config"], list(conf.get("overrides", [])))
        self.net = build_matcher(full.matcher)

    @staticmethod
    def _features(data: dict, i: int) -> dict:
        group = {}
        for key in FEATURE_KEYS:
            value = data.get(f"{key}{i}")
            if value is None and key == "image_size" and f"image{i}" in data:
                h, w = data[f"image{i}"].shape[-2:]  # hloc's dummy image tensor
                value = torch.tensor([[w, h]])
            if value is None:
                raise KeyError(f"hloc input lacks '{key}{i}': extract the features with gluestick_loc.extract")
            value = value.detach().cpu().numpy() if torch.is_tensor(value) else np.asarray(value)
            group[key] = value[0]  # hloc's DataLoader adds a batch dimension (and casts to float)
        return to_storage(group)

    def _forward(self, data: dict) -> dict:
        pred = self.net(self._features(data, 0), self._features(data, 1))
        out = {}
        for k in ("matches0", "matches1", "line_matches0", "line_matches1"):
            out[k] = torch.from_numpy(np.asarray(pred[k], dtype=np.int64))[None]
        for k in ("matching_scores0", "matching_scores1", "line_matching_scores0", "line_matching_scores1"):
            out[k] = torch.from_numpy(np.asarray(pred[k], dtype=np.float32))[None]
        return out
