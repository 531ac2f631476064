"""The results site (`omp-bench report`) of a small real experiment: two methods trained with the smoke profile
on real rendered episodes, with rollout videos. The site is self-contained (every link a local file), says how its
numbers were obtained, re-runs without recomputing the statistics, and opens in a real headless Chromium (Debian's
chromium + chromedriver, `make sysdeps`) with no console error, every method and task in its tables, and a video
that plays."""
import json
import os
import re
import shutil
import time
from pathlib import Path
from urllib.parse import unquote, urlparse

import pytest

from omp_bench.core import config, rundir, store
from omp_bench.report import site, stats, tables

METHODS = ("omp-dde", "mp1")
TASK = "metaworld-drawer-close"
CHROMIUM, CHROMEDRIVER = Path("/usr/bin/chromium"), Path("/usr/bin/chromedriver")


@pytest.fixture(scope="module")
def experiment(tmp_path_factory, smoke_dataset):
    """results/exp: omp-dde and mp1, seed 0, 2 smoke epochs of 12-step episodes, one video per evaluation."""
    from omp_bench.run import train

    results = tmp_path_factory.mktemp("results")
    for method in METHODS:
        cfg = config.resolve(method, TASK, 0, "smoke", {
            "data": {"dataset": str(smoke_dataset)}, "env": {"episode_length": 12},
            "eval": {"episodes": 2, "video_episodes": 1}, "train": {"keep_top_k": 5}})
        train.train_run(cfg, rundir.RunKey(method, "", TASK, 0).path(results / "exp"), show_progress=False)
    return results


