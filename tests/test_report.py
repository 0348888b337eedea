"""The HTML report of a localization run: built from a real run of the synthetic stairs scene,
read back from its embedded data, and opened in headless Chromium when it is installed."""

import dataclasses
import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest

from gluestick_loc import report
from gluestick_loc.report import browser
from gluestick_loc.config import load_config
from gluestick_loc.datasets import synthetic
from gluestick_loc.stages import lift as lift_db
from gluestick_loc.stages.localize import finish, retrieved_of
from gluestick_loc.datasets.scene import sevenscenes_scene
from gluestick_loc.localization.solvers import SOLVER_SPECS
from gluestick_loc.pipeline import run_scene
from gluestick_loc.utils.fs import read_journal, write_jsonl

OVERRIDES = ["retrieval.num_pairs=4", "localization.num_db=4", "figures.num_queries=1"]


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    data = tmp_path_factory.mktemp("data")
    synthetic.generate("7scenes", "stairs", data, seed=0, num_db=12, num_query=4, scale=0.5)
    return sevenscenes_scene(data, "stairs")


@pytest.fixture(scope="module")
def run(scene, tmp_path_factory) -> Path:
    """A finished run of the config's variants (points+lines, points only, pycolmap points only)."""
    out = tmp_path_factory.mktemp("out") / "stairs"
    run_scene(scene, load_config("localization/sevenscenes", OVERRIDES, kind="localization"), out)
    return out


