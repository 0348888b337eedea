"""Mixed precision for the matchers: does a device run bfloat16 natively, and what a conf's
``mixed_precision`` (or the trainer's ``autocast``) resolves to on it.

Without native bf16 (a CPU lacking AMX / AVX512-BF16) bf16 is emulated and slower than fp32, so
"bf16" is refused there and "auto" falls back to fp32.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import torch

logger = logging.getLogger(__name__)


def native_bf16(device: str | torch.device = "cpu") -> tuple[bool, str]:
    """Whether ``device`` runs bfloat16 matrix products natively, and what says so.

    CPU: AMX-BF16 or AVX512-BF16 (torch's CPU capability probes, else /proc/cpuinfo flags);
    without them bf16 is emulated and slower than fp32. CUDA: ``torch.cuda.is_bf16_supported``.
    """
    device = torch.device(device)
    if device.type == "cuda":
        ok = torch.cuda.is_bf16_supported()
        return ok, f"CUDA device {'supports' if ok else 'does not support'} bf16"
    if device.type != "cpu":
        return False, f"no bf16 probe for device type {device.type!r}"
    try:
        amx, avx = torch.cpu._is_amx_tile_supported(), torch.cpu._is_avx512_bf16_supported()
    except AttributeError:  # older torch: the kernel's CPU flags
        try:
            flags = set(Path("/proc/cpuinfo").read_text().split())
        except OSError:
            flags = set()
        amx, avx = "amx_bf16" in flags, "avx512_bf16" in flags
    found = [name for name, ok in (("AMX", amx), ("AVX512-BF16", avx)) if ok]
    return bool(found), ("CPU has " + " and ".join(found)) if found else "CPU has neither AMX nor AVX512-BF16"


def resolve_mixed_precision(value: Any, device: str | torch.device = "cpu", key: str = "mixed_precision",
                            bf16: str = "bf16") -> str | None:
    """The conf's ``mixed_precision`` -> None (fp32) or "bf16" for ``device``; logs the choice
    of "auto". Raises ValueError for an unknown value or "bf16" on a device without native bf16.
    ``key`` and ``bf16`` name the option and its bf16 value in messages (the trainer's
    ``autocast: bfloat16`` goes through here too)."""
    if value not in (None, bf16, "auto"):
        raise ValueError(f"{key} must be one of null, '{bf16}', 'auto'; got {value!r}")
    if value is None:
        return None
    ok, why = native_bf16(device)
    if value == bf16 and not ok:
        raise ValueError(f"{key}: {bf16} needs native bfloat16 and this device has none ({why}); "
                         f"use 'auto' ({bf16} only where native) or null (fp32)")
    if value == "auto":
        logger.info("%s auto: %s (%s)", key, "bf16" if ok else "fp32", why)
    return "bf16" if ok else None
