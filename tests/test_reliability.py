"""
Bad input through the command line: every class of it ends in one line naming the thing and the problem, exit
code 2, no traceback, and no work done first. The rows are the cases docs/reliability.md counts.
"""

from __future__ import annotations

import json
import os
import shutil
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch

from sb3_worldmodel.agents.folder import AGENT_FILE, read_agent_info
from sb3_worldmodel.agents.train import train_agent
from sb3_worldmodel.cli import main
from sb3_worldmodel.data.collect import CollectConfig, collect_rollouts
from sb3_worldmodel.data.rollouts import Rollout, open_rollout_dirs, split_rollouts
from sb3_worldmodel.models.world_model import WorldModel, WorldModelConfig, init_world_model
from sb3_worldmodel.training.mdrnn import MDRNNTrainConfig, latent_cache_dir, train_mdrnn
from sb3_worldmodel.training.vae import VAETrainConfig, train_vae

STEPS = 20
ROOT = hasattr(os, "geteuid") and os.geteuid() == 0
TRAIN_FLAGS = ["--epochs", "1", "--no-progress", "--no-tensorboard"]
MDRNN_FLAGS = [*TRAIN_FLAGS, "--seq-len", "8"]
EVAL_FLAGS = ["--episodes", "1", "--max-steps", "5", "--workers", "0"]
CMAES_FLAGS = ["--generations", "1", "--popsize", "3", "--max-steps", "5", "--workers", "0", "--no-progress"]
SB3_FLAGS = ["--timesteps", "8", "--n-envs", "1", "--max-steps", "5", "--no-progress"]


def flip_bytes(path: Path, count: int = 4096) -> None:
    """Invert ``count`` bytes in the middle of the largest member of a zip file (a checkpoint's weights)."""
    with zipfile.ZipFile(path) as archive:
        member = max(archive.infolist(), key=lambda info: info.compress_size)
    with open(path, "r+b") as file:
        file.seek(member.header_offset + 26)
        name_len, extra_len = np.frombuffer(file.read(4), dtype="<u2")
        offset = member.header_offset + 30 + int(name_len) + int(extra_len) + member.compress_size // 2 - count // 2
        file.seek(offset)
        data = file.read(count)
        file.seek(offset)
        file.write(bytes(b ^ 0xFF for b in data))


def rewrite_rollouts(source: Path, target: Path, change) -> Path:
    """A copy of a rollout folder whose rollout files have ``change(arrays)`` applied."""
    shutil.copytree(source, target)
    for path in target.glob("rollout_*.npz"):
        with np.load(path) as npz:
            arrays = dict(npz)
        np.savez_compressed(path, **change(arrays))
    return target