def copy_run(run: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "stairs"
    shutil.copytree(run, dst, ignore=shutil.ignore_patterns("report.html"))
    return dst


def embedded(html_path: Path) -> dict:
    """The data a report page draws (its JSON script)."""
    text = html_path.read_text()
    m = re.search(r'<script id="data" type="application/json">(.*?)</script>', text, re.S)
    return json.loads(m.group(1).replace("<\\/", "</"))


def test_report_shows_every_query_with_its_errors_inliers_and_figures(run, scene):
    path = report.write_report(run)
    d = embedded(path)
    assert path.stat().st_size < 20e6
    assert list(d["variants"]) == ["points_lines", "points", "points_colmap"]  # the config's order
    metrics = json.loads((run / "points_lines" / "metrics.json").read_text())
    logs = {e["name"]: e for e in read_journal(run / "points_lines" / "logs.jsonl")}
    rows = d["variants"]["points_lines"]["rows"]
    assert [r["name"] for r in rows] == scene.query_names
    assert d["variants"]["points_lines"]["summary"]["recall"] == metrics["recall"]
    for r in rows:
        e = logs[r["name"]]
        assert (r["inliers_points"], r["inliers_lines"], r["iterations"]) == (
            e["num_inliers_points"], e["num_inliers_lines"], e["iterations"])
        t, rot = metrics["per_query"][r["name"]]
        assert r["t_err"] == t and r["r_err"] == rot
        assert r["status"] == ("localized" if e["success"] else e["reason"])
        assert r["solver"] == e["solver"] and (e["solver"] in SOLVER_SPECS or not e["success"])
        assert [x[0] for x in r["db"]] == list(e["db_counts"])
        figs = d["figures"]["points_lines"][r["name"]]
        # its reprojection (the run's PNG or drawn from its logs), else the photo
        assert d["images"][figs["reproj"]].startswith("data:image/jpeg;base64,")
        if any(p + l for p, l in e["db_counts"].values()):
            assert d["images"][figs["match"]].startswith("data:image/jpeg;base64,")
            assert figs["match_note"].startswith("with ")
    # the 3D view: the lifted map, the database cameras and every query's ground truth
    with h5py.File(run / "lifted.h5") as h:
        n_points = sum(int(h[n]["points_valid"][()].sum()) for n in scene.db_names)
    assert d["map"]["num_points"] == d["map"]["shown_points"] == n_points > 0
    assert len(np.frombuffer(__import__("base64").b64decode(d["map"]["px"]), np.float32)) == n_points
    assert sorted(d["db_cameras"]) == sorted(scene.db_names)
    assert set(d["gt"]) == set(scene.query_names)


def test_reprojection_is_drawn_from_the_logs_where_the_run_drew_none(run, tmp_path):
    out = copy_run(run, tmp_path)
    drawn = {p.name for p in (out / "points_lines" / "figures").glob("*.png")}
    shutil.rmtree(out / "points_lines" / "figures")
    d = embedded(report.write_report(out))
    localized = [r for r in d["variants"]["points_lines"]["rows"] if r["success"]]
    assert localized and drawn
    for r in localized:
        f = d["figures"]["points_lines"][r["name"]]
        assert f["reproj_note"] == "drawn from the run's logs" and d["images"][f["reproj"]]


def test_interrupted_run_lists_the_missing_queries(run, scene, tmp_path):
    out = copy_run(run, tmp_path)
    v = out / "points_lines"
    write_jsonl(v / "logs.jsonl", read_journal(v / "logs.jsonl")[:2])  # stopped after two queries
    (v / "metrics.json").unlink()
    (v / "results.txt").unlink()
    d = embedded(report.write_report(out))
    rows = d["variants"]["points_lines"]["rows"]
    assert len(rows) == len(scene.query_names) == 4  # never fewer rows than the run has queries
    assert [r["in_log"] for r in rows] == [True, True, False, False]
    assert rows[3]["status"] == "not localized by this run (missing from logs.jsonl)"
    notes = " ".join(d["notes"])
    assert "2 of 4 queries are missing from logs.jsonl" in notes and "metrics.json is missing" in notes


def test_scene_without_ground_truth_shows_estimates_only(run, scene, tmp_path):
    out = copy_run(run, tmp_path)
    blind = dataclasses.replace(scene, gt=None)
    report.write_scene_info(blind, out)
    for v in ("points_lines", "points_colmap"):  # what the localization stage writes without ground truth
        logs = {e["name"]: e for e in read_journal(out / v / "logs.jsonl")}
        finish(blind, out / v, logs, retrieved_of(out / "pairs.txt"))
    d = embedded(report.write_report(out))
    assert d["gt"] == {} and "the scene has no ground truth: estimates only, no errors or recalls" in d["notes"]
    rows = d["variants"]["points_lines"]["rows"]
    assert len(rows) == 4 and not any(r.get("evaluated") for r in rows)
    assert any("pose" in r for r in rows)  # the estimates are still drawn


def older_version(run: Path, tmp_path: Path) -> Path:
    """A copy of the run as an older version wrote it: no scene.json, no winning solver logged."""
    out = copy_run(run, tmp_path)
    (out / "scene.json").unlink()
    for v in ("points_lines", "points_colmap"):
        entries = read_journal(out / v / "logs.jsonl")
        write_jsonl(out / v / "logs.jsonl", [{k: x for k, x in e.items() if k != "solver"} for e in entries])
    return out


def test_run_of_an_older_version_without_scene_json(run, scene, tmp_path):
    out = older_version(run, tmp_path)
    d = embedded(report.write_report(out))
    assert any(n.startswith("scene.json is missing (a run of an older version)") for n in d["notes"])
    assert "points+lines (hybrid RANSAC): logs.jsonl does not name the solver that won for 4 queries (a run of an " \
           "older version): their solver column shows —" in d["notes"]
    assert all(r["solver"] is None for r in d["variants"]["points_lines"]["rows"])
    assert [r["name"] for r in d["variants"]["points_lines"]["rows"]] == scene.query_names
    assert d["db_cameras"] == {} and d["gt"] == {}


def test_folder_without_results_is_one_line(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "gluestick_loc.report", str(tmp_path)], capture_output=True, text=True)
    assert proc.returncode == 2
    assert proc.stderr.strip().count("\n") == 0 and f"No localization run in {tmp_path}" in proc.stderr


def test_run_stopped_before_localizing_says_so(run, tmp_path):
    out = tmp_path / "stairs"
    out.mkdir()
    shutil.copy(run / "scene.json", out)
    shutil.copy(run / "config.yaml", out)
    d = embedded(report.main(tmp_path)[0])
    assert d["variants"] == {} and any(n.startswith("no variant folder with results") for n in d["notes"])
    assert "lifted.h5 is missing: no 3D map" in d["notes"]


def test_batch_folder_gets_an_index_linking_each_scene(run, tmp_path):
    copy_run(run, tmp_path / "a")
    copy_run(run, tmp_path / "b")
    written = report.main(tmp_path)
    assert [p.relative_to(tmp_path).as_posix() for p in written] == ["a/stairs/report.html", "b/stairs/report.html",
                                                                     "index.html"]
    index = (tmp_path / "index.html").read_text()
    assert 'href="a/stairs/report.html"' in index and 'href="b/stairs/report.html"' in index


