"""
`sb3-wm pipeline`: Experiments 1-6 of the paper end to end, one resumable stage at a time.

collect (random) -> train-vae -> train-mdrnn = WM1 -> agents -> evaluate; iteration 2: collect (WM1 CMA-ES
controller + random) -> train-vae -> train-mdrnn = WM2 -> agents -> evaluate; then the report. Each stage writes
``RUN_DIR/stages/NAME.json`` when it completes; a stage with that record is skipped, so a killed pipeline resumes
where it stopped (and the stage that was cut off resumes inside, since every stage's command does). A running
stage keeps its time so far in ``RUN_DIR/stages/NAME.unfinished``, so the record of a resumed stage holds the time
of every call that worked on it.
"""

from __future__ import annotations

import dataclasses
import json
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from sb3_worldmodel.agents.folder import AGENT_FILE, load_agent
from sb3_worldmodel.agents.registry import ALGORITHMS
from sb3_worldmodel.agents.train import train_agent
from sb3_worldmodel.data.collect import CollectConfig, collect_rollouts
from sb3_worldmodel.errors import UserError
from sb3_worldmodel.evaluate import evaluate_folder
from sb3_worldmodel.files import atomic_write, check_output_dir
from sb3_worldmodel.pipeline.config import PipelineConfig, load_pipeline_config, read_experiments
from sb3_worldmodel.pipeline.report import agent_folder, best_agent, write_report
from sb3_worldmodel.play import play
from sb3_worldmodel.training.configs import MDRNNTrainConfig, VAETrainConfig

WM1_SEED, WM2_RANDOM_SEED, WM2_POLICY_SEED = 0, 200_000, 300_000
"""First rollout seed of each data set: disjoint ranges, and disjoint from evaluation's 1_000_000 and up."""


@dataclass
class StageRecord:
    """What one completed stage took."""

    stage: str
    seconds: float
    env_frames: int | None
    finished: float
    detail: str = ""
    calls: int = 1
    """How many calls of the pipeline worked on the stage: more than 1 when it was cut off and resumed."""


STAGE_TIME_EVERY = 10.0
"""Seconds between two writes of a running stage's time so far: what a killed call can lose of it."""


class StageTime:
    """
    The wall time of one stage over every call that worked on it. The time so far is written to ``path`` every
    :data:`STAGE_TIME_EVERY` seconds, from a thread, so that a call killed without warning still counts up to
    its last write; the next call starts from there.

    :param path: ``RUN_DIR/stages/NAME.unfinished``
    """

    def __init__(self, path: Path) -> None:
        self.path = path
        self.earlier_seconds, self.earlier_calls = self._read()
        self._start = time.perf_counter()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._write_until_stopped, name=f"time of {path.stem}", daemon=True)
        self._thread.start()

    def _read(self) -> tuple[float, int]:
        if not self.path.is_file():
            return 0.0, 0
        try:
            data = json.loads(self.path.read_text())
            return float(data["seconds"]), int(data["calls"])
        except (ValueError, KeyError, TypeError) as error:
            print(f"[pipeline] {self.path}: unreadable ({error!r}); the earlier calls' time is left out", flush=True)
            return 0.0, 0

    @property
    def seconds(self) -> float:
        return self.earlier_seconds + time.perf_counter() - self._start

    @property
    def calls(self) -> int:
        return self.earlier_calls + 1

    def write(self) -> None:
        text = json.dumps({"seconds": self.seconds, "calls": self.calls})
        atomic_write(self.path, lambda tmp: Path(tmp).write_text(text))

    def _write_until_stopped(self) -> None:
        while not self._stop.wait(STAGE_TIME_EVERY):
            self.write()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join()


