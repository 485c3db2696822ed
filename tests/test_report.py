"""The report renders from a synthetic database (written through the store API, no training), including partial,
failed and missing data; every file exists and the HTML is self-contained."""

from __future__ import annotations

import base64
import math
import re
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from scipy import ndimage

from slackrl.errors import SlackrlError
from slackrl.experiments import Budget, Experiment
from slackrl.records import EpisodeEnded, RunFailed, RunFinished, RunStarted, TaskFacts
from slackrl.report import build_report, default_out_dir, parse_formats, tables
from slackrl.report import data as rdata
from slackrl.report.style import METHOD_COLORS
from slackrl.store import StoreWriter, connect
from tests.helpers import decode_png

TASKS = ("Pendulum-v1", "Hopper-v4", "HopperBulletEnv-v0", "MadeUp-v0")
ACT_DIM = {"Pendulum-v1": 1, "Hopper-v4": 3, "HopperBulletEnv-v0": 3, "MadeUp-v0": 2}
EPISODES = 30
TEST_EPISODES = 5
REPS = 300


def episode_payload(task: str, method: str, seed: int, ep: int, rng: np.random.Generator) -> dict:
    a = ACT_DIM[task]
    gain = 1.3 if method == "slack" else 1.0
    ret = 100 * gain * (1 - math.exp(-ep / 8)) + 10 * seed + rng.normal(0, 5)
    log_pi = a * (1 - math.exp(-ep / 6)) - (1.5 * a * (1 - math.exp(-ep / 10)) if method == "slack" else 0)
    return {
        "episode": ep, "env_step": (ep + 1) * (200 + 5 * seed), "episode_return": ret, "length": 200 + 5 * seed,
        "log_pi": log_pi + rng.normal(0, 0.05), "action_norm": 0.6 - 0.1 * (method == "slack"),
        "alpha": math.exp(-ep / (10 if method == "sac" else 25)) + 1e-3, "delta": 0.8 * a * math.exp(-ep / 15) if method == "slack" else None,
        "critic_loss": 1.0, "actor_loss": -1.0, "alpha_loss": 0.1, "delta_loss": 0.1 if method == "slack" else None,
        "wall_time": 0.1 * ep,
    }


def write_run(writer: StoreWriter, run_id: int, task: str, method: str, seed: int, n: int, status: str,
              rng: np.random.Generator, offset: float = 0.0) -> None:
    records = [RunStarted(run_id)]
    for ep in range(n):
        payload = episode_payload(task, method, seed, ep, rng)
        payload["episode_return"] += offset
        records.append(EpisodeEnded(run_id, **payload))
    if status == "finished":
        records.append(RunFinished(run_id, policy_path=f"/tmp/policy_{run_id}.pt"))
    elif status == "failed":
        records.append(RunFailed(run_id, error="non-finite critic_loss by env step 2400 (episode 12)\ntrace"))
    writer.write(records)


def add_tests(writer: StoreWriter, run_id: int, method: str, seed: int, p: float, rng: np.random.Generator,
              perturbed: bool = True) -> None:
    base = 120 if method == "slack" else 90
    det = [(base + 5 * seed + rng.normal(0, 3), 200, 0.55 - 0.1 * (method == "slack") + 0.01 * seed,
            (1.0 if method == "slack" else 3.0) + 0.1 * seed) for _ in range(TEST_EPISODES)]
    writer.add_test_set(run_id, "deterministic", 0.0, 0.0, det)
    if perturbed:
        pert = [(r - (20 if method == "sac" else 5), n, a, lp) for r, n, a, lp in det]
        writer.add_test_set(run_id, "perturbed", p, 0.2, pert, "tanh")


KNOWN_TASKS = {"Pendulum-v1": TaskFacts(1, "Other"), "Hopper-v4": TaskFacts(3, "MuJoCo"),
               "HopperBulletEnv-v0": TaskFacts(3, "PyBullet")}
"""What registration records for the tasks slackrl can build (MadeUp-v0 is registered without facts)."""


