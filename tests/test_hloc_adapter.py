"""hloc is not on PyPI: this stand-in mirrors the parts of hloc that touch a matcher
(``BaseModel`` merging conf and checking inputs, the pair dataset adding suffixes and a
batch dimension and casting every dataset to float) so the adapter is tested the way hloc
calls it."""

import numpy as np
import torch

from gluestick_loc.hloc_adapter import HlocMatcherMixin
from gluestick_loc.models.nn_endpoints import NNEndpointsMatcher


class StandInBaseModel(torch.nn.Module):
    default_conf = {}
    required_inputs = []

    def __init__(self, conf):
        super().__init__()
        self.conf = {**self.default_conf, **conf}
        self._init(self.conf)

    def forward(self, data):
        for key in self.required_inputs:
            assert key in data, f"Missing key {key} in data"
        return self._forward(data)


class GlueStickLoc(HlocMatcherMixin, StandInBaseModel):
    pass


def toy_features(rng, n=30, lines=((0, 1), (2, 3), (4, 5))):
    desc = rng.normal(size=(32, n)).astype(np.float32)
    desc /= np.linalg.norm(desc, axis=0)
    kpts = rng.uniform(0, 100, size=(n, 2)).astype(np.float32)
    idx = np.array(lines, dtype=np.int64)
    return {
        "keypoints": kpts, "scores": np.ones(n, np.float32), "descriptors": desc,
        "image_size": np.array([100, 100]), "lines": kpts[idx], "orig_lines": kpts[idx],
        "line_scores": np.ones(len(idx), np.float32), "lines_junc_idx": idx, "num_junctions": 6,
    }


def as_hloc_batch(f0, f1):
    data = {}
    for i, f in enumerate((f0, f1)):
        for k, v in f.items():
            data[f"{k}{i}"] = torch.from_numpy(np.asarray(v)).float()[None]
    return data


def test_adapter_returns_the_same_matches_as_the_matcher():
    rng = np.random.default_rng(0)
    f0 = toy_features(rng)
    perm = rng.permutation(30)
    f1 = {k: (v[..., perm] if k == "descriptors" else v) for k, v in f0.items()}
    f1["keypoints"] = f0["keypoints"][perm]
    model = GlueStickLoc({"config": "weightfree"})
    pred = model(as_hloc_batch(f0, f1))
    direct = NNEndpointsMatcher()(f0, f1)
    assert pred["matches0"].shape == (1, 30) and pred["matches0"].dtype == torch.int64
    np.testing.assert_array_equal(pred["matches0"][0].numpy(), direct["matches0"])
    np.testing.assert_array_equal(pred["line_matches0"][0].numpy(), direct["line_matches0"])
    # the permuted copy must match node i of image 1 to its source perm[i] in image 0
    m1 = pred["matches1"][0].numpy()
    assert (m1 == perm).mean() > 0.9