@pytest.fixture(scope="module")
def built(experiment, tmp_path_factory, cli):
    out = tmp_path_factory.mktemp("site") / "site"
    res = cli("report", "--experiment", "exp", "--results", experiment, "--out", out, "--reps", 200, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    return out


def local_targets(page: Path) -> list[str]:
    return re.findall(r'(?:src|href)="([^"#]+)"', page.read_text())


@pytest.mark.slow
def test_the_site_is_self_contained_and_says_how_its_numbers_were_obtained(built, experiment):
    pages = sorted(built.rglob("*.html"))
    assert len(pages) == 1 + len(METHODS)  # the index and one page per run
    for page in pages:  # every script, style, figure, video and link is a file inside the site
        for target in local_targets(page):
            assert "://" not in target, (page, target)
            assert (page.parent / unquote(target)).resolve().is_file(), (page, target)
    index = (built / "index.html").read_text()
    runs = tables.collect(experiment, "exp")
    assert tables.provenance_line(runs).split(" Stack:")[0] in index  # the tables' own provenance sentences
    assert "omp-bench report --experiment exp" in index  # the command that made the page
    # the published value on its own line under the measured one (HTML, not escaped text), the statistics
    assert re.search(r'<td>\d+\.\d \(n=1\)<span class="paper">paper 89±1\.3</span></td>', index), index
    assert "&lt;" not in index and "IQM" in index
    assert {"intervals.png", "profiles.png", "improvement.png"} <= {p.name for p in (built / "figures").iterdir()}
    run_page = (built / "runs" / f"omp-dde__{TASK}__seed0.html").read_text()
    # the settings the run changed from its profile, each with the profile's own value
    assert re.search(r"<td>env\.episode_length</td><td>12</td><td>100</td>", run_page), run_page
    assert re.search(r"<td>eval\.video_episodes</td><td>1</td><td>0</td>", run_page)
    assert run_page.count("<video") == 3 and "epoch000002-seed" in run_page  # one per evaluation: epochs 0, 1, 2
    assert "cpu" in run_page and "Top-5 checkpoints" in run_page


@pytest.mark.slow
def test_a_rerun_recomputes_no_statistics_until_a_score_changes(built, experiment, tmp_path):
    out = tmp_path / "site"
    shutil.copytree(built, out)
    figure = out / "figures" / "intervals.png"
    before = figure.stat().st_mtime_ns
    site.build(experiment, "exp", out, reps=200)
    assert figure.stat().st_mtime_ns == before  # the figures were not redrawn: no statistics recomputed
    # a new evaluation of a finished run changes its score: the statistics and figures follow
    run = rundir.RunKey("mp1", "", TASK, 0).path(experiment / "exp")
    evals = rundir.evaluations(run)
    store.rewrite_jsonl(rundir.eval_log(run), evals + [{**evals[-1], "epoch": 3, "success_rate": 1.0,
                                                        "successes": 2.0, "per_episode": [1.0, 1.0]}])
    try:
        site.build(experiment, "exp", out, reps=200, stats_every=3600)  # --watch: kept, and said to be older
        assert figure.stat().st_mtime_ns == before and "scores have changed since" in (out / "index.html").read_text()
        site.build(experiment, "exp", out, reps=200)
        assert figure.stat().st_mtime_ns != before and "scores have changed" not in (out / "index.html").read_text()
        assert "MP1" in json.loads((out / site.FIGURE_KEY).read_text())["stats"]["tables"][0][1][0][0]
    finally:
        store.rewrite_jsonl(rundir.eval_log(run), evals)


@pytest.mark.slow
def test_a_success_and_a_failure_come_first_among_the_videos(experiment, tmp_path):
    run = tmp_path / "exp" / "omp-dde" / TASK / "seed0"
    shutil.copytree(rundir.RunKey("omp-dde", "", TASK, 0).path(experiment / "exp"), run)
    evals = rundir.evaluations(run)
    evals[2]["per_episode"] = [1.0, 0.0]  # say the last evaluation's filmed episode succeeded
    store.rewrite_jsonl(rundir.eval_log(run), evals)
    (r,) = tables.collect(tmp_path, "exp")
    view = site.RunView(rundir.RunKey("omp-dde", "", TASK, 0), r, {})
    videos = site._videos(view, tmp_path / "site")
    assert [v.success for v in videos] == [True, False, False]
    assert "epoch 2," in videos[0].title and "epoch 0," in videos[1].title and "epoch 1," in videos[2].title
    assert all((tmp_path / "site" / "runs" / v.src).resolve().is_file() for v in videos)


def test_bad_input_is_one_line_and_exit_2(tmp_path, cli):
    (tmp_path / "exp").mkdir()
    for args, message in [(["--experiment", "nope"], "unknown experiment 'nope'"),
                          (["--experiment", "exp"], "no run folders under"),
                          (["--experiment", "exp", "--watch", "-1"], "--watch must be 0"),
                          (["--experiment", "exp", "--score", "best5"], "unknown score 'best5'")]:
        res = cli("report", "--results", tmp_path, "--out", tmp_path / "site", *args)
        assert res.returncode == 2 and message in res.stderr and "Traceback" not in res.stderr, (args, res.stderr)
    assert not (tmp_path / "site").exists()


def chromium():
    """A headless Chromium driven through Debian's chromedriver (selenium finds nothing on the network)."""
    if not (CHROMIUM.exists() and CHROMEDRIVER.exists()):
        message = "Debian's chromium and chromium-driver are not installed (make sysdeps installs them)"
        if os.environ.get("CI"):
            pytest.fail(message)
        pytest.skip(message)
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    options.binary_location = str(CHROMIUM)
    for arg in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                "--window-size=1400,1000", "--autoplay-policy=no-user-gesture-required"):
        options.add_argument(arg)
    options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    return webdriver.Chrome(service=Service(str(CHROMEDRIVER)), options=options)


def console_errors(driver) -> list[str]:
    return [e["message"] for e in driver.get_log("browser") if e["level"] == "SEVERE"]


def full_page_screenshot(driver, path: Path) -> None:
    height = driver.execute_script("return document.documentElement.scrollHeight")
    driver.set_window_size(1400, min(int(height) + 40, 6000))
    driver.save_screenshot(str(path))


PLAY_A_FRAME = """
const done = arguments[arguments.length - 1];
const v = document.querySelector("video");
v.play().then(() => v.requestVideoFrameCallback((now, meta) => done(
    {readyState: v.readyState, presentedFrames: meta.presentedFrames, width: v.videoWidth, error: null})))
  .catch(e => done({error: String(e)}));
"""


