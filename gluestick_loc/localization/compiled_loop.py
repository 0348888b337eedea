"""The compiled inner loop of the hybrid RANSAC (optional C++ extension ``_ransac_core``).

``_ransac_core.run`` does what the sequential Python loop of
:func:`~gluestick_loc.localization.hybrid_ransac.estimate_pose` does per iteration -- solver
choice, sampling, one of PoseLib's minimal solvers, cheirality, truncated MSAC scoring -- and
returns to Python only when a sample beats the best cost (with the solver that drew it; local
optimisation and the new inlier ratios stay in Python) or the loop ends. The solvers are
PoseLib's own functions, looked up in the ``poselib`` extension module, so both loops solve with
identical code; the random draws are the extension's own (xoshiro256**), so the two loops visit
different samples.

The extension is built by ``pip install`` where a C++ compiler is present (``setup.py``,
``optional=True``). Where it is missing, or PoseLib's binary does not match what the extension
expects (checked here against PoseLib's Python binding, bit for bit), :func:`load` returns None
and says why once; ``backend: auto`` then runs the Python loop.
"""

from __future__ import annotations

import importlib
import logging
from functools import lru_cache
from types import ModuleType

import numpy as np
import poselib

from .solvers import SOLVER_SPECS, SolverInputs, seed_c_rand, solve_minimal

logger = logging.getLogger(__name__)

BACKENDS = ("auto", "compiled", "python")
_SOLVER_NAMES = tuple(SOLVER_SPECS)  # the extension's solver index -> name

# Status codes of _ransac_core.run.
FOUND, STOPPED, BUDGET_SPENT, NO_SOLVER = 0, 1, 2, 3
# Length of run()'s out buffer: R (9), t (3), cost, index of the solver that drew the sample.
OUT_SIZE = 14


@lru_cache(maxsize=1)
def _load() -> tuple[ModuleType | None, str]:
    """Import, bind and check the extension once per process; warns once where it cannot."""
    try:
        core = importlib.import_module(f"{__package__}._ransac_core")
        why = ""
    except ImportError as e:
        core, why = None, f"the extension is not built ({e}); `pip install` with a C++ compiler builds it"
    if core is not None and getattr(core, "OUT_SIZE", None) != OUT_SIZE:
        core, why = None, (f"the extension {core.__file__} was built from an older source; rebuild it "
                           "(`python setup.py build_ext --inplace`, or `pip install` again)")
    if core is not None:
        try:
            core.bind(poselib._core.__file__)
            _self_check(core)
        except (ImportError, AttributeError, RuntimeError, ValueError) as e:
            core, why = None, str(e)
    if core is None:
        logger.warning("hybrid RANSAC: compiled loop unavailable, using the Python loop: %s", why)
    return core, why


def load() -> ModuleType | None:
    """The bound extension module, or None (the log says why, once)."""
    return _load()[0]


def unavailable_reason() -> str:
    """Why :func:`load` returns None ('' when it does not)."""
    return _load()[1]


