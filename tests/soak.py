"""Crash-safety soak: many kills at chosen file operations, each followed by an undisturbed rerun
that must end with the reference run's pairs, results and logs (byte-identical).

    python -m tests.soak [--kills 50] [--seed 0] [--work DIR]

Each case picks a file kind, a mode (torn write, kill before / after a rename, kill before a
removal, disk full on that file) and an occurrence, restarts from a copy of the reference run
without the outputs of a random stage, runs the 7-Scenes pipeline on a small synthetic scene
until the fault, reruns it, and compares. A tenth of the cases also change the extractor
settings between the runs (the reference then is a fresh run with those settings), and a tenth
replace the dataset between the runs (same layout and names, other images, depth and poses; the
reference then is a fresh run on the new dataset). Prints one
line per case and a summary; exits 1 when any rerun failed or differed. Minutes, not seconds:
not part of ``make test``.
"""

from __future__ import annotations

import argparse
import random
import shutil
import sys
import tempfile
import time
from pathlib import Path

from gluestick_loc.datasets import synthetic
from tests.test_crash_safety import CHANGED, STAGE_OUTPUTS, assert_same, run_pipeline, start_from

TORN = ["*/pairs.txt", "*.provenance.json", "*/logs.jsonl", "*/results.txt", "*/metrics.json", "*/lift_stats.json",
        "*/timing.json", "*/config.yaml", "*/summary.md", "*/summary.json"]
RENAMED = ["*.parts/part-*.h5", "*/features.h5", "*/matches.h5", "*/lifted.h5", "*/global-descriptors.h5",
           "*/results.txt", "*/pairs.txt", "*.provenance.json", "*/logs.jsonl"]
REMOVED = ["*/features.h5", "*/matches.h5", "*/lifted.h5", "*.provenance.json", "*/logs.jsonl"]


# The last stage a run may start from and still write a file of the kind (others: any stage).
LAST_STAGE = {"*/pairs.txt": "pairs", "*/global-descriptors.h5": "pairs", "*/features.h5": "extract",
              "*/matches.h5": "match", "*/lifted.h5": "lift", "*/lift_stats.json": "lift"}


def cases(rng: random.Random, n: int):
    stages = list(STAGE_OUTPUTS)
    for _ in range(n):
        mode = rng.choice(["kill"] * 4 + ["kill-before-rename"] * 2 + ["kill-after-rename"] * 2
                          + ["kill-before-unlink", "enospc"])
        kind = rng.choice({"kill": TORN, "enospc": TORN, "kill-before-unlink": REMOVED}.get(mode, RENAMED))
        last = stages.index(LAST_STAGE.get(kind, stages[-1]))
        draw = rng.random()
        yield kind, mode, rng.randint(1, 2), rng.choice(stages[: last + 1]), draw < 0.1, 0.1 <= draw < 0.2


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--kills", type=int, default=50)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--work", type=Path, help="folder for the runs (default: a temporary one, removed after)")
    a = p.parse_args(argv)
    work = Path(a.work or tempfile.mkdtemp(prefix="soak-"))
    data, data2 = work / "data", work / "data2"  # data2: the replacement dataset (seed 2)
    for seed, root in ((0, data), (2, data2)):
        if not root.exists():
            synthetic.generate("7scenes", "room", root, seed=seed, num_db=8, num_query=3, scale=0.5)
    refs = {}
    for name, root, extra in (("ref", data, ()), ("ref_changed", data, CHANGED), ("ref_replaced", data2, ())):
        refs[name] = work / name
        if not refs[name].exists():
            proc = run_pipeline(root, refs[name], *extra)
            if proc.returncode:
                print(proc.stderr[-3000:])
                return 1
    fired = failed = 0
    t0 = time.time()
    for i, (kind, mode, at, stage, changed, replaced) in enumerate(cases(random.Random(a.seed), a.kills)):
        out = work / f"case{i:03d}"
        shutil.rmtree(out, ignore_errors=True)
        start_from(refs["ref"], out, stage)
        extra = CHANGED if changed else ()
        first = run_pipeline(data, out, *extra, fault=["--kind", kind, "--at", str(at), "--mode", mode])
        fired += first.returncode != 0
        rerun = run_pipeline(data2 if replaced else data, out, *extra)
        want = refs["ref_replaced" if replaced else "ref_changed" if changed else "ref"]
        try:
            assert rerun.returncode == 0, rerun.stderr[-2000:]
            assert_same(out, want)
            verdict = "ok"
            shutil.rmtree(out)
        except AssertionError as err:
            failed += 1
            verdict = f"FAILED: {str(err).splitlines()[0]} (kept in {out})"
        print(f"{i:3d} {mode:19s} {kind:26s} at={at} from={stage:8s} changed={int(changed)} "
              f"replaced={int(replaced)} first_exit={first.returncode:3d} {verdict}", flush=True)
    print(f"{a.kills} cases, {fired} faults fired, {failed} failed, {time.time() - t0:.0f} s")
    if not a.work and not failed:
        shutil.rmtree(work, ignore_errors=True)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