@pytest.fixture(scope="module")
def world(tmp_path_factory, one_torch_thread) -> dict[str, str]:
    """Small real inputs, good and bad, by name (the placeholders of the table)."""
    root = tmp_path_factory.mktemp("reliability")
    data = root / "data"
    collect_rollouts(CollectConfig(str(data), rollouts=3, workers=1, max_steps=STEPS, progress=False))
    vae = root / "vae.pt"
    common = {"epochs": 1, "progress": False, "tensorboard": False, "device": "cpu"}
    train_vae(VAETrainConfig(data=[str(data)], out=str(vae), batch_size=16, **common))
    wm = root / "wm.pt"
    init_world_model(0).save(wm)
    agent = root / "agent"
    train_agent(
        "cmaes", agent, world_model=wm, generations=1, popsize=3, eval_every=1, eval_episodes=1,
        max_episode_steps=5, workers=0, progress_bar=False,
    )  # fmt: skip
    paths = {"root": root, "data": data, "vae": vae, "wm": wm, "agent": agent}

    paths["dir"] = root / "a-folder"
    paths["dir"].mkdir()
    paths["file"] = root / "a-file"
    paths["file"].write_text("not a folder\n")
    paths["ro"] = root / "read-only"
    paths["ro"].mkdir()
    paths["ro"].chmod(0o555)

    # Rollout files of plausible but wrong shapes or types.
    paths["bad_small"] = rewrite_rollouts(data, root / "small", lambda a: {**a, "frames": a["frames"][:, :32, :32]})
    paths["bad_act2d"] = rewrite_rollouts(data, root / "act2d", lambda a: {**a, "actions": a["actions"][:, :2]})
    paths["bad_float"] = rewrite_rollouts(data, root / "float", lambda a: {**a, "frames": a["frames"] / 255.0})
    paths["bad_rewards"] = rewrite_rollouts(data, root / "rewards", lambda a: {**a, "rewards": a["rewards"][:-1]})

    # The validation rollout's frames corrupted inside the compressed data: its headers read fine, its frames not.
    val_corrupt = root / "val-corrupt"
    shutil.copytree(data, val_corrupt)
    refs, _ = open_rollout_dirs([str(val_corrupt)])
    _, val_refs = split_rollouts(refs, 0.34, 0)
    flip_bytes(val_refs[0].path, 256)
    paths["val_corrupt"] = val_corrupt

    # An agent whose world-model file was replaced by one of other sizes.
    resized = root / "agent-resized"
    shutil.copytree(agent, resized)
    small_wm = root / "wm-small.pt"
    WorldModel(WorldModelConfig(hidden_size=16)).save(small_wm)
    info = json.loads((resized / AGENT_FILE).read_text())
    info["world_model"].update(path=str(small_wm), relpath=os.path.relpath(small_wm, resized))
    (resized / AGENT_FILE).write_text(json.dumps(info))
    paths["agent_resized"] = resized

    # Checkpoints with 4 KiB flipped inside their weights.
    for name in ("wm", "vae"):
        flipped = root / f"{name}-flipped.pt"
        shutil.copy(paths[name], flipped)
        flip_bytes(flipped)
        paths[f"{name}_flipped"] = flipped

    # Agent settings out of their ranges.
    for name, text in {
        "n_envs0": "n_envs: 0",
        "n_steps0": "n_steps: 0",
        "negative_lr": "learning_rate: -0.001",
        "negative_layers": "pi_arch: [64, -8]",
        "max_steps_negative": "max_episode_steps: -5",
        "timesteps0": "timesteps: 0",
    }.items():
        paths[name] = root / f"{name}.yaml"
        paths[name].write_text(text + "\n")
    yield {key: str(value) for key, value in paths.items()}
    paths["ro"].chmod(0o755)


