"""The matching evaluation's tables: ``results.md`` (Markdown) and the JSON form of the results.

:func:`format_markdown` turns the results of :func:`gluestick_loc.evaluation.suite.main`
(``{config: {evaluation: summary}}``) into one section per evaluation; numbers in [0, 1] for
precision / recall / AP / AUC, errors in px or degrees.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from . import rotation, unrelated
from .matching import LENGTH_BINS, OVERLAP_BINS
from .sift_baseline import NAME as SIFT_BASELINE


def _f(x, digits: int = 3) -> str:
    """A number for a table: ``-`` for None / NaN, ``inf``."""
    if x is None or (isinstance(x, float) and np.isnan(x)):
        return "-"
    return f"{x:.{digits}f}" if np.isfinite(x) else "inf"


def format_markdown(results: dict, skipped: dict, meta: dict) -> str:
    """All tables as Markdown (numbers in [0, 1] for precision/recall/AP/AUC, errors in px / deg)."""
    lines = ["# Matching evaluation", ""]
    lines.append(f"Seed {meta['seed']}; total run time {meta['time_s']:.0f} s"
                 f"{' (--quick: smoke-test sizes)' if meta['quick'] else ''}.")
    for name, why in skipped.items():
        lines.append(f"* `{name}`: {why}")
    lines.append("")
    have = {e: [n for n in results if e in results[n]] for e in ("depth", "homography", "rotation")}
    if have["depth"]:
        n0 = results[have["depth"][0]]["depth"]
        lines += ["## 1. Line matching on RGB-D pairs (ETH3D protocol)", "",
                  f"{n0['num_pairs']} synthetic pairs; GT lines (Sec. 3.4) and points (3 px) from depth + pose.", "",
                  "| config | line AP | line P | line R | short AP | medium AP | long AP | small-overlap AP |"
                  " medium-overlap AP | large-overlap AP | point P | point R | time (s) |",
                  "|---|" + "---|" * 12]
        for n in have["depth"]:
            d = results[n]["depth"]
            L = d["lines"]
            lines.append("| " + " | ".join([n, _f(L["all"]["ap"]), _f(L["all"]["precision"]), _f(L["all"]["recall"])]
                                           + [_f(L[f"length/{k}"]["ap"]) for k in LENGTH_BINS]
                                           + [_f(L[f"overlap/{k}"]["ap"]) for k in OVERLAP_BINS]
                                           + [_f(d["points"]["precision"]), _f(d["points"]["recall"]),
                                              _f(d["time_s"], 0)]) + " |")
        n_gt = {k: n0["lines"][f"length/{k}"]["num_gt"] for k in LENGTH_BINS}
        n_ov = {k: n0["lines"][f"overlap/{k}"]["num_pairs"] for k in OVERLAP_BINS}
        lines += ["", f"GT line matches per length bin: {n_gt}; pairs per overlap bin: {n_ov}.", ""]
    if have["homography"]:
        h0 = results[have["homography"][0]]["homography"]
        lines += ["## 2. Homography estimation on warped photos (HPatches protocol)", "",
                  f"{h0['upright']['num_pairs']} upright pairs"
                  + (f", {h0['rotated']['num_pairs']} rotated pairs (90/180/270 deg)" if "rotated" in h0 else "")
                  + "; AUC of the mean corner error; P/R against the exact GT, mean over pairs.", "",
                  "| config | pairs | estimator | AUC@3px | AUC@5px | AUC@10px | median err (px) |",
                  "|---|---|---|---|---|---|---|"]
        for n in have["homography"]:
            for key, r in results[n]["homography"].items():
                label = {"upright": "upright", "rotated": "rotated, rotations=1",
                         "rotated_rot4": "rotated, rotations=4"}[key]
                for v, m in r["variants"].items():
                    lines.append(f"| {n} | {label} | {v} | {_f(m['auc@3'])} | {_f(m['auc@5'])} | {_f(m['auc@10'])}"
                                 f" | {_f(m['median_error'], 2)} |")
        lines += ["", "| config | pairs | point P | point R | line P | line R | line AP | time (s) |",
                  "|---|---|---|---|---|---|---|---|"]
        for n in have["homography"]:
            for key, r in results[n]["homography"].items():
                lines.append(f"| {n} | {key} | {_f(r['points']['precision'])} | {_f(r['points']['recall'])} | "
                             f"{_f(r['lines']['precision'])} | {_f(r['lines']['recall'])} | {_f(r['lines']['ap'])} | "
                             f"{_f(r['time_s'], 0)} |")
        lines.append("")
    if have["rotation"]:
        r0 = results[have["rotation"][0]]["rotation"]
        ths = rotation.AUC_THRESHOLDS
        lines += ["## 3. Pure rotation estimation", "",
                  f"{r0['num_pairs']} rendered pairs (yaw +-[50, 70] deg, pitch +-[0, 30] deg, 80 deg FOV).", "",
                  "| config | features | mean err (deg) | median err (deg) | " + " | ".join(f"AUC@{t:g}" for t in ths)
                  + " |", "|---|---|---|---|" + "---|" * len(ths)]
        for n in have["rotation"]:
            r = results[n]["rotation"]
            for v, m in r["variants"].items():
                lines.append(f"| {n} | {v} | {_f(m['mean_error'], 2)} | {_f(m['median_error'], 2)} | "
                             + " | ".join(_f(m[f"auc@{t:g}"]) for t in ths) + " |")
        lines += ["", "| config | point P | point R | line P | line R | line AP | time (s) |",
                  "|---|---|---|---|---|---|---|"]
        for n in have["rotation"]:
            r = results[n]["rotation"]
            lines.append(f"| {n} | {_f(r['points']['precision'])} | {_f(r['points']['recall'])} | "
                         f"{_f(r['lines']['precision'])} | {_f(r['lines']['recall'])} | {_f(r['lines']['ap'])} | "
                         f"{_f(r['time_s'], 0)} |")
        lines.append("")
    have_u = [n for n in results if "unrelated" in results[n]]
    if have_u:
        u0 = results[have_u[0]]["unrelated"]
        many = unrelated.MANY
        lines += ["## 4. Unrelated pairs (different places: every match is wrong)", "",
                  "Groups: " + ", ".join(f"{g} ({s['num_pairs']})" for g, s in u0["groups"].items())
                  + f"; `all` = every group but `{unrelated.NO_OVERLAP}`.", "",
                  f"| config | group | points / pair | max | pairs >= {many} points | points > 0.5 | points > 0.9 |"
                  f" lines / pair | max | pairs >= {many} lines | lines > 0.5 | lines > 0.9 |",
                  "|---|---|" + "---|" * 10]
        for n in have_u:
            r = results[n]["unrelated"]
            for g, sm in [("all", r["all"])] + list(r["groups"].items()):
                row = [n, g]
                for kind in ("points", "lines"):
                    k = sm[kind]
                    row += [_f(k["mean_per_pair"], 1), str(k["max_per_pair"]), _f(k[f"share_pairs_ge{many}"], 2),
                            str(k["num_above_0.5"]), str(k["num_above_0.9"])]
                lines.append("| " + " | ".join(row) + " |")
        lines += ["", "Score histograms (all groups but the no-overlap one; ten bins over [0, 1]):", ""]
        for n in have_u:
            a = results[n]["unrelated"]["all"]
            lines.append(f"* `{n}`: points {a['points']['score_hist']}, lines {a['lines']['score_hist']}")
        lines.append("")
    have_a = [n for n in results if "abstention" in results[n]]
    if have_a:
        lines += ["## 5. Precision-abstention (upright warped photos vs unrelated pairs)", "",
                  "A match is kept when its score > t. P: precision of the kept homography matches; kept: their "
                  "share; U: false matches per unrelated pair kept at the same t.", ""]
        for kind in ("points", "lines"):
            ths = results[have_a[0]]["abstention"][kind]["threshold"]
            lines += [f"{kind}:", "", "| config | " + " | ".join(f"t={t:g} P / kept / U" for t in ths) + " |",
                      "|---|" + "---|" * len(ths)]
            for n in have_a:
                c = results[n]["abstention"][kind]
                if kind == "lines" and n == SIFT_BASELINE:
                    continue
                lines.append(f"| {n} | " + " | ".join(f"{_f(p, 3)} / {_f(k, 2)} / {_f(u, 1)}" for p, k, u in
                                                      zip(c["precision"], c["kept"], c["unrelated_per_pair"])) + " |")
            lines.append("")
    return "\n".join(lines)


def jsonable(x):
    """``x`` with numpy values, paths and non-finite floats as JSON values (non-finite: their name)."""
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return jsonable(x.tolist())
    if isinstance(x, (np.floating, float)):
        return float(x) if np.isfinite(x) else str(float(x))
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, Path):
        return str(x)
    return x


# ------------------------------------------------------------------------ two-view summary (docs)
def two_view_bundle(runs: list[tuple[str, str, Path]], command: str = "") -> dict:
    """The key two-view figures of matching-evaluation runs, for a docs table: ``runs`` =
    [(setting label, config name, results.json of ``pipelines.matching_eval``)]."""
    import json
    import time

    from .recall_tables import machine

    rows = []
    for label, config, path in runs:
        res = json.loads(Path(path).read_text())["results"][config]
        row: dict = {"setting": label, "config": config}
        if "unrelated" in res:
            u = res["unrelated"]["all"]
            row["unrelated"] = {k: u[k]["mean_per_pair"] for k in ("points", "lines")}
            row["unrelated_pairs_ge15"] = u["points"]["share_pairs_ge15"]
        if "homography" in res:
            h = res["homography"]["upright"]
            row["homography"] = {"auc": [h["variants"]["points"][f"auc@{t}"] for t in (3, 5, 10)],
                                 **{f"auc_{v}": [h["variants"][v][f"auc@{t}"] for t in (3, 5, 10)]
                                    for v in ("keypoints", "keypoints+lines") if v in h["variants"]},
                                 "point_precision": h["points"]["precision"], "point_recall": h["points"]["recall"],
                                 "line_precision": h["lines"]["precision"], "line_recall": h["lines"]["recall"]}
        if "depth" in res:
            row["depth"] = {"line_ap": res["depth"]["lines"]["all"]["ap"],
                            "point_precision": res["depth"]["points"]["precision"]}
        rows.append(row)
    return {"machine": machine(), "date": time.strftime("%Y-%m-%d"), "command": command, "rows": rows}


def two_view_markdown(bundle: dict) -> str:
    """One row per setting: unrelated pairs, upright homographies (held-out photos), RGB-D pairs.
    Homography AUC at 3 / 5 / 10 px from the point matches, and (where the run has them) from the
    matches between detector keypoints, alone and with the line matches (junctions left out)."""
    out = [f"{bundle['date']}: `{bundle['command']}`.", "",
           "| setting | unrelated: points / lines per pair (pairs >= 15 points) | homography AUC@3/5/10 (points) "
           "| AUC@3/5/10 (keypoints) | AUC@3/5/10 (keypoints + lines) | photos: point P / R | photos: line P / R "
           "| RGB-D: line AP / point P |", "|---|---|---|---|---|---|---|---|"]
    for r in bundle["rows"]:
        u = (f"{r['unrelated']['points']:.1f} / {r['unrelated']['lines']:.1f} ({100 * r['unrelated_pairs_ge15']:.0f} %)"
             if "unrelated" in r else "-")
        h = r.get("homography")
        auc = " / ".join(f"{a:.3f}" for a in h["auc"]) if h else "-"
        kp, kl = (" / ".join(f"{a:.3f}" for a in h[f"auc_{v}"]) if h and f"auc_{v}" in h else "-"
                  for v in ("keypoints", "keypoints+lines"))
        pp = f"{h['point_precision']:.3f} / {h['point_recall']:.3f}" if h else "-"
        lp = f"{h['line_precision']:.3f} / {h['line_recall']:.3f}" if h else "-"
        d = r.get("depth")
        dd = f"{d['line_ap']:.3f} / {d['point_precision']:.3f}" if d else "-"
        out.append(f"| {r['setting']} | {u} | {auc} | {kp} | {kl} | {pp} | {lp} | {dd} |")
    return "\n".join(out) + "\n"


def main(argv: list[str] | None = None) -> int:
    """``python -m gluestick_loc.evaluation.tables --run "LABEL=CONFIG=results.json" ... --json OUT``:
    the two-view bundle of matching-evaluation runs (:func:`two_view_bundle`), its table printed."""
    import argparse
    import json

    from ..utils.fs import atomic_write_text

    p = argparse.ArgumentParser(description=main.__doc__)
    p.add_argument("--run", action="append", required=True, metavar="LABEL=CONFIG=RESULTS_JSON")
    p.add_argument("--json", type=Path, required=True)
    p.add_argument("--command", default="")
    a = p.parse_args(argv)
    runs = []
    for item in a.run:
        parts = item.split("=", 2)
        if len(parts) != 3:
            raise SystemExit(f"--run {item!r} must be LABEL=CONFIG=RESULTS_JSON")
        runs.append((parts[0], parts[1], Path(parts[2])))
    bundle = two_view_bundle(runs, a.command)
    atomic_write_text(a.json, json.dumps(jsonable(bundle), indent=1) + "\n")
    print(two_view_markdown(bundle))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
