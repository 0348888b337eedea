"""GlueStick checkpoint I/O: read either on-disk layout into a state dict, check it fits a model.

Checkpoints are read with ``torch.load(weights_only=True)``; full unpickling only on request
(``allow_pickle``), for trusted files.
"""

from __future__ import annotations

import pickle
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn


def load_checkpoint(path: str | Path, allow_pickle: bool = False) -> dict[str, Tensor]:
    """Read a GlueStick checkpoint and return the matcher's state dict.

    Accepts the two layouts the reference loader accepts:
    * ``{'model': {..., 'matcher.<key>': tensor, ...}, ...}`` (training checkpoint, e.g.
      ``checkpoint_GlueStick_MD.tar``): keep the entries whose key contains ``'matcher.'`` and
      remove every ``'matcher.'`` and ``'module.'`` (DataParallel) from their keys;
    * anything else: the loaded object itself is the state dict.

    The file is read with ``weights_only=True``; ``allow_pickle=True`` permits full unpickling,
    which can run arbitrary code: only for files you trust.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"GlueStick checkpoint not found: {path}")
    try:
        obj = torch.load(path, map_location="cpu", weights_only=not allow_pickle)
    except pickle.UnpicklingError as err:
        if allow_pickle:
            raise ValueError(f"{path} is not a readable torch checkpoint: {err}") from err
        raise ValueError(
            f"{path} could not be loaded with torch.load(weights_only=True): it contains objects "
            f"other than tensors and plain containers (e.g. a config or optimizer state), or it is "
            f"not a torch file. If you trust this file, run the command with --allow-pickle (or call "
            f"load_checkpoint(..., allow_pickle=True)) to unpickle it fully. Original error: {str(err)[:300]}"
        ) from err
    except (EOFError, RuntimeError, OSError) as err:  # empty, truncated or not a torch file
        reason = "empty file" if path.stat().st_size == 0 else str(err).split(". ")[0]
        raise ValueError(f"{path} is not a readable torch checkpoint (truncated or corrupt?): {reason}") from None
    if isinstance(obj, dict) and "model" in obj:
        model = obj["model"]
        if not isinstance(model, dict):
            raise ValueError(f"{path}: 'model' entry is a {type(model).__name__}, not a state dict")
        state = {k.replace("matcher.", ""): v for k, v in model.items() if "matcher." in k}
        state = {k.replace("module.", ""): v for k, v in state.items()}
    elif isinstance(obj, dict):
        state = obj
    else:
        raise ValueError(f"{path} holds a {type(obj).__name__}, not a state dict")
    return state


def check_state_dict(model: nn.Module, state: dict[str, Any], source: str = "state dict") -> None:
    """Raise ValueError if ``state`` does not fit ``model`` exactly (keys and shapes)."""
    expected = model.state_dict()
    missing = [k for k in expected if k not in state]
    unexpected = [k for k in state if k not in expected]
    mismatched = [
        f"{k}: checkpoint {tuple(v.shape)} vs model {tuple(expected[k].shape)}"
        for k, v in state.items()
        if k in expected and (not isinstance(v, Tensor) or v.shape != expected[k].shape)
    ]
    if not (missing or unexpected or mismatched):
        return
    lines = [f"{source} does not fit the configured GlueStick model."]
    for title, items in (("missing keys", missing), ("unexpected keys", unexpected),
                         ("shape mismatches", mismatched)):
        if items:
            more = f" (+{len(items) - 10} more)" if len(items) > 10 else ""
            lines.append(f"  {len(items)} {title}: {', '.join(items[:10])}{more}")
    hint = ""
    if isinstance(state.get("final_proj.weight"), Tensor):
        n_layers = len({k.split(".")[2] for k in state if k.startswith("gnn.layers.")})
        hint = (f" The checkpoint looks like descriptor_dim={state['final_proj.weight'].shape[0]} "
                f"with {n_layers} GNN layers.")
    if any(k.startswith("input_proj.") for k in missing + unexpected):
        hint += (" The checkpoint " + ("has" if "input_proj.weight" in state else "has no")
                 + " input projection: set input_projection accordingly.")
    lines.append(
        "  Is the config right for these weights (descriptor_dim, input_dim, input_projection, "
        "keypoint_encoder, GNN_layers)? Is this a GlueStick matcher checkpoint at all?" + hint
    )
    raise ValueError("\n".join(lines))