def make_db(path: Path) -> Path:
    """Experiments 'study' (partial: failed, running, pending, unregistered, untested, unknown task, a changed
    config), 'solo' (one method, one seed), 'untested' (curves only) and 'empty' (registered, no data)."""
    rng = np.random.default_rng(0)
    conn = connect(path)
    writer = StoreWriter(conn)
    register = writer.register
    writer.register = lambda experiment, specs: register(experiment, specs, KNOWN_TASKS)  # MadeUp-v0 stays unknown
    seeds = (0, 1, 2, 3)
    # an older config of the study: its runs must not appear in the report (latest_only)
    old = Experiment("study", TASKS, ("sac", "slack"), seeds, Budget("episodes", EPISODES), overrides={"lr": 1e-3})
    for row in writer.register(old, [s for s in old.runs() if s.task == "Pendulum-v1"]):
        write_run(writer, row.run_id, row.spec.task, row.spec.method, row.spec.seed, 5, "finished", rng, offset=-1e6)
    study = Experiment("study", TASKS, ("sac", "slack"), seeds, Budget("episodes", EPISODES),
                       test_episodes=TEST_EPISODES, description="synthetic partial sweep")
    specs = [s for s in study.runs()
             if not (s.task == "HopperBulletEnv-v0" and s.method == "slack" and s.seed >= 2)  # never registered
             and not (s.task == "MadeUp-v0" and (s.method == "slack" or s.seed > 0))]
    for row in writer.register(study, specs):
        task, method, seed = row.spec.task, row.spec.method, row.spec.seed
        status, n, perturbed = "finished", EPISODES, True
        if task == "Pendulum-v1" and method == "slack" and seed == 3:
            status, n = "failed", 12
        elif task == "Hopper-v4" and method == "sac" and seed == 2:
            status, n = "running", 15
        elif task == "HopperBulletEnv-v0" and method == "slack":
            continue  # registered, pending: no data at all
        elif task == "Hopper-v4" and method == "slack" and seed == 1:
            perturbed = False
        write_run(writer, row.run_id, task, method, seed, n, status, rng)
        if status == "finished":
            add_tests(writer, row.run_id, method, seed, row.spec.perturb_p, rng, perturbed)

    solo = Experiment("solo", ("Pendulum-v1",), ("slack",), (7,), Budget("episodes", 10), test_episodes=TEST_EPISODES)
    for row in writer.register(solo, solo.runs()):
        write_run(writer, row.run_id, "Pendulum-v1", "slack", 7, 10, "finished", rng)
        add_tests(writer, row.run_id, "slack", 7, row.spec.perturb_p, rng)

    untested = Experiment("untested", ("Pendulum-v1",), ("sac", "slack"), (0, 1), Budget("steps", 3000))
    for row in writer.register(untested, untested.runs()):
        write_run(writer, row.run_id, "Pendulum-v1", row.spec.method, row.spec.seed, 8,
                  "running" if row.spec.seed else "finished", rng)

    empty = Experiment("empty", ("Pendulum-v1",), ("sac",), (0,), Budget("episodes", 5))
    writer.register(empty, empty.runs())
    conn.close()
    return path


@pytest.fixture(scope="module")
def db(tmp_path_factory) -> Path:
    return make_db(tmp_path_factory.mktemp("reportdb") / "slackrl.db")


@pytest.fixture(scope="module")
def report(db, tmp_path_factory):
    from slackrl.algo.temperature import delta_loss_curves

    out = tmp_path_factory.mktemp("report")
    return build_report(db, "study", out_dir=out, reps=REPS, delta_loss_curves=delta_loss_curves())


FIGURES = ("fig1_delta_loss", "fig2_returns", "fig3_log_pi", "fig4_test_returns", "fig5_action_norm", "fig6_perturbed_returns",
           "extra_alpha", "extra_delta", "extra_aggregate")
STATS_FILES = ("stats_per_task.csv", "stats_comparisons.csv", "stats_aggregate.csv", "statistics.md")


# ------------------------------------------------------------------ files
def _count_panels(rgb: np.ndarray) -> int:
    """Axes in a figure, counted by their left spines: near-black vertical lines over 12% of the height."""
    dark = (rgb < 0.2).all(axis=-1)
    runs, n = ndimage.label(dark, structure=[[0, 1, 0], [0, 1, 0], [0, 1, 0]])  # vertical runs only
    lengths = ndimage.sum(dark, runs, range(1, n + 1))
    long_runs = np.isin(runs, np.flatnonzero(lengths >= 0.12 * dark.shape[0]) + 1)
    return ndimage.label(long_runs, structure=np.ones((3, 3)))[1]  # a spine is a few pixels wide


def _pixels_of(rgb: np.ndarray, hex_color: str) -> int:
    target = np.array([int(hex_color[i:i + 2], 16) / 255.0 for i in (1, 3, 5)])
    return int((np.abs(rgb - target).max(axis=-1) < 0.02).sum())


