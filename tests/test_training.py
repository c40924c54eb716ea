"""train-vae and train-mdrnn on real (short) CarRacing rollouts: checkpoints, resuming, caching, NaN and bad input."""

from __future__ import annotations

import csv
import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from sb3_worldmodel.cli import build_parser, main
from sb3_worldmodel.data import CollectConfig, Rollout, SequenceDataset, collect_rollouts, open_rollout_dirs
from sb3_worldmodel.envs import make_car_racing
from sb3_worldmodel.errors import NonFiniteLossError
from sb3_worldmodel.files import file_sha256
from sb3_worldmodel.models.vae import load_vae
from sb3_worldmodel.models.world_model import WorldModel
from sb3_worldmodel.training import mdrnn as mdrnn_module
from sb3_worldmodel.training import vae as vae_module
from sb3_worldmodel.training.mdrnn import MDRNNTrainConfig, encode_rollouts, latent_cache_dir, train_mdrnn
from sb3_worldmodel.training.vae import VAETrainConfig, train_vae
from sb3_worldmodel.wrappers import WorldModelObsWrapper

STEPS = 50


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory) -> Path:
    """3 Brownian rollouts of 50 steps (collected in-process)."""
    out = tmp_path_factory.mktemp("training") / "rollouts"
    collect_rollouts(CollectConfig(str(out), rollouts=3, workers=1, max_steps=STEPS, progress=False))
    return out


@pytest.fixture(scope="module")
def vae_path(data_dir) -> Path:
    """`sb3-wm train-vae` for 1 epoch."""
    out = data_dir.parent / "vae.pt"
    main(["train-vae", "--data", str(data_dir), "--out", str(out), "--epochs", "1", "--batch-size", "50"])
    return out


@pytest.fixture(scope="module")
def wm_out(data_dir, vae_path) -> Path:
    """`sb3-wm train-mdrnn` for 1 epoch."""
    out = data_dir.parent / "world_model.pt"
    main(["train-mdrnn", "--data", str(data_dir), "--vae", str(vae_path), "--out", str(out), "--epochs", "1"])
    return out


def _csv_rows(path: Path) -> list[dict[str, str]]:
    with open(path) as file:
        return list(csv.DictReader(file))


def test_train_vae_writes_checkpoint_logs_and_grid(data_dir, vae_path):
    model, content = load_vae(vae_path)
    assert model.z_size == 32
    assert content["preprocessing"] == {"image_size": 64, "crop": None, "interpolation": "area"}
    provenance = content["provenance"]
    assert provenance["data"] == [str(data_dir.resolve())] and provenance["best_epoch"] == 1
    assert provenance["rollouts"] == {"train": 2, "val": 1}
    rows = _csv_rows(vae_path.with_name("vae.csv"))
    assert len(rows) == 1 and math.isfinite(float(rows[0]["val_loss"])) and math.isfinite(float(rows[0]["train_loss"]))
    assert vae_path.with_name("vae.last.pt").is_file() and vae_path.with_name("vae.recon.png").stat().st_size > 1000
    assert any(vae_path.with_name("vae.tb").iterdir())


def test_the_vae_and_the_mdrnn_learn_their_training_data(data_dir, tmp_path):
    """Three epochs on the fixture's frames and sequences: each one's training loss falls from its first epoch."""
    vae = train_vae(
        VAETrainConfig(
            data=[str(data_dir)],
            out=str(tmp_path / "v.pt"),
            epochs=3,
            lr=1e-3,
            batch_size=25,
            progress=False,
            tensorboard=False,
        )
    )
    losses = [row["train_loss"] for row in vae.history]
    assert losses[-1] < 0.9 * losses[0], losses
    mdrnn = train_mdrnn(
        MDRNNTrainConfig(
            data=[str(data_dir)],
            vae=vae.checkpoint,
            out=str(tmp_path / "w.pt"),
            epochs=3,
            seq_len=16,
            batch_size=4,
            progress=False,
            tensorboard=False,
        )
    )
    losses = [row["train_loss"] for row in mdrnn.history]
    assert losses[-1] < losses[0], losses