# (id, argv with {placeholders} from `world`, fragment of the one-line error)
CASES = [
    # 2. outputs that cannot be written: refused before any work starts
    ("init-wm out is a folder", ["init-wm", "--out", "{dir}"], "is a folder, expected a file path"),
    ("init-wm out under a file", ["init-wm", "--out", "{file}/wm.pt"], "'{file}' is a file, not a folder"),
    ("evaluate out is a folder", ["evaluate", "{agent}", *EVAL_FLAGS, "--out", "{dir}"], "is a folder, expected"),
    ("evaluate out under a file", ["evaluate", "{agent}", *EVAL_FLAGS, "--out", "{file}/e.json"], "is a file, not"),
    ("evaluate video is a file", ["evaluate", "{agent}", *EVAL_FLAGS, "--video", "{file}"], "--video '{file}': exists"),
    ("train-vae out is a folder", ["train-vae", "--data", "{data}", "--out", "{dir}", *TRAIN_FLAGS], "is a folder"),
    ("train-vae out under a file", ["train-vae", "--data", "{data}", "--out", "{file}/v.pt", *TRAIN_FLAGS], "a file,"),
    (
        "train-mdrnn out is a folder",
        ["train-mdrnn", "--data", "{data}", "--vae", "{vae}", "--out", "{dir}", *MDRNN_FLAGS],
        "sb3-wm train-mdrnn: error: out '{dir}': is a folder, expected a file path",
    ),
    (
        "train-mdrnn cache-dir is a file",
        ["train-mdrnn", "--data", "{data}", "--vae", "{vae}", "--out", "{root}/w.pt", "--cache-dir", "{file}"],
        "cache_dir '{file}': exists and is not a folder",
    ),
    ("collect out is a file", ["collect", "--out", "{file}", "--rollouts", "1"], "exists and is not a folder"),
    ("collect out under a file", ["collect", "--out", "{file}/d", "--rollouts", "1"], "'{file}' is a file, not"),
    ("train out is a file", ["train", "cmaes", "--wm", "{wm}", "--out", "{file}", *CMAES_FLAGS], "is not a folder"),
    ("bench out is a folder", ["bench", "--quick", "--sections", "env", "--out", "{dir}"], "is a folder, expected"),
    ("pipeline out is a file", ["pipeline", "--preset", "smoke", "--out", "{file}"], "exists and is not a folder"),
    ("evaluate out read-only", ["evaluate", "{agent}", *EVAL_FLAGS, "--out", "{ro}/e.json"], "is not writable"),
    ("train-vae out read-only", ["train-vae", "--data", "{data}", "--out", "{ro}/v.pt", *TRAIN_FLAGS], "not writable"),
    ("collect out read-only", ["collect", "--out", "{ro}", "--rollouts", "1"], "folder is not writable"),
    # 3. rollout files of plausible but wrong shapes: skipped, naming the file and the reason
    (
        "rollout 32x32 frames",
        ["train-vae", "--data", "{bad_small}", "--out", "{root}/v.pt", *TRAIN_FLAGS],
        f"frames uint8 ({STEPS + 1}, 32, 32, 3), expected uint8 ({STEPS + 1}, 64, 64, 3)",
    ),
    (
        "rollout 2-d actions",
        ["train-mdrnn", "--data", "{bad_act2d}", "--vae", "{vae}", "--out", "{root}/w.pt", *MDRNN_FLAGS],
        f"rollout_0000000.npz: actions float32 ({STEPS}, 2), expected float32 (T, 3)",
    ),
    (
        "rollout float frames",
        ["train-vae", "--data", "{bad_float}", "--out", "{root}/v.pt", *TRAIN_FLAGS],
        "frames float64",
    ),
    (
        "rollout short rewards",
        ["train-vae", "--data", "{bad_rewards}", "--out", "{root}/v.pt", *TRAIN_FLAGS],
        f"rewards float32 ({STEPS - 1},), expected float32 ({STEPS},)",
    ),
    # 4. an agent whose world model changed size
    ("agent world model resized", ["evaluate", "{agent_resized}", *EVAL_FLAGS], "the world model changed size"),
    # 5. skipping corrupt files empties the validation split
    (
        "train-vae validation emptied",
        ["train-vae", "--data", "{val_corrupt}", "--out", "{root}/v.pt", "--val-fraction", "0.34", *TRAIN_FLAGS],
        "the validation split is empty",
    ),
    (
        "train-mdrnn validation emptied",
        ["train-mdrnn", "--data", "{val_corrupt}", "--vae", "{vae}", "--out", "{root}/w.pt", "--val-fraction", "0.34"]
        + ["--cache-dir", "{root}/cache", *MDRNN_FLAGS],
        "the validation split is empty",
    ),
    # 7. agent settings out of range, --device
    ("ppo n_envs 0", ["train", "ppo", "--wm", "{wm}", "--out", "{root}/p", "--config", "{n_envs0}"], "n_envs must be"),
    ("ppo n_steps 0", ["train", "ppo", "--wm", "{wm}", "--out", "{root}/p", "--config", "{n_steps0}"], "n_steps must"),
    (
        "ppo negative learning rate",
        ["train", "ppo", "--wm", "{wm}", "--out", "{root}/p", "--config", "{negative_lr}"],
        "learning_rate must be > 0",
    ),
    (
        "ppo negative layer size",
        ["train", "ppo", "--wm", "{wm}", "--out", "{root}/p", "--config", "{negative_layers}"],
        "pi_arch",
    ),
    (
        "ppo max_episode_steps -5",
        ["train", "ppo", "--wm", "{wm}", "--out", "{root}/p", "--config", "{max_steps_negative}"],
        "max_episode_steps must be >= 1",
    ),
    (
        "ppo timesteps 0 in a config",
        ["train", "ppo", "--wm", "{wm}", "--out", "{root}/p", "--config", "{timesteps0}"],
        "timesteps must be >= 1",
    ),
    ("ppo --timesteps 0", ["train", "ppo", "--wm", "{wm}", "--out", "{root}/p", "--timesteps", "0"], "positive"),
    (
        "train unknown device",
        ["train", "ppo", "--wm", "{wm}", "--out", "{root}/p", *SB3_FLAGS, "--device", "bogus"],
        "'bogus' is not a torch device",
    ),
    (
        "train cuda unavailable",
        ["train", "ppo", "--wm", "{wm}", "--out", "{root}/p", *SB3_FLAGS, "--device", "cuda"],
        "CUDA is not available",
    ),
    (
        "train-vae cuda unavailable",
        ["train-vae", "--data", "{data}", "--out", "{root}/v.pt", *TRAIN_FLAGS, "--device", "cuda"],
        "CUDA is not available",
    ),
    # 8. checkpoints with 4 KiB flipped inside the weights
    ("world model weights flipped", ["info", "{wm_flipped}"], "'{wm_flipped}': weights corrupted"),
    (
        "vae weights flipped",
        ["train-mdrnn", "--data", "{data}", "--vae", "{vae_flipped}", "--out", "{root}/w.pt", *MDRNN_FLAGS],
        "'{vae_flipped}': weights corrupted",
    ),
    # 9. a folder where a file belongs (and the reverse), a negative seed
    ("info on a folder", ["info", "{dir}"], "'{dir}': is a folder, not a file"),
    ("train wm is a folder", ["train", "cmaes", "--wm", "{dir}", "--out", "{root}/c", *CMAES_FLAGS], "is a folder,"),
    (
        "train config is a folder",
        ["train", "cmaes", "--wm", "{wm}", "--out", "{root}/c", "--config", "{dir}", *CMAES_FLAGS],
        "config '{dir}': is a folder, not a file",
    ),
    ("evaluate a file", ["evaluate", "{file}", *EVAL_FLAGS], "agent folder '{file}': is a file, not a folder"),
    ("train-vae data is a file", ["train-vae", "--data", "{file}", "--out", "{root}/v.pt"], "is a file, not a folder"),
    ("init-wm negative seed", ["init-wm", "--out", "{root}/x.pt", "--seed", "-1"], "must be >= 0, got -1"),
]