def test_every_file_exists(report):
    for name in FIGURES:
        path = report.out_dir / f"{name}.png"
        assert path.is_file() and path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
        decode_png(path)
    for name in STATS_FILES + ("report.html",):
        assert (report.out_dir / name).is_file(), name
    assert report.html == report.out_dir / "report.html"
    assert set(report.paths) == {p for p in report.out_dir.iterdir()}


def test_figures_have_a_panel_per_task_in_the_method_colours(report):
    rgb, _ = decode_png(report.out_dir / "fig1_delta_loss.png")
    assert _count_panels(rgb) == 2  # Fig. 1 is not per task: one panel per reading of eq. (12)'s switch
    for name in (f for f in FIGURES if f != "fig1_delta_loss"):
        rgb, dpi = decode_png(report.out_dir / f"{name}.png")
        assert dpi == pytest.approx((200, 200), abs=0.01), name
        # four tasks, one panel each; the aggregate figure: IQM of four metrics and P(slack > SAC)
        assert _count_panels(rgb) == (5 if name == "extra_aggregate" else 4), name
        if name != "extra_aggregate":
            # one row per simulator (MuJoCo, PyBullet, Other) of 1.85 in plus 0.45 in for the legend = 6 in;
            # two columns (Pendulum-v1 and MadeUp-v0 share "Other") of 2.45 in = 4.9 in; at 200 dpi
            assert rgb.shape[:2] == (1200, 980), name
        assert _pixels_of(rgb, METHOD_COLORS["slack"]) > 500, name
        # SAC records no Δ, so its colour is absent from the Δ figure only
        assert (_pixels_of(rgb, METHOD_COLORS["sac"]) > 500) == (name != "extra_delta"), name


class _Page(HTMLParser):
    """What the report page is made of: section ids, figures with their image bytes, tables by heading."""

    def __init__(self) -> None:
        super().__init__()
        self.sections: list[str] = []
        self.figures: list[tuple[str, bytes]] = []
        self.tables: list[tuple[str, list[list[str]]]] = []
        self._figure, self._heading, self._text, self._row = "", "", None, None

    def handle_starttag(self, tag, attrs):
        attrs = dict(attrs)
        if tag == "h2":
            self.sections.append(attrs.get("id", ""))
            self._text = ""
        elif tag == "figure":
            self._figure = attrs["id"]
        elif tag == "img":
            self.figures.append((self._figure, base64.b64decode(attrs["src"].split(",", 1)[1])))
        elif tag in ("h3", "th", "td"):
            self._text = ""
        elif tag == "table":
            self.tables.append((self._heading, []))
        elif tag == "tr":
            self._row = []

    def handle_data(self, data):
        if self._text is not None:
            self._text += data

    def handle_endtag(self, tag):
        if tag in ("h2", "h3"):
            self._heading, self._text = self._text, None
        elif tag in ("th", "td"):
            self._row.append(self._text)
            self._text = None
        elif tag == "tr":
            self.tables[-1][1].append(self._row)


def test_html_has_every_section_figure_and_table(report):
    page = _Page()
    page.feed(report.html.read_text(encoding="utf-8"))
    assert page.sections == ["runs", "missing", "figures", "statistics", "config"]
    assert [key for key, _ in page.figures] == list(FIGURES)  # the paper's order, Figs. 1 to 6, then the extras
    for key, png in page.figures:  # the embedded image is the saved file, byte for byte
        assert png == (report.out_dir / f"{key}.png").read_bytes(), key
    headings = [heading for heading, _ in page.tables]
    assert headings[0] == "Runs"
    # both methods have every metric: a per-task and a method-vs-baseline table each, then the aggregate
    metrics = ("deterministic test return", "perturbed test return", "perturbed − deterministic test return",
               "test action norm", "ln π of the executed actions", "final training return")
    for metric in metrics:
        assert sum(h.startswith(("Per task: " + metric, "Method vs baseline: " + metric)) for h in headings) == 2, metric
    assert headings[-1].startswith("Aggregate over tasks") and len(headings) == 1 + len(metrics) * 2 + 1
    runs_header, *runs_rows = page.tables[0][1]
    assert runs_header[:3] == ["config", "task", "method"]  # the config hash of the runs shown, first
    assert {row[1] for row in runs_rows} == {"Pendulum-v1", "HopperM", "HopperB", "MadeUp-v0"}
    per_task = dict(page.tables)["Per task: deterministic test return (median of a run's test episodes)"]
    per_task_csv = pd.read_csv(report.out_dir / "stats_per_task.csv")
    assert len(per_task) - 1 == int((per_task_csv.metric == "test_return").sum())  # a row per (task, method)