def test_train_vae_resumes(vae_path, data_dir):
    config = VAETrainConfig(data=[str(data_dir)], out=str(vae_path), epochs=1, progress=False, tensorboard=False)
    again = train_vae(config)  # all epochs done: nothing to train
    assert again.epochs == 1 and len(again.history) == 1
    resumed_copy = vae_path.with_name("resumed.pt")
    for suffix in (".pt", ".last.pt"):
        source = vae_path.with_name("vae" + suffix)
        resumed_copy.with_name("resumed" + suffix).write_bytes(source.read_bytes())
    more = train_vae(dataclasses.replace(config, out=str(resumed_copy), epochs=2, max_frames=60))
    assert more.epochs == 2 and [row["epoch"] for row in more.history] == [1, 2]
    assert len(_csv_rows(resumed_copy.with_name("resumed.csv"))) == 2


def test_a_seed_gives_the_same_vae_weights_at_equal_torch_threads(vae_path, data_dir, tmp_path):
    """The reproducibility the pipeline offers: equal seed and thread count, equal weights (the provenance differs)."""
    twin = tmp_path / "twin.pt"
    main(["train-vae", "--data", str(data_dir), "--out", str(twin), "--epochs", "1", "--batch-size", "50"])
    (ours, content), (theirs, _) = load_vae(vae_path), load_vae(twin)
    assert content["provenance"]["torch_threads"] == torch.get_num_threads()
    for name, tensor in ours.state_dict().items():
        assert torch.equal(theirs.state_dict()[name], tensor), name


def test_train_mdrnn_gives_a_world_model_the_wrapper_loads(wm_out, vae_path):
    model = WorldModel.load(wm_out)
    assert model.provenance["trained"] and model.provenance["vae"]["sha256"] == file_sha256(vae_path)
    vae, _ = load_vae(vae_path)
    for name, tensor in vae.state_dict().items():
        torch.testing.assert_close(model.vae.state_dict()[name], tensor)
    rows = _csv_rows(wm_out.with_name("world_model.csv"))
    assert len(rows) == 1
    assert {"train_gmm", "train_reward", "train_done", "val_gmm", "val_reward", "val_done"} <= set(rows[0])
    assert all(math.isfinite(float(rows[0][key])) for key in ("train_loss", "val_gmm", "val_reward", "val_done"))
    env = WorldModelObsWrapper(make_car_racing(), wm_out)
    obs, _ = env.reset(seed=0)
    obs, *_ = env.step(np.array([0.0, 0.5, 0.0], np.float32))
    assert obs.shape == (288,) and np.isfinite(obs).all()
    env.close()


def test_latent_cache_is_reused_and_keyed_by_the_vae(data_dir, vae_path, wm_out):
    sha = file_sha256(vae_path)
    cache = latent_cache_dir(data_dir, sha)
    cached = sorted(cache.glob("rollout_*.npz"))
    assert len(cached) == 3
    mtimes = [p.stat().st_mtime_ns for p in cached]
    refs, _ = open_rollout_dirs(data_dir)
    vae, _ = load_vae(vae_path)
    series = encode_rollouts(refs, vae, sha, progress=False)
    assert [p.stat().st_mtime_ns for p in cached] == mtimes, "the cache is reused"
    other = encode_rollouts(refs, vae, "f" * 64, progress=False)  # another VAE file: another cache
    assert {ref.path.parent for ref in other.values()} == {latent_cache_dir(data_dir, "f" * 64)}
    # The cached series match the rollouts, and the MDRNN's sequences lie inside one rollout each.
    series_refs = [series[ref.path] for ref in refs]
    dataset = SequenceDataset(series_refs, seq_len=16, batch_size=4, seed=0)
    for batch in dataset.batches(1):
        for i, (index, start) in enumerate(zip(batch["rollout"], batch["start"], strict=True)):
            rollout = Rollout.load(refs[index].path)
            assert start + 16 <= rollout.length
            np.testing.assert_array_equal(batch["actions"][i], rollout.actions[start : start + 16])
            np.testing.assert_array_equal(batch["rewards"][i], rollout.rewards[start : start + 16])


def test_train_mdrnn_resumes(data_dir, vae_path, wm_out):
    copy = wm_out.with_name("wm_resumed.pt")
    for suffix in (".pt", ".last.pt"):
        copy.with_name("wm_resumed" + suffix).write_bytes(wm_out.with_name("world_model" + suffix).read_bytes())
    config = MDRNNTrainConfig(
        data=[str(data_dir)], vae=str(vae_path), out=str(copy), epochs=2, progress=False, tensorboard=False
    )
    result = train_mdrnn(config)
    assert result.epochs == 2 and [row["epoch"] for row in result.history] == [1, 2]
    assert WorldModel.load(copy).provenance["epoch"] == result.best_epoch