@pytest.mark.parametrize("argv, fragment", [case[1:] for case in CASES], ids=[case[0] for case in CASES])
def test_bad_input_is_one_line_and_exit_2(world, capsys, argv, fragment, request):
    name = request.node.callspec.id
    if "read-only" in name and ROOT:
        pytest.skip("root writes into read-only folders")
    if "cuda unavailable" in name and torch.cuda.is_available():
        pytest.skip("CUDA is available here")
    with pytest.raises(SystemExit) as exit_info:
        main([arg.format(**world) for arg in argv])
    err = capsys.readouterr().err
    assert exit_info.value.code == 2, err
    assert fragment.format(**world) in err
    assert "Traceback" not in err
    errors = [line for line in err.splitlines() if ": error: " in line]
    assert len(errors) == 1, err


def test_bad_inputs_do_no_work_first(world, capsys):
    """The output checks come before the work: a refused evaluation plays nothing and writes nothing."""
    before = sorted(os.listdir(world["agent"]))
    with pytest.raises(SystemExit):
        main(["evaluate", world["agent"], *EVAL_FLAGS, "--out", world["dir"]])
    assert "episodes)" not in capsys.readouterr().out
    assert sorted(os.listdir(world["agent"])) == before and not os.listdir(world["dir"])


def _mdrnn_config(world, tmp_path) -> MDRNNTrainConfig:
    out = tmp_path / "wm" / "world_model.pt"
    return MDRNNTrainConfig(
        data=[world["data"]], vae=world["vae"], out=str(out), epochs=1, seq_len=8, progress=False,
        tensorboard=False, device="cpu", cache_dir=str(tmp_path / "cache"),
    )  # fmt: skip