def test_html_is_self_contained(report):
    page = report.html.read_text(encoding="utf-8")
    sources = re.findall(r'src="([^"]*)"', page)
    assert len(sources) == len(FIGURES)
    assert all(s.startswith("data:image/png;base64,") for s in sources)
    assert all(h.startswith("#") for h in re.findall(r'href="([^"]*)"', page))
    assert "<link" not in page and "<script" not in page and "url(" not in page
    assert "http://" not in page and "https://" not in page
    for text in ("Fig. 1", "Fig. 2", "Fig. 3", "Fig. 4", "Fig. 5", "Fig. 6", "Missing data", "synthetic partial sweep",
                 "IQM", "Welch", "Mann–Whitney", "Cohen", '"test_episodes": 5'):
        assert text in page, text


def test_missing_data_is_reported(report):
    notes = "\n".join(report.missing)
    assert "Pendulum-v1 / slack: seed 3 failed (non-finite critic_loss by env step 2400 (episode 12))" in notes
    assert "HopperM / sac: seed 2 still training (15/30 episodes)" in notes
    assert "HopperB / slack: seeds 0, 1 not started (pending)" in notes
    assert "HopperB / slack: seeds 2, 3 not registered" in notes
    assert "HopperM / slack: seed 1 finished without a perturbed test" in notes
    assert "MadeUp-v0: |A| not recorded" in notes and "no ln π = −H* line" in notes
    assert "MadeUp-v0: only sac has runs" in notes
    assert "aggregate test return, Slack (proposal) vs SAC: over 2 of 4 tasks (HopperB, MadeUp-v0: not both tested)" in notes
    page = report.html.read_text(encoding="utf-8")
    assert "seed 3 failed" in page


def test_latest_config_only(db):
    data = rdata.load(db, "study")
    assert data.episodes["episode_return"].min() > -1e5  # the old config's runs are not in the report
    assert len(data.runs) == len(set(zip(data.runs["task"], data.runs["method"], data.runs["seed"])))


def test_task_meta_rows_titles_and_lines(db):
    data = rdata.load(db, "study")
    assert data.tasks == list(TASKS)
    assert data.meta["Hopper-v4"].label == "HopperM" and data.meta["HopperBulletEnv-v0"].label == "HopperB"
    assert [data.meta[t].simulator for t in TASKS] == ["Other", "MuJoCo", "PyBullet", "Other"]
    assert data.meta["Hopper-v4"].act_dim == 3 and data.meta["Hopper-v4"].log_pi_lines == (3.0,)  # −H* = |A|
    assert data.meta["Pendulum-v1"].log_pi_lines == (1.0,)
    assert data.meta["MadeUp-v0"].act_dim is None and data.meta["MadeUp-v0"].log_pi_lines == ()


# ------------------------------------------------------------------ statistics
def test_per_task_statistics_match_the_data(db, report):
    data = rdata.load(db, "study")
    per = pd.read_csv(report.out_dir / "stats_per_task.csv")
    row = per[(per.metric == "test_return") & (per.task == "Hopper-v4") & (per.method == "sac")].iloc[0]
    det = data.tests[(data.tests.kind == "deterministic") & (data.tests.task == "Hopper-v4") & (data.tests.method == "sac")]
    medians = det.groupby("seed")["episode_return"].median().to_numpy()
    assert row.n == 3  # seed 2 is still training: no test
    assert row["median"] == pytest.approx(np.median(medians))
    assert row["mean"] == pytest.approx(medians.mean()) and row["sd"] == pytest.approx(medians.std(ddof=1))
    assert row["iqm"] == pytest.approx(np.mean(medians))  # n = 3: nothing trimmed
    comp = pd.read_csv(report.out_dir / "stats_comparisons.csv")
    hop = comp[(comp.metric == "test_return") & (comp.task == "Hopper-v4")].iloc[0]
    assert (hop.method, hop.baseline, hop.n_method, hop.n_baseline) == ("slack", "sac", 4, 3)
    assert hop.prob_improvement == 1.0  # the synthetic slack tests are clearly better
    assert "MadeUp-v0" not in set(comp.task)  # one method only