def test_nan_loss_stops_vae_training_keeping_the_last_checkpoint(data_dir, tmp_path, monkeypatch, capsys):
    real_loss = vae_module.vae_loss
    calls = {"n": 0}

    def flaky_loss(recon, x, mu, logvar, kl_tolerance=0.5):
        calls["n"] += 1
        total, reconstruction, kl = real_loss(recon, x, mu, logvar, kl_tolerance)
        return (total * math.nan if calls["n"] == 5 else total), reconstruction, kl

    monkeypatch.setattr(vae_module, "vae_loss", flaky_loss)
    out = tmp_path / "vae.pt"
    # 2 training batches of 20 frames + 1 validation batch per epoch: call 5 is epoch 2, batch 2.
    argv = ["train-vae", "--data", str(data_dir), "--out", str(out), "--epochs", "3", "--batch-size", "20"]
    argv += ["--max-frames", "40", "--max-val-frames", "20", "--no-progress", "--no-tensorboard"]
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert "nan at epoch 2, batch 2" in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    _, content = load_vae(out.with_name("vae.last.pt"))
    assert content["training"]["epoch"] == 1 and content["provenance"]["best_epoch"] == 1


def test_nan_loss_stops_mdrnn_training(data_dir, vae_path, tmp_path, monkeypatch):
    real_loss = mdrnn_module.mdrnn_loss

    def nan_loss(*args, **kwargs):
        losses = real_loss(*args, **kwargs)
        return losses._replace(total=losses.total * math.inf)

    monkeypatch.setattr(mdrnn_module, "mdrnn_loss", nan_loss)
    config = MDRNNTrainConfig(
        data=[str(data_dir)], vae=str(vae_path), out=str(tmp_path / "wm.pt"), epochs=1, progress=False
    )
    with pytest.raises(NonFiniteLossError, match=r"inf at epoch 1, batch 1 of 1; stopped: no checkpoint"):
        train_mdrnn(config)
    assert not (tmp_path / "wm.pt").exists()


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["train-vae", "--data", "{missing}", "--out", "{tmp}/v.pt"], "no such folder"),
        (["train-vae", "--data", "{tmp}", "--out", "{tmp}/v.pt"], "not a rollout folder"),
        (["train-vae", "--data", "{empty}", "--out", "{tmp}/v.pt"], "holds no readable rollouts"),
        (
            ["train-vae", "--data", "{data}", "--out", "{tmp}/v.pt", "--device", "tpu9"],
            "device: 'tpu9' is not a torch device",
        ),
        (["train-vae", "--data", "{data}", "--out", "{tmp}/v.pt", "--lr", "-1"], "--lr"),
        (["train-vae", "--data", "{data}", "--out", "{tmp}/v.pt", "--val-fraction", "1.5"], "--val-fraction"),
        (["train-mdrnn", "--data", "{data}", "--vae", "{tmp}/bad.pt", "--out", "{tmp}/w.pt"], "bad.pt"),
        (["train-mdrnn", "--data", "{data}", "--vae", "{tmp}/none.pt", "--out", "{tmp}/w.pt"], "no such file"),
        (
            ["train-mdrnn", "--data", "{data}", "--vae", "{vae}", "--out", "{tmp}/w.pt", "--seq-len", "99"],
            "seq_len 99: no training rollout has that many steps",
        ),
    ],
)
def test_bad_input_is_one_line_exit_2(argv, needle, data_dir, vae_path, tmp_path, capsys):
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "meta.json").write_text((data_dir / "meta.json").read_text())
    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    values = {"missing": tmp_path / "missing", "tmp": tmp_path, "empty": empty, "data": data_dir, "vae": vae_path}
    with pytest.raises(SystemExit) as exit_info:
        main([arg.format(**values) for arg in argv])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip()
    assert needle in err and "Traceback" not in err


def test_cli_defaults_match_the_configs():
    parser = build_parser()
    vae_args = parser.parse_args(["train-vae", "--data", "d", "--out", "o"])
    for field in dataclasses.fields(VAETrainConfig):
        if hasattr(vae_args, field.name) and field.name not in ("data", "out"):
            assert getattr(vae_args, field.name) == field.default, field.name
    mdrnn_args = parser.parse_args(["train-mdrnn", "--data", "d", "--vae", "v", "--out", "o"])
    for field in dataclasses.fields(MDRNNTrainConfig):
        if hasattr(mdrnn_args, field.name) and field.name not in ("data", "vae", "out"):
            assert getattr(mdrnn_args, field.name) == field.default, field.name