def check_in_browser(index: Path, experiment_results: Path, experiment: str, screenshot: Path) -> None:
    """What the browser test asserts of a built site (also run by hand on `make demo`'s: see docs/results.md)."""
    runs = tables.collect(experiment_results, experiment)
    driver = chromium()
    try:
        driver.set_script_timeout(30)
        driver.get(index.resolve().as_uri())
        plots = len({r.task for r in runs if r.evaluations}) + len({r.task for r in runs
                                                                    if rundir.train_log(r.path).exists()})
        deadline = time.time() + 120  # a wait, not a speed target: wide for a loaded CI
        while driver.execute_script("return document.querySelectorAll('div.plot.js-plotly-plot').length") < plots:
            assert time.time() < deadline, "the Plotly figures were not drawn"
            time.sleep(0.2)
        assert console_errors(driver) == []
        tables_text = {t: driver.execute_script(f"return document.querySelector('#{t}').innerText")
                       for t in ("paper", "per-task", "runs")}
        for r in runs:  # every method and task of the experiment is in the tables
            label = stats.method_label(r.method, r.variant)
            assert label in tables_text["paper"] and label in tables_text["per-task"], label
            assert r.task in tables_text["per-task"] and r.task in tables_text["runs"], r.task
        full_page_screenshot(driver, screenshot)
        with_video = next(r for r in runs if list((r.path / rundir.VIDEOS).glob("*.mp4")))
        key = rundir.RunKey(with_video.method, with_video.variant, with_video.task, with_video.seed)
        driver.set_window_size(1400, 1000)
        driver.get((index.parent / "runs" / f"{'__'.join(key.parts)}.html").resolve().as_uri())
        played = driver.execute_async_script(PLAY_A_FRAME)
        assert played["error"] is None and played["readyState"] >= 2 and played["presentedFrames"] >= 1, played
        assert played["width"] == 256
        assert console_errors(driver) == []
    finally:
        driver.quit()


@pytest.mark.slow
def test_the_page_in_a_real_headless_browser(built, experiment, tmp_path):
    check_in_browser(built / "index.html", experiment, "exp", tmp_path / "index.png")
    assert (tmp_path / "index.png").stat().st_size > 20_000


@pytest.mark.slow
def test_watch_rebuilds_when_a_run_writes(built, experiment, tmp_path):
    import subprocess
    import sys

    out = tmp_path / "site"
    shutil.copytree(built, out)  # its statistics are cached: each rebuild is the cheap one
    index = out / "index.html"
    first = index.stat().st_mtime_ns
    proc = subprocess.Popen([sys.executable, "-m", "omp_bench.cli", "report", "--experiment", "exp", "--results",
                             str(experiment), "--out", str(out), "--reps", "200", "--watch", "0.2"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    run = rundir.RunKey("omp-dde", "", TASK, 0).path(experiment / "exp")
    before = rundir.read_status(run)
    try:
        deadline = time.time() + 120
        while index.stat().st_mtime_ns == first:  # the first build, at start
            assert time.time() < deadline and proc.poll() is None, proc.stdout.read() if proc.poll() else ""
            time.sleep(0.2)
        built_once = index.stat().st_mtime_ns
        time.sleep(1.0)
        assert index.stat().st_mtime_ns == built_once  # nothing changed: no rebuild
        rundir.write_status(run, state="running")  # a run writes: the page follows
        while "1 running" not in index.read_text():
            assert time.time() < deadline and proc.poll() is None
            time.sleep(0.2)
    finally:
        proc.terminate()
        proc.wait(timeout=30)
        rundir.write_status(run, **before)


def test_a_site_file_copied_onto_a_full_disk_is_one_line_and_leaves_no_temporary(tmpfs, tmp_path):
    """A video or checkpoint figure copied into the site goes through core/store's temporary-then-rename: on a full
    disk a DiskFull line (exit 2), nothing half-copied beside it. Before, an OSError traceback, and a
    `.name.tmp` left on the disk (a fixed name, which two builds of one site also shared)."""
    src = tmp_path / "video.mp4"
    src.write_bytes(b"x" * (2 << 20))
    disk = tmpfs(tmp_path / "disk", 1)
    with pytest.raises(store.DiskFull, match="no space left on device to write"):
        site._copy_if_changed(src, disk / "videos" / "video.mp4")
    assert [p.name for p in (disk / "videos").iterdir()] == []
    small = tmp_path / "small.mp4"
    small.write_bytes(b"y" * 1000)
    site._copy_if_changed(small, disk / "videos" / "small.mp4")
    assert (disk / "videos" / "small.mp4").read_bytes() == small.read_bytes()
    assert int((disk / "videos" / "small.mp4").stat().st_mtime) == int(small.stat().st_mtime)