def test_latent_cache_in_the_cache_dir_when_given(world, tmp_path):
    """train-mdrnn caches its encodings in --cache-dir when it is given."""
    from sb3_worldmodel.files import file_sha256

    train_mdrnn(_mdrnn_config(world, tmp_path))
    cached = latent_cache_dir(world["data"], file_sha256(world["vae"]), tmp_path / "cache")
    assert len(list(cached.glob("rollout_*.npz"))) == 3


@pytest.mark.skipif(ROOT, reason="root writes into read-only folders: a read-only data folder cannot be made")
def test_latent_cache_beside_the_output_when_data_is_read_only(world, tmp_path):
    """train-mdrnn caches its encodings beside the data when it can, else beside --out."""
    data = tmp_path / "ro-data"
    shutil.copytree(world["data"], data)
    data.chmod(0o555)
    try:
        config = _mdrnn_config(world, tmp_path)
        train_mdrnn(dataclass_replace(config, data=[str(data)], cache_dir=None, out=str(tmp_path / "w2" / "w.pt")))
        assert not list(data.glob("latents-*"))
        assert list((tmp_path / "w2").glob("latents-*/*/rollout_*.npz"))
    finally:
        data.chmod(0o755)


def dataclass_replace(config, **changes):
    import dataclasses

    return dataclasses.replace(config, **changes)


def test_a_schema_checked_rollout_loads(world):
    rollout = Rollout.load(next(Path(world["data"]).glob("rollout_*.npz")), image_size=64)
    assert rollout.frames.shape == (STEPS + 1, 64, 64, 3) and rollout.actions.shape == (STEPS, 3)


def test_failed_train_does_not_block_the_rerun(world, tmp_path, capsys):
    """A run that stopped before its first checkpoint (here: with a corrupt world model) leaves its agent.json
    marked failed, and the rerun with the cause fixed (another world model) starts afresh in the same --out."""
    out = tmp_path / "agent"
    out.mkdir()
    broken = tmp_path / "wm.pt"
    shutil.copy(world["wm"], broken)
    (out / AGENT_FILE).write_text(
        json.dumps({**read_agent_info(world["agent"]), "status": "running", "progress": {}}) + "\n"
    )  # what a run killed before its first generation leaves
    with pytest.raises(SystemExit):
        main(["train", "cmaes", "--wm", world["wm_flipped"], "--out", str(out), *CMAES_FLAGS])
    assert "weights corrupted" in capsys.readouterr().err
    init_world_model(1).save(broken)
    main(["train", "cmaes", "--wm", str(broken), "--out", str(out), *CMAES_FLAGS])
    info = read_agent_info(out)
    assert info["status"] == "done" and info["world_model"]["path"] == str(broken.resolve())


def test_a_failing_run_is_marked_failed(world, tmp_path, capsys):
    out = tmp_path / "agent"
    flags = ["--popsize", "4", "--max-steps", "5", "--workers", "0", "--no-progress"]
    main(["train", "cmaes", "--wm", world["wm"], "--out", str(out), "--generations", "1", *flags])
    (out / "tb").rename(tmp_path / "tb")
    (out / "tb").write_text("a file where TensorBoard writes\n")  # the next run fails after writing agent.json
    with pytest.raises(SystemExit):
        main(["train", "cmaes", "--wm", world["wm"], "--out", str(out), "--generations", "2", *flags])
    info = json.loads((out / AGENT_FILE).read_text())
    assert info["status"] == "failed" and "tb" in info["error"]
    (out / "tb").unlink()
    main(["train", "cmaes", "--wm", world["wm"], "--out", str(out), "--generations", "2", *flags])
    info = read_agent_info(out)
    assert info["status"] == "done" and info["progress"]["generations"] == 2


@pytest.mark.skipif(torch.cuda.is_available(), reason="CUDA is available here")
def test_loading_onto_missing_cuda_is_named_not_truncated(world):
    from sb3_worldmodel.errors import UserError

    with pytest.raises(UserError, match="CUDA is not available"):
        WorldModel.load(world["wm"], device="cuda")