def pack(inputs: SolverInputs, xn: np.ndarray, ln: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-query tables in the extension's row layout.

    points (N,8): bearing, world point, normalised observation;
    lines (M,16): homogeneous 2D line, world endpoints A and B, unit direction, normalised
    observed endpoints q1, q2.
    """
    P = np.concatenate([inputs.bearings, inputs.points3d, xn], axis=1)
    L = np.concatenate(
        [inputs.lines2d_h, inputs.lines3d[:, 0], inputs.lines3d[:, 1], inputs.line_V, ln.reshape(-1, 4)], axis=1
    )
    return np.ascontiguousarray(P, dtype=np.float64), np.ascontiguousarray(L, dtype=np.float64)


def rng_state(seed: int) -> np.ndarray:
    """xoshiro256** state (4,) int64 from a seed, by splitmix64 (as its authors recommend)."""
    mask = (1 << 64) - 1
    x = int(seed) & mask
    out = []
    for _ in range(4):
        x = (x + 0x9E3779B97F4A7C15) & mask
        z = x
        z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & mask
        z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & mask
        out.append(z ^ (z >> 31))
    return np.array(out, dtype=np.uint64).view(np.int64)


class Loop:
    """One query's compiled sampling loop; state (RNG, counts, iterations) persists across runs.

    Args:
        core: the module :func:`load` returned.
        inputs, xn (N,2), ln (M,2,2): the query's solver inputs and normalised observations.
        focal: (fx, fy) px; msac: thresholds (px) and weights; solvers: the enabled names.
        log_priors: log C(n_p, k_p) C(n_l, k_l) per enabled solver; log_fail: log(1 - success_prob).
        min_iterations, max_iterations, joint (stopping rule), seed.
    """

    def __init__(self, core: ModuleType, inputs: SolverInputs, xn: np.ndarray, ln: np.ndarray,
                 focal: tuple[float, float], msac, solvers: list[str], log_priors: dict[str, float],
                 log_fail: float, min_iterations: int, max_iterations: int, joint: bool, seed: int):
        self.core = core
        self.P, self.L = pack(inputs, xn, ln)
        n_p, n_l = len(self.P), len(self.L)
        tp2, tl2 = msac.point_threshold**2, msac.line_threshold**2
        mask = sum(1 << i for i, name in enumerate(SOLVER_SPECS) if name in solvers)
        points_first = msac.point_weight * n_p * tp2 >= msac.line_weight * n_l * tl2  # prunes more
        self.iparams = np.array([mask, min_iterations, max_iterations, joint, points_first], dtype=np.int64)
        self.fixed = [focal[0], focal[1], tp2, tl2, msac.point_weight, msac.line_weight]
        self.tail = [log_fail, *(log_priors.get(name, 0.0) for name in SOLVER_SPECS)]
        self.state = np.zeros(9, dtype=np.int64)  # iterations, counts (4), xoshiro state (4)
        self.state[5:] = rng_state(seed)
        self.out = np.empty(OUT_SIZE)

    @property
    def iterations(self) -> int:
        return int(self.state[0])

    @property
    def counts(self) -> dict[str, int]:
        return dict(zip(SOLVER_SPECS, self.state[1:5].tolist()))

    def run(self, ratio_p: float, ratio_l: float, best_cost: float) -> tuple[bool, np.ndarray, np.ndarray, str]:
        """Sample until a hypothesis beats ``best_cost`` (True, R (1,3,3), t (1,3), the name of
        the solver that drew it) or the loop ends: stopping rule, iteration budget, or no solver
        able to draw (False, ..., '')."""
        fparams = np.array([*self.fixed, ratio_p, ratio_l, best_cost, *self.tail])
        status = self.core.run(self.P, len(self.P), self.L, len(self.L), fparams, self.iparams, self.state, self.out)
        found = status == FOUND
        solver = _SOLVER_NAMES[int(self.out[13])] if found else ""
        return found, self.out[:9].reshape(1, 3, 3).copy(), self.out[9:12].reshape(1, 3).copy(), solver


def solve(core: ModuleType, s: int, P: np.ndarray, L: np.ndarray, ip: np.ndarray, il: np.ndarray):
    """The extension's solver call for solver index s (order of SOLVER_SPECS): R (H,3,3), t (H,3)."""
    Rt = np.frombuffer(
        core.solve(s, P, len(P), L, len(L), np.ascontiguousarray(ip, np.int64), np.ascontiguousarray(il, np.int64)),
        dtype=np.float64,
    ).reshape(-1, 12)
    return Rt[:, :9].reshape(-1, 3, 3), Rt[:, 9:]


def _self_check(core: ModuleType) -> None:
    """Every solver through the extension gives PoseLib's Python binding's poses, bit for bit, on
    a fixed, exactly consistent sample (a layout mismatch would give garbage or crash here)."""
    rng = np.random.default_rng(12345)
    X = rng.uniform(-1, 1, (3, 3)) + [0, 0, 5]
    A = rng.uniform(-1, 1, (3, 3)) + [0, 0, 5]
    B = A + rng.uniform(-1, 1, (3, 3))
    x = X / np.linalg.norm(X, axis=1, keepdims=True)
    l = np.cross(A, B)
    l /= np.linalg.norm(l, axis=1, keepdims=True)
    V = (B - A) / np.linalg.norm(B - A, axis=1, keepdims=True)
    xn, q = X[:, :2] / X[:, 2:], np.concatenate([A[:, :2] / A[:, 2:], B[:, :2] / B[:, 2:]], axis=1)
    inputs = SolverInputs(bearings=x, points3d=X, lines2d_h=l, lines3d=np.stack([A, B], 1), line_X=A, line_V=V)
    P, L = pack(inputs, xn, q)
    for s, (name, spec) in enumerate(SOLVER_SPECS.items()):
        ip, il = np.arange(spec.num_points), np.arange(spec.num_lines)
        seed_c_rand(1)
        R_ref, t_ref = solve_minimal(name, inputs, ip, il)
        seed_c_rand(1)
        R, t = solve(core, s, P, L, ip, il)
        if R.shape != R_ref.shape or not (np.array_equal(R, R_ref) and np.array_equal(t, t_ref)):
            raise RuntimeError(
                f"PoseLib {getattr(poselib, '__version__', '?')}'s {name} called from the extension "
                "does not reproduce its Python binding (binary layout differs)"
            )
        if not len(R):
            raise RuntimeError(f"self-check sample gave no {name} solution")