def big_lifted_map(scene, path: Path, copies: int = 3) -> tuple[int, int]:
    """A lifted.h5 of millions of points: every pixel of every database image lifted by the
    real lifting code (and a grid of short segments), ``copies`` times under other names."""
    points = lines = 0
    with h5py.File(path, "w") as h:
        for name in scene.db_names:
            geo = scene.db_geometry(name)
            H, W = geo["depth"].shape
            v, u = np.mgrid[0:H, 0:W]
            kp = np.stack([u.ravel(), v.ravel()], 1).astype(np.float32)
            a = np.stack(np.meshgrid(np.arange(4, W - 24, 8), np.arange(4, H - 4, 4)), -1).reshape(-1, 2)
            segs = np.stack([a, a + [16, 0]], 1).astype(np.float32)
            entry = lift_db.lift_image({"image_size": np.array([W, H]), "keypoints": kp, "orig_lines": segs}, geo)
            for c in range(copies):
                g = h.create_group(f"copy{c}/{name}")
                for k, val in entry.items():
                    g.create_dataset(k, data=val)
            points += copies * int(entry["points_valid"].sum())
            lines += copies * int(entry["lines_valid"].sum())
    return points, lines


def test_huge_map_is_subsampled_with_a_note_and_the_page_stays_within_its_limit(run, scene, tmp_path):
    out = copy_run(run, tmp_path)
    points, lines = big_lifted_map(scene, out / "lifted.h5")
    assert points > 2_000_000 and lines > report.MAX_LINES
    d = embedded(report.write_report(out))
    m = d["map"]
    assert (m["num_points"], m["num_lines"]) == (points, lines)
    assert (m["shown_points"], m["shown_lines"]) == (report.MAX_POINTS, report.MAX_LINES)
    assert f"{report.MAX_POINTS:,} of {points:,} points" in " ".join(d["notes"])
    assert (out / "report.html").stat().st_size <= 20e6
    small = embedded(report.write_report(out, max_mb=7.0))  # a tighter limit: a smaller map
    assert (out / "report.html").stat().st_size <= 7e6
    assert small["map"]["shown_points"] < report.MAX_POINTS and small["map"]["shown_lines"] < report.MAX_LINES


def test_figures_stop_at_their_budget_and_say_how_many_were_left_out(run, scene):
    from gluestick_loc.report.figures import query_figures

    variants = report.load_scene(run)["variants"]
    cams = json.loads((run / "scene.json").read_text())["cameras"]
    full, images, note = query_figures(run, variants, scene.image_root, cams, budget=10**8)
    rows = len(variants) * len(scene.query_names)  # every row of every variant gets its figures
    assert note == "" and sum(len(v) for v in full.values()) == rows
    assert len(images) < 2 * rows  # the variants share the photos of the failed queries and most match figures
    first = full["points_lines"][scene.query_names[0]]
    budget = len(images[first["reproj"]]) + len(images[first["match"]]) // 2  # room for a row and a half
    part, kept_images, note = query_figures(run, variants, scene.image_root, cams, budget=budget)
    kept = sum(len(v) for v in part.values())
    assert 1 <= kept < rows
    assert note == f"figures of {rows - kept} of {rows} query rows left out to stay within the report's size"
    # they shrank to fit more rows, and stopped once the budget was spent (by at most the last row)
    assert max(map(len, kept_images)) < max(map(len, images))
    assert sum(map(len, kept_images)) < budget + max(map(len, kept_images)) * 2


# ------------------------------------------------------------------------------ in a browser


def open_in_chromium(html: Path, out: Path, fragment: str = "", screenshot: bool = True
                     ) -> tuple[str, np.ndarray | None]:
    """(DOM after the scripts ran, BGR screenshot 1400x1600 or None) of a page opened from disk."""
    exe = browser.chromium_executable()
    if exe is None:
        pytest.skip("Chromium is not installed (Debian: apt-get install chromium): the report is not opened in a "
                    "browser")
    dom = browser.open_page(html, fragment, exe).dom
    if not screenshot:
        return dom, None
    image = cv2.imread(str(browser.screenshot(html, out / "screenshot.png", fragment, exe)))
    assert image is not None, f"Chromium wrote no screenshot of {html}"
    return dom, image