class Pipeline:
    """
    The stages of one run folder.

    :param config: what to run
    :param run_dir: the run folder (created; a folder holding a run with the same config is resumed)
    :param progress: show progress bars
    """

    def __init__(self, config: PipelineConfig, run_dir: str | os.PathLike, progress: bool = True) -> None:
        self.config = config
        self.run_dir = Path(run_dir)
        self.progress = progress
        self.records: list[StageRecord] = []
        self.skipped: list[str] = []
        self._visited: set[str] = set()  # iteration 2 asks again for the WM1 controller of Experiment 2

    # --- bookkeeping -------------------------------------------------------------------------------------------
    def _prepare(self) -> None:
        if self.run_dir.exists() and not self.run_dir.is_dir():
            raise UserError(f"out '{self.run_dir}': exists and is not a folder")
        self.run_dir.mkdir(parents=True, exist_ok=True)
        config_path = self.run_dir / "config.json"
        current = self.config.to_dict()
        if config_path.is_file():
            # a field added since the run began counts as its default there
            previous = {**PipelineConfig().to_dict(), **json.loads(config_path.read_text())}
            changed = sorted(
                k for k in set(previous) | set(current) if k != "experiments" and previous.get(k) != current.get(k)
            )
            if changed:
                raise UserError(
                    f"out '{self.run_dir}': holds a run with other settings ({', '.join(changed)} differ); "
                    "choose another out, or delete the folder to start over"
                )
        atomic_write(config_path, lambda tmp: Path(tmp).write_text(json.dumps(current, indent=2)))

    def _stage(self, name: str, run: Callable[[], tuple[int | None, str]]) -> None:
        if name in self._visited:
            return
        self._visited.add(name)
        marker = self.run_dir / "stages" / f"{name}.json"
        if marker.is_file():
            self.skipped.append(name)
            print(f"[pipeline] {name}: done already, skipped")
            return
        print(f"[pipeline] {name} ...", flush=True)
        marker.parent.mkdir(parents=True, exist_ok=True)
        clock = StageTime(marker.with_suffix(".unfinished"))
        try:
            frames, detail = run()
        finally:
            clock.stop()
            clock.write()
        record = StageRecord(name, clock.seconds, frames, time.time(), detail, clock.calls)
        atomic_write(marker, lambda tmp: Path(tmp).write_text(json.dumps(dataclasses.asdict(record), indent=2)))
        clock.path.unlink(missing_ok=True)
        self.records.append(record)
        calls = f" over {record.calls} calls" if record.calls > 1 else ""
        print(f"[pipeline] {name}: {record.seconds / 60:.1f} min{calls}. {detail}", flush=True)

    # --- stages ------------------------------------------------------------------------------------------------
    def _collect(
        self, name: str, out: Path, rollouts: int, seed: int, policy: str = "brownian", noise=None, max_steps=None
    ) -> None:
        def run() -> tuple[int, str]:
            summary = collect_rollouts(
                CollectConfig(
                    out=str(out),
                    rollouts=rollouts,
                    workers=self.config.workers,
                    policy=policy,
                    noise=noise,
                    max_steps=max_steps or self.config.rollout_max_steps,
                    seed=seed,
                    stock_env=not self.config.fast_env,
                    progress=self.progress,
                    backend=self.config.backend_config(),
                ),
                load_policy=load_agent,
            )
            return summary.frames, str(summary)

        self._stage(name, run)

    def _world_model(self, tag: str, data_dirs: list[Path]) -> Path:
        folder = self.run_dir / tag
        vae_path, wm_path = folder / "vae.pt", folder / "world_model.pt"
        data = [str(d) for d in data_dirs]

        def run_vae() -> tuple[None, str]:
            from sb3_worldmodel.training.vae import train_vae  # torch: when the stage runs, not with --help

            result = train_vae(
                VAETrainConfig(
                    data=data,
                    out=str(vae_path),
                    seed=self.config.seed,
                    progress=self.progress,
                    device=self.config.device,
                    **self.config.vae,
                )
            )
            return None, f"best epoch {result.best_epoch} of {result.epochs}, validation loss {result.best_loss:.4g}"

        def run_mdrnn() -> tuple[None, str]:
            from sb3_worldmodel.training.mdrnn import train_mdrnn

            result = train_mdrnn(
                MDRNNTrainConfig(
                    data=data,
                    vae=str(vae_path),
                    out=str(wm_path),
                    seed=self.config.seed,
                    progress=self.progress,
                    device=self.config.device,
                    **self.config.mdrnn,
                )
            )
            return None, f"best epoch {result.best_epoch} of {result.epochs}, validation loss {result.best_loss:.4g}"

        self._stage(f"train-vae-{tag}", run_vae)
        self._stage(f"train-mdrnn-{tag}", run_mdrnn)
        return wm_path

    def _agent(self, algo: str, column: str, world_model: Path | None) -> Path:
        agent_dir = self.run_dir / "agents" / agent_folder(algo, column)
        overrides = self.config.agent_settings(algo, column)
        overrides.setdefault("fast_env", self.config.fast_env)
        candidates = ALGORITHMS[algo].candidate_backend
        if candidates:
            overrides.setdefault("workers", self.config.workers)

        def run_train() -> tuple[int | None, str]:
            train_agent(
                algo,
                agent_dir,
                world_model=world_model,
                pixels=world_model is None,
                config=overrides,
                seed=self.config.seed,
                device=self.config.device,
                progress_bar=self.progress,
                backend=self.config.backend_config() if candidates else None,
            )
            info = json.loads((agent_dir / AGENT_FILE).read_text())
            return info.get("env_frames"), f"agent folder {agent_dir}"

        def run_evaluate() -> tuple[int, str]:
            result, path = evaluate_folder(
                agent_dir,
                episodes=self.config.eval_episodes,
                workers=self.config.workers,
                max_episode_steps=self.config.eval_max_episode_steps,
                backend=self.config.backend_config(),
                progress_bar=self.progress,
            )
            return int(sum(result.lengths)), f"{result.summary()} -> {path}"

        self._stage(f"train-{agent_dir.name}", run_train)
        self._stage(f"evaluate-{agent_dir.name}", run_evaluate)
        if self.config.runs > 1:
            self._study(algo, column, world_model, agent_dir, overrides)
        return agent_dir

    def _study(self, algo: str, column: str, world_model: Path | None, agent_dir: Path, overrides: dict) -> None:
        """The agent's recipe over ``runs`` training runs (the agent the first), scored on the test split."""
        from sb3_worldmodel.study import StudyConfig, run_study

        study = StudyConfig(
            recipe=overrides,
            out=str(self.run_dir / "studies" / agent_dir.name),
            world_model=None if world_model is None else str(world_model),
            pixels=world_model is None,
            algo=algo,
            runs=self.config.runs,
            first_seed=self.config.seed,
            episodes=self.config.eval_episodes,
            adopt=[str(agent_dir)],
            name=f"{agent_dir.name} ({self.config.preset} preset)",
            table1_column={"baseline": "baseline", "wm1": "WM1", "wm2": "WM2"}[column],
            eval_max_episode_steps=self.config.eval_max_episode_steps,
            eval_workers=self.config.workers,
            backend="ray" if self.config.backend == "ray" else "process",
            ray_address=self.config.ray_address,
            device=self.config.device,
            progress_bar=self.progress,
        )

        def run() -> tuple[None, str]:
            result, path = run_study(study, command=f"sb3-wm pipeline --preset {self.config.preset}")
            summary = result["summary"]
            return None, f"{summary['runs']} runs, test-split mean {summary['mean']['value']:.1f} -> {path}"

        self._stage(f"study-{agent_dir.name}", run)

    # --- the whole run -----------------------------------------------------------------------------------------
    def run(self) -> Path:
        """Run every stage the chosen experiments need (skipping completed ones); return the report's path."""
        self._prepare()
        experiments = read_experiments()
        chosen = sorted(set(self.config.experiments))
        uses = {experiments[n]["world_model"] for n in chosen}
        need_wm1 = bool(uses & {"wm1", "wm2"})
        wm1 = wm2 = None
        if "untrained" in uses:
            untrained = self.run_dir / "untrained" / "world_model.pt"

            def run_init() -> tuple[None, str]:
                from sb3_worldmodel.models.world_model import init_world_model

                init_world_model(self.config.seed).save(untrained)
                return None, f"wrote {untrained}"

            self._stage("init-wm-untrained", run_init)
        if need_wm1:
            rollouts = self.run_dir / "wm1" / "rollouts"
            self._collect("collect-wm1", rollouts, self.config.wm1_rollouts, WM1_SEED)
            wm1 = self._world_model("wm1", [rollouts])
        for number in chosen:
            spec = experiments[number]
            if spec["world_model"] == "wm2":
                continue
            world_model = {"untrained": self.run_dir / "untrained" / "world_model.pt", "wm1": wm1, "pixels": None}
            column = "baseline" if spec["world_model"] in ("untrained", "pixels") else spec["world_model"]
            for algo in spec["agents"]:
                self._agent(algo, column, world_model[spec["world_model"]])
        if "wm2" in uses:
            controller = self._agent("cmaes", "wm1", wm1)  # iteration 2 collects with the WM1 controller
            random_dir, policy_dir = self.run_dir / "wm2" / "rollouts-random", self.run_dir / "wm2" / "rollouts-policy"
            self._collect("collect-wm2-random", random_dir, self.config.wm2_random_rollouts, WM2_RANDOM_SEED)
            self._collect(
                "collect-wm2-policy",
                policy_dir,
                self.config.wm2_policy_rollouts,
                WM2_POLICY_SEED,
                policy=str(controller),
                noise=self.config.policy_noise,
                max_steps=self.config.policy_rollout_max_steps,
            )
            wm2 = self._world_model("wm2", [random_dir, policy_dir])
            for number in chosen:
                if experiments[number]["world_model"] == "wm2":
                    for algo in experiments[number]["agents"]:
                        self._agent(algo, "wm2", wm2)
        self._video_of_best()
        report = write_report(self.run_dir)
        print(self.summary(report))
        return report

    def _video_of_best(self) -> None:
        best = best_agent(self.run_dir)
        if best is None:
            return
        video = self.run_dir / "videos" / "best.mp4"

        def run() -> tuple[int, str]:
            agent_dir = self.run_dir / "agents" / best[0]
            result = play(agent_dir, video, max_episode_steps=self.config.eval_max_episode_steps)
            return result.length, f"{best[0]} on seed {result.seed}: return {result.episode_return:.1f} -> {video}"

        self._stage("video-best", run)

    def summary(self, report: Path) -> str:
        ran = sum(r.seconds for r in self.records)
        earlier = " (with the earlier calls of resumed stages)" if any(r.calls > 1 for r in self.records) else ""
        lines = [
            f"[pipeline] {len(self.records)} stage(s) run in {ran / 60:.1f} min{earlier}, {len(self.skipped)} "
            f"skipped (done already). Report: {report}"
        ]
        text = report.read_text()
        start = text.find("| agent |")
        if start >= 0:
            lines.append(text[start : text.find("\n\n", start)])
        return "\n".join(lines)


def run_pipeline(
    preset: str = "quick",
    config_file: str | os.PathLike | None = None,
    out: str | os.PathLike | None = None,
    experiments: list[int] | None = None,
    progress: bool = True,
) -> Path:
    """``sb3-wm pipeline``: run (or resume) a preset into ``out`` (default runs/PRESET); return the report path."""
    config = load_pipeline_config(preset, config_file, experiments)
    out = check_output_dir(out or Path("runs") / preset, f"out '{out or Path('runs') / preset}'")
    return Pipeline(config, out, progress).run()