def test_perturbation_drop_and_test_log_pi_tables(report):
    """Perturbed − deterministic per run: the synthetic perturbation costs SAC 20 and slack 5 in every episode."""
    per = pd.read_csv(report.out_dir / "stats_per_task.csv")
    drop = per[(per.metric == "perturbation_drop") & (per.task == "Hopper-v4")].set_index("method")
    assert drop.loc["sac", "median"] == pytest.approx(-20.0) and drop.loc["sac", "n"] == 3
    assert drop.loc["slack", "median"] == pytest.approx(-5.0) and drop.loc["slack", "n"] == 3  # seed 1: no perturbed test
    comp = pd.read_csv(report.out_dir / "stats_comparisons.csv")
    assert comp[(comp.metric == "perturbation_drop") & (comp.task == "Hopper-v4")].prob_improvement.iloc[0] == 1.0
    log_pi = per[(per.metric == "test_log_pi") & (per.task == "Hopper-v4")].set_index("method")
    assert log_pi.loc["slack", "median"] == pytest.approx(1.15) and log_pi.loc["sac", "median"] == pytest.approx(3.1)
    md = (report.out_dir / "statistics.md").read_text(encoding="utf-8")
    assert "perturbed − deterministic test return" in md and "Table I's log-likelihood" in md


def test_aggregate_statistics(report):
    agg = pd.read_csv(report.out_dir / "stats_aggregate.csv")
    poi = agg[(agg.metric == "test_return") & (agg.statistic == "P(X > Y)")].iloc[0]
    assert poi.method == "slack > sac" and poi.n_tasks == 2  # Pendulum and HopperM have both methods tested
    assert poi.point == pytest.approx(1.0)
    iqm = agg[(agg.metric == "test_return") & (agg.statistic == "IQM (normalised)")]
    assert set(iqm.method) == {"sac", "slack"}
    assert (iqm.low <= iqm.point + 1e-12).all() and (iqm.point <= iqm.high + 1e-12).all()
    md = (report.out_dir / "statistics.md").read_text(encoding="utf-8")
    assert "| task |" in md and "Slack (proposal)" in md and "IQM [95% CI]" in md


def test_aggregate_estimates_are_typed_and_written_as_text_only_in_the_tables(db):
    """The statistics carry (metric, statistic, pair, method) as values; 'slack > sac' and the labels appear only
    when a table is written. The synthetic slack tests beat SAC's on every task: P(slack > SAC) = 1."""
    from slackrl.report.style import method_label

    statistics = tables.compute(rdata.load(db, "study"), np.random.default_rng(0), reps=REPS)
    poi = next(e for e in statistics.aggregate if e.metric == "test_return" and e.statistic == "prob_improvement")
    assert (poi.pair, poi.method, poi.n_tasks, poi.interval.point) == (("slack", "sac"), "slack", 2, 1.0)
    assert {e.statistic for e in statistics.aggregate} == {"iqm", "prob_improvement"}
    shown = statistics.aggregate_table(method_label)
    row = shown[(shown.metric == "test_return") & (shown.statistic == "P(X > Y)")].iloc[0]
    assert (row.method, row.pair) == ("Slack (proposal) > SAC", "Slack (proposal) vs SAC")
    assert set(statistics.aggregate_table().pair) == {"slack vs sac"}


# ------------------------------------------------------------------ partial and odd data
def test_single_method_single_seed_and_other_formats(db, tmp_path):
    result = build_report(db, "solo", out_dir=tmp_path, formats=("png", "pdf", "svg"), reps=REPS, kind="violin")
    for fmt in ("png", "pdf", "svg"):
        assert (tmp_path / f"fig4_test_returns.{fmt}").is_file()
    assert (tmp_path / "report.html").is_file()
    assert any("only one method" in n for n in result.missing)
    assert not (tmp_path / "stats_comparisons.csv").read_text().strip().count("\n")  # header only


def test_curves_only_steps_axis_and_smoothing(db, tmp_path):
    result = build_report(db, "untested", out_dir=tmp_path, x="steps", smooth=3, reps=REPS)
    assert (tmp_path / "fig2_returns.png").is_file() and not (tmp_path / "fig4_test_returns.png").exists()
    notes = "\n".join(result.missing)
    assert "Figs. 4 and 5 not drawn" in notes and "Fig. 6 not drawn" in notes
    assert "seed 1 still training (" in notes and "/3000 steps" in notes
    assert 'src="data:image/png;base64,' in result.html.read_text(encoding="utf-8")


