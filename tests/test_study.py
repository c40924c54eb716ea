"""`sb3-wm study` and `sb3-wm results`: seed splits, rliable summaries, resumable and adopted runs, generated pages."""

from __future__ import annotations

import json
import os
import shutil

import numpy as np
import pytest
from scipy import stats as scipy_stats

from sb3_worldmodel import cli
from sb3_worldmodel.errors import UserError
from sb3_worldmodel.evaluate import evaluate_folder
from sb3_worldmodel.results import write_results_page
from sb3_worldmodel.seeds import EVALUATION_SPLITS, SPLITS, TEST, VALIDATION, get_split, split_of
from sb3_worldmodel.stats import probability_of_improvement, summarize
from sb3_worldmodel.study import StudyConfig, read_study, run_study

pytestmark = pytest.mark.usefixtures("one_torch_thread")

EPISODES, STEPS = 2, 30
RECIPE = "algo: cmaes\nmax_episode_steps: 20\neval_episodes: 1\npopsize: 3\nsigma0: 1.0\ngenerations: 1\nworkers: 0\n"
PAGE = "# Results\n\nBy hand.\n\n<!-- results:studies -->\nold\n<!-- /results:studies -->\n\nAlso by hand.\n"


def test_seed_splits_are_disjoint_and_cover_every_seed():
    ranges = sorted((s.start, s.stop) for s in SPLITS.values())
    assert ranges[0][0] == 0 and all(a[1] == b[0] for a, b in zip(ranges, ranges[1:], strict=False))
    assert VALIDATION.seeds(3) == [1_000_000, 1_000_001, 1_000_002] and TEST.seeds(1) == [1_500_000]
    assert split_of(TEST.seeds(100)) == "test" and split_of([1_499_999, 1_500_000]) is None and split_of([]) is None
    assert set(EVALUATION_SPLITS) == {"validation", "test"}
    with pytest.raises(UserError, match="unknown split 'selection'"):
        get_split("selection")
    with pytest.raises(UserError, match="holds 500,000 seeds"):
        TEST.seeds(500_001)


def test_summary_is_the_mean_of_run_means_and_the_iqm_with_intervals_around_them():
    rng = np.random.default_rng(0)
    scores = rng.normal(800, 100, size=(3, 50))
    scores[1, 7] = 12.5
    summary = summarize(scores, seeds=[list(range(100, 150))] * 3)
    assert summary.mean.value == pytest.approx(np.mean(scores.mean(axis=1)))
    assert summary.iqm.value == pytest.approx(scipy_stats.trim_mean(scores.ravel(), 0.25))
    for interval in (summary.mean, summary.iqm):
        assert interval.low < interval.value < interval.high
    assert summary.worst == 12.5 and summary.worst_tracks[0] == {"run": "1", "seed": 107, "return": 12.5}
    assert summary.tail_share == pytest.approx(np.mean(scores < 600))
    state = np.random.get_state()[1].copy()
    again = summarize(scores, seeds=[list(range(100, 150))] * 3)
    assert again == summary and np.array_equal(np.random.get_state()[1], state)  # reproducible, global rng kept


def test_probability_of_improvement_is_rliables():
    from rliable import metrics

    rng = np.random.default_rng(1)
    x = rng.normal(800, 50, size=(3, 40))
    y = rng.normal(790, 50, size=(5, 40))
    y[0, :5] = x[0, :5]  # ties count half
    estimate = probability_of_improvement(x, y)
    assert estimate.value == pytest.approx(metrics.probability_of_improvement(x, y))
    assert estimate.low < estimate.value < estimate.high
    better = probability_of_improvement(x + 1000, x)
    assert better.value == 1.0 and better.low == 1.0
    assert probability_of_improvement(x, x).value == pytest.approx(0.5)
    assert probability_of_improvement(x, x + 1000).value == 0.0
    with pytest.raises(ValueError, match="same tracks"):
        probability_of_improvement(x, x[:, :10])


@pytest.fixture(scope="module")
def recipe(tmp_path_factory):
    path = tmp_path_factory.mktemp("recipe") / "tiny_cmaes.yaml"
    path.write_text(RECIPE)
    return str(path)


@pytest.fixture(scope="module")
def study(recipe, wm_path, tmp_path_factory):
    """A 3-run study of the tiny recipe on the untrained world model, and its result."""
    out = tmp_path_factory.mktemp("study") / "tiny"
    config = StudyConfig(
        recipe,
        str(out),
        world_model=wm_path,
        episodes=EPISODES,
        eval_max_episode_steps=STEPS,
        eval_workers=0,
        progress_bar=False,
    )
    result, path = run_study(config, command="test")
    return config, result, path