def test_demo_report_renders_in_chromium(run, scene, tmp_path):
    path = report.write_report(run)
    first = scene.query_names[0]
    dom, shot = open_in_chromium(path, tmp_path, "#q=" + first)
    body = re.search(r"<body([^>]*)>", dom).group(1)
    errors = js_errors(dom)
    assert errors == "", errors
    table = re.search(r'<table id="queries">.*?</table>', dom, re.S).group(0)
    rows = re.findall(r'<tr data-q="([^"]*)"', table)
    assert sorted(rows) == sorted(scene.query_names)  # one row per query
    assert f"<b>{first}</b>" in dom and 'src="data:image/jpeg;base64,' in dom  # the selected query's figures
    # once parsed, the embedded data and plotly.js leave the document (the page keeps what it drew)
    assert 'id="data"' not in dom and 'id="plotly-js"' not in dom and len(dom) < path.stat().st_size / 2
    # the solver that won, named in every localized row of points+lines (the variant shown first)
    localized = [cells for cls, cells in re.findall(r'<tr data-q="[^"]*" class="(ok|fail)[^"]*">(.*?)</tr>', table)
                 if cls == "ok"]
    assert localized and all(re.search(r'<td class="l">(p3p|p2p1l|p1p2l|p3l)</td>', c) for c in localized)
    # the 3D view is drawn (WebGL, as software rendering gives it here): the map's points and the
    # cameras (blue) in the part of the view without legend or buttons
    assert 'data-webgl="1"' in body, "Chromium gave the page no WebGL context"
    x, y, w, h = (int(v) for v in re.search(r'data-view3d="([^"]*)"', body).group(1).split(","))
    view = shot[y + h // 10: y + h, x + int(0.35 * w): x + w].astype(int)
    blue = (view[..., 0] > view[..., 2] + 30).sum()
    assert blue > 200, f"the 3D view looks blank ({blue} blue pixels)"


def js_errors(dom: str) -> str:
    assert "data-ready-ms" in re.search(r"<body([^>]*)>", dom).group(1), "the page's script did not run to its end"
    return re.search(r'id="js-errors"[^>]*>(.*?)</div>', dom, re.S).group(1)


def test_reports_of_incomplete_runs_render_without_errors(run, tmp_path):
    interrupted = copy_run(run, tmp_path / "interrupted")
    v = interrupted / "points_lines"
    write_jsonl(v / "logs.jsonl", read_journal(v / "logs.jsonl")[:1])
    (v / "metrics.json").unlink()
    older = older_version(run, tmp_path / "older")
    empty = tmp_path / "empty" / "stairs"
    empty.mkdir(parents=True)
    shutil.copy(run / "scene.json", empty)
    for folder in (interrupted, older, empty):
        dom, _ = open_in_chromium(report.write_report(folder), tmp_path, screenshot=False)
        assert js_errors(dom) == "", folder
        assert '<ul class="notes" id="notes"><li>' in dom  # what is missing is said at the top
        if folder is older:  # its rows' solver cells: the dash of "not logged"
            table = re.search(r'<table id="queries">.*?</table>', dom, re.S).group(0)
            rows = re.findall(r'<tr data-q="[^"]*".*?</tr>', table, re.S)
            assert len(rows) == 4 and all('<td class="l">—</td>' in r for r in rows)


def test_benchmark_records_the_size_and_each_opening(run, tmp_path):
    # what `python -m gluestick_loc.report.benchmark RUN` writes; the times are figures, not checked
    if browser.chromium_executable() is None:
        pytest.skip("Chromium is not installed (Debian: apt-get install chromium): nothing to measure")
    out = copy_run(run, tmp_path)
    proc = subprocess.run([sys.executable, "-m", "gluestick_loc.report.benchmark", str(out), "--repeats", "1",
                           "--out", str(tmp_path / "bench.json")], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    rec = json.loads((tmp_path / "bench.json").read_text())
    assert rec == json.loads(proc.stdout)
    assert rec["size_mb"] == round((out / "report.html").stat().st_size / 1e6, 2) and rec["within_limit"]
    assert rec["contents"]["rows"] == {"points_lines": 4, "points": 4, "points_colmap": 4}
    assert rec["contents"]["rows_with_figures"] == 12
    (opening,) = rec["opens"]
    assert opening["ran_to_end"] and opening["js_errors"] == "" and opening["webgl"]
    assert opening["wall_s"] > 0 and opening["cpu_s"] > 0 and "all rows" in opening["marks"]
    assert rec["machine"]["cores"] >= 1 and rec["machine"]["chromium"].startswith(("Chromium", "Google Chrome"))


def test_benchmark_of_a_folder_without_a_run_is_one_line(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "gluestick_loc.report.benchmark", str(tmp_path)],
                          capture_output=True, text=True)
    assert proc.returncode == 2 and proc.stderr.strip().count("\n") == 0
    assert "is not a scene's output folder" in proc.stderr