def test_empty_unknown_and_ambiguous_experiments(db, tmp_path):
    with pytest.raises(SlackrlError, match="experiment 'empty' has no results yet"):
        build_report(db, "empty", out_dir=tmp_path)
    with pytest.raises(SlackrlError, match=r"unknown experiment 'stduy' \(did you mean 'study'\?\)"):
        build_report(db, "stduy", out_dir=tmp_path)
    with pytest.raises(SlackrlError, match="pick one with --experiment"):
        build_report(db, None, out_dir=tmp_path)
    with pytest.raises(SlackrlError, match="does not exist"):
        build_report(tmp_path / "nope.db", "study")
    assert not any(tmp_path.iterdir())


def test_an_empty_database(tmp_path):
    connect(tmp_path / "fresh.db").close()
    with pytest.raises(SlackrlError, match="no experiments"):
        build_report(tmp_path / "fresh.db")


def test_bad_options(db, tmp_path):
    with pytest.raises(SlackrlError, match="--x"):
        build_report(db, "study", out_dir=tmp_path, x="time")
    with pytest.raises(SlackrlError, match="--format 'gif'"):
        build_report(db, "study", out_dir=tmp_path, formats=("png", "gif"))
    with pytest.raises(SlackrlError, match="--smooth"):
        build_report(db, "study", out_dir=tmp_path, smooth=0)
    assert parse_formats("PNG, pdf,png") == ("png", "pdf")


def test_default_out_dir_is_beside_the_database_and_named_after_it():
    assert default_out_dir("results/slackrl.db", "demo") == Path("results/slackrl-demo/report")
    assert default_out_dir("/x/y.db", "a/b") == Path("/x/y-a_b/report")
    assert default_out_dir(":memory:", "demo") == Path("results/demo/report")


# ------------------------------------------------------------------ curve alignment
def _frame(rows):
    return pd.DataFrame(rows, columns=["run_id", "task", "method", "episode", "env_step", "episode_return"])


def test_curves_pad_unfinished_runs_with_nan():
    frame = _frame([(1, "T", "sac", 0, 10, 1.0), (1, "T", "sac", 1, 20, 2.0), (1, "T", "sac", 2, 30, 3.0),
                    (2, "T", "sac", 0, 10, 5.0), (3, "T", "slack", 0, 15, 7.0)])
    grid, runs = rdata.curves(frame, "T", "episode_return")
    np.testing.assert_array_equal(grid, [1, 2, 3])
    np.testing.assert_array_equal(runs["sac"], [[1, 2, 3], [5, np.nan, np.nan]])
    np.testing.assert_array_equal(runs["slack"], [[7, np.nan, np.nan]])
    grid, runs = rdata.curves(frame, "T", "episode_return", x="steps", points=5)
    np.testing.assert_allclose(grid, [10, 15, 20, 25, 30])
    np.testing.assert_allclose(runs["sac"][0], [1, 1.5, 2, 2.5, 3])
    np.testing.assert_allclose(runs["sac"][1], [5, np.nan, np.nan, np.nan, np.nan])
    _, smoothed = rdata.curves(frame, "T", "episode_return", smooth=2)
    np.testing.assert_allclose(smoothed["sac"][0], [1, 1.5, 2.5])


def test_run_counts_table(db):
    counts = tables.run_counts(rdata.load(db, "study")).set_index(["task", "method"])
    assert counts.loc[("HopperM", "SAC"), "running"] == 1
    assert counts.loc[("HopperB", "Slack (proposal)"), "pending"] == 2
    assert counts.loc[("Pendulum-v1", "Slack (proposal)"), "failed"] == 1
    assert counts.loc[("HopperM", "Slack (proposal)"), "perturbed tests"] == 3


def test_runs_with_only_warm_up_episodes_report_without_an_ln_pi_curve(tmp_path):
    """Episodes before learning starts record no ln π: Fig. 3 shows 'no data' and the report still renders."""
    conn = connect(tmp_path / "w.db")
    writer = StoreWriter(conn)
    warm = Experiment("warm", ("Pendulum-v1",), ("sac", "slack"), (0,), Budget("episodes", 2))
    rng = np.random.default_rng(0)
    for row in writer.register(warm, warm.runs(), KNOWN_TASKS):
        records = [RunStarted(row.run_id)]
        for ep in range(2):
            records.append(EpisodeEnded(row.run_id, **{**episode_payload("Pendulum-v1", row.spec.method, 0, ep, rng),
                                                            "log_pi": None, "delta": None}))
        writer.write(records)
    conn.close()
    result = build_report(tmp_path / "w.db", "warm", out_dir=tmp_path / "out", reps=REPS)
    assert {"fig2_returns.png", "fig3_log_pi.png"} <= {p.name for p in result.paths}