def test_study_trains_scores_on_test_split_and_summarises(study):
    config, result, path = study
    assert read_study(path) == result == json.loads((path.parent / "study.json").read_text())
    assert result["algo"] == "cmaes" and result["split"] == "test" and result["episode_seeds"] == [1_500_000, 1_500_001]
    runs = result["runs"]
    assert [r["seed"] for r in runs] == [0, 1, 2] and not any(r["adopted"] for r in runs)
    assert all(len(r["returns"]) == EPISODES and r["agent_env_frames"] > 0 and r["train_seconds"] > 0 for r in runs)
    assert len({r["model_sha256"] for r in runs}) == 3  # three independently trained controllers
    summary = result["summary"]
    assert summary["runs"] == 3 and summary["mean"]["value"] == pytest.approx(np.mean([r["mean"] for r in runs]))
    assert summary["worst"] == min(min(r["returns"]) for r in runs)
    assert result["torch_threads"] >= 1 and result["cpu"]["model"] and result["command"] == "test"
    assert result["world_model"]["sha256"] and result["eval_max_episode_steps"] == STEPS
    evaluation = json.loads((path.parent / "run-1.test.json").read_text())
    assert evaluation["split"] == "test" and evaluation["seeds"] == [1_500_000, 1_500_001]


def test_rerun_resumes_without_training_or_playing_again(study):
    config, result, path = study
    agent_json = path.parent / "run-0" / "agent.json"
    before = agent_json.stat().st_mtime_ns, (path.parent / "run-0.test.json").stat().st_mtime_ns
    again, _ = run_study(config, command="test")
    after = agent_json.stat().st_mtime_ns, (path.parent / "run-0.test.json").stat().st_mtime_ns
    assert before == after
    assert [r["returns"] for r in again["runs"]] == [r["returns"] for r in result["runs"]]


def test_a_corrupt_evaluation_is_reported_and_played_again(study, tmp_path, capsys):
    config, result, path = study
    out = tmp_path / "copy"
    shutil.copytree(path.parent, out)
    (out / "run-2.test.json").write_text('{"seeds": [1500000')
    again, _ = run_study(StudyConfig(**{**config.__dict__, "out": str(out)}), command="test")
    assert "unreadable evaluation" in capsys.readouterr().err
    assert again["runs"][2]["returns"] == result["runs"][2]["returns"]


def test_adopted_runs_are_scored_not_trained(study, recipe, wm_path, tmp_path):
    config, result, path = study
    adopted = path.parent / "run-1"
    before = (adopted / "agent.json").stat().st_mtime_ns
    config = StudyConfig(
        recipe,
        str(tmp_path / "adopting"),
        world_model=wm_path,
        runs=1,
        episodes=EPISODES,
        adopt=[str(adopted)],
        eval_max_episode_steps=STEPS,
        eval_workers=0,
        progress_bar=False,
    )
    adopting, _ = run_study(config, command="test")
    assert (adopted / "agent.json").stat().st_mtime_ns == before and not (tmp_path / "adopting" / "run-1").exists()
    (run,) = adopting["runs"]
    assert run["adopted"] and run["seed"] == 1 and run["train_seconds"] is None and run["status"] == "done"
    assert run["returns"] == result["runs"][1]["returns"]
    with pytest.raises(UserError, match="a cmaes agent, not ppo"):
        run_study(StudyConfig(**{**config.__dict__, "algo": "ppo"}))


def test_study_errors_are_one_line(study, recipe, wm_path, tmp_path):
    _, _, path = study
    with pytest.raises(SystemExit) as exc:
        cli.main(["study", recipe, "--out", str(tmp_path / "s")])
    assert exc.value.code == 2  # neither --wm nor --pixels
    half = tmp_path / "half"
    shutil.copytree(path.parent / "run-0", half)
    info = json.loads((half / "agent.json").read_text())
    (half / "agent.json").write_text(json.dumps({**info, "status": "interrupted"}))
    (half / info["files"]["best"]).unlink()
    with pytest.raises(UserError, match="training not finished .* no model-selection winner"):
        run_study(StudyConfig(recipe, str(tmp_path / "s"), world_model=wm_path, runs=1, adopt=[str(half)]))
    with pytest.raises(UserError, match="2 folders to adopt but only 1 runs"):
        StudyConfig(recipe, str(tmp_path / "s"), world_model=wm_path, runs=1, adopt=[str(half), str(half)])
    bad = tmp_path / "no_algo.yaml"
    bad.write_text("popsize: 3\n")
    with pytest.raises(UserError, match="no algo key"):
        StudyConfig(str(bad), str(tmp_path / "s"), world_model=wm_path)


