"""
Refresh manifest.json and the table in README.md from the files here: every file's sha256, and each agent's
100-episode score from its eval.json. What a model is and the command that trained it come from sources.json.

Run after adding or re-evaluating a model:  python pretrained/update_manifest.py
"""

from __future__ import annotations

import json
from pathlib import Path

from sb3_worldmodel.files import file_sha256, write_json

HERE = Path(__file__).resolve().parent
TABLE_START, TABLE_END = "<!-- models -->", "<!-- /models -->"


def entry(name: str, source: dict) -> dict:
    path = HERE / f"{name}.pt" if source["kind"] == "world_model" else HERE / name
    # eval.json is an output: `sb3-wm evaluate pretrained:NAME` rewrites it, so only its score is recorded
    files = [path] if path.is_file() else sorted(p for p in path.rglob("*") if p.is_file() and p.name != "eval.json")
    result = {**source, "files": {str(p.relative_to(HERE)): file_sha256(p) for p in files}}
    if source["kind"] == "agent":
        evaluation = json.loads((path / "eval.json").read_text())
        keys = ("episodes", "mean", "std", "min", "max", "seed", "deterministic", "max_episode_steps")
        result["score"] = {key: evaluation.get(key) for key in keys}
        result["score"]["seed"] = evaluation["seeds"][0]
        if "cpu" in evaluation:  # recorded since 26a384d: the kind of CPU whose runs replay these returns exactly
            result["score"]["cpu"] = evaluation["cpu"]
    return result


def test_scores() -> dict[str, dict]:
    """Each shipped agent's 100 returns on the test split, from the study result files in ../results/."""
    scores = {}
    for path in sorted((HERE.parent / "results").glob("*.json")):
        study = json.loads(path.read_text())
        for run in study.get("runs", []):
            if study.get("split") == "test" and run.get("agent_dir", "").startswith("pretrained:"):
                scores[run["agent_dir"].removeprefix("pretrained:")] = {**run, "file": path.name}
    return scores


def table(manifest: dict) -> str:
    rows = [
        "| name | what | test split (100 episodes) | validation, chosen on (100 episodes) | size | trained by |",
        "|---|---|---|---|---|---|",
    ]
    tests = test_scores()
    for name, item in manifest.items():
        size_bytes = sum((HERE / file).stat().st_size for file in item["files"])
        size = f"{size_bytes / 2**20:.1f} MB" if size_bytes >= 2**20 / 10 else f"{size_bytes / 2**10:.0f} KB"
        score = item.get("score")
        shown = f"{score['mean']:.1f} ± {score['std']:.1f} (min {score['min']:.0f})" if score else "-"
        test = tests.get(name)
        on_test = "-" if score is None else "not scored"
        if test is not None:
            on_test = f"[{test['mean']:.1f} ± {test['std']:.1f} (min {test['min']:.0f})](../results/{test['file']})"
        rows.append(
            f"| `pretrained:{name}` | {item['description']} | {on_test} | {shown} | {size} | `{item['command']}` |"
        )
    return "\n".join(rows)


def main() -> None:
    sources = json.loads((HERE / "sources.json").read_text())
    manifest = {name: entry(name, source) for name, source in sources.items()}
    write_json(HERE / "manifest.json", manifest)
    readme = (HERE / "README.md").read_text()
    head, rest = readme.split(TABLE_START, 1)
    _, tail = rest.split(TABLE_END, 1)
    (HERE / "README.md").write_text(f"{head}{TABLE_START}\n{table(manifest)}\n{TABLE_END}{tail}")


if __name__ == "__main__":
    main()