def test_results_page_is_generated_from_result_files_and_stable(study, tmp_path, capsys):
    _, result, path = study
    results, doc = tmp_path / "results", tmp_path / "docs" / "results.md"
    results.mkdir()
    doc.parent.mkdir()
    shutil.copy(path, results / "tiny.json")
    (results / "broken.json").write_text("{")
    doc.write_text(PAGE)
    figure = tmp_path / "docs" / "figures" / "profiles.png"
    assert write_results_page(results, doc, check=True, figure=None)
    assert (doc.read_text(), figure.exists()) == (PAGE, False)  # check changes nothing
    assert write_results_page(results, doc, figure=figure)
    page = doc.read_text()
    assert "skipped" in capsys.readouterr().err and figure.stat().st_size > 0
    assert page.startswith("# Results\n\nBy hand.\n") and page.endswith("Also by hand.\n") and "old" not in page
    mean = result["summary"]["mean"]
    assert f"{mean['value']:.1f} [{mean['low']:.1f}, {mean['high']:.1f}]" in page and "(../results/tiny.json)" in page
    assert not write_results_page(results, doc, figure=None) and doc.read_text() == page
    doc.write_text("# no blocks\n")
    with pytest.raises(UserError, match="no generated block"):
        write_results_page(results, doc)


@pytest.mark.parametrize("page", ["docs/results.md", "README.md"])
def test_the_committed_pages_are_up_to_date_with_the_result_files(page):
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    results, doc = os.path.join(root, "results"), os.path.join(root, page)
    assert not write_results_page(results, doc, check=True), f"{page} is stale: run `sb3-wm results`"


def test_evaluate_on_the_test_split(study):
    _, _, path = study
    result, out = evaluate_folder(
        path.parent / "run-0", episodes=1, split="test", workers=0, max_episode_steps=STEPS, progress_bar=False
    )
    written = json.loads(out.read_text())
    assert written["split"] == "test" and written["seeds"] == [1_500_000] and written["model_sha256"]
    result, out = evaluate_folder(
        path.parent / "run-0", episodes=1, seed=5, workers=0, max_episode_steps=STEPS, progress_bar=False
    )
    assert json.loads(out.read_text())["split"] == "collection"
    with pytest.raises(SystemExit):
        cli.main(["evaluate", str(path.parent / "run-0"), "--split", "test", "--seed", "3"])


def _table_rows(doc) -> dict[str, list[str]]:
    """A generated markdown table's rows by their first cell."""
    return {line.split(" | ")[0]: line.split(" | ")[1:] for line in doc.read_text().splitlines() if line[:2] == "| "}


def test_table1_puts_each_study_in_its_cell_beside_the_paper(study, tmp_path):
    _, result, _ = study
    results, doc = tmp_path / "results", tmp_path / "results.md"
    results.mkdir()
    (results / "cell.json").write_text(json.dumps({**result, "table1_column": "WM2"}))
    (results / "other.json").write_text(json.dumps({**result, "name": "beyond the paper"}))
    doc.write_text("<!-- results:table1 -->\n<!-- /results:table1 -->\n")
    write_results_page(results, doc, figure=None)
    rows = _table_rows(doc)
    mean = result["summary"]["mean"]
    assert rows["| CMA-ES"][4].startswith(
        f"[{mean['value']:.1f} [{mean['low']:.1f}, {mean['high']:.1f}]](results/cell.json)"
    )
    assert "n = 3" in rows["| CMA-ES"][4] and rows["| CMA-ES"][5].startswith("825 ± 150")
    assert rows["| CMA-ES"][:4] == ["not run", "-46 ± 13", "not run", "632 ± 184"]
    assert rows["| PPO"][::2] == ["not run"] * 3 and rows["| DDPG"][::2] == ["not run"] * 3
    # a cell not run shows what one run of it takes, from the costs file beside the results
    (results / "table1-costs.yaml").write_text("ddpg:\n  WM1: {hours: 7 to 17, basis: measured rates}\n")
    write_results_page(results, doc, figure=None)
    rows = _table_rows(doc)
    assert rows["| DDPG"][2] == "not run (one run: 7 to 17 h here)" and rows["| DDPG"][0] == "not run"
    (results / "table1-costs.yaml").write_text("ddpg:\n  WM3: {hours: 1, basis: x}\n")
    with pytest.raises(UserError, match="ddpg WM3 is not a cell of Table I"):
        write_results_page(results, doc, figure=None)
    (results / "table1-costs.yaml").write_text("ddpg: [WM1]\n")
    with pytest.raises(UserError, match="ddpg must map Table I columns to their costs"):
        write_results_page(results, doc, figure=None)
    with pytest.raises(UserError, match="table1_column: 'WM3'"):
        StudyConfig(**{**study[0].__dict__, "table1_column": "WM3"})


def test_a_corrupt_run_record_is_reported_and_the_run_kept(study, tmp_path, capsys):
    config, result, path = study
    out = tmp_path / "copy"
    shutil.copytree(path.parent, out)
    (out / "run-0.json").write_text('{"train_sec')
    again, _ = run_study(StudyConfig(**{**config.__dict__, "out": str(out)}), command="test")
    assert "unreadable run record" in capsys.readouterr().err
    assert again["runs"][0]["returns"] == result["runs"][0]["returns"] and again["runs"][0]["train_seconds"] is None
