"""VAE, MDRNN and the World Model checkpoint."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import torch
from torch.distributions import Categorical, Independent, MixtureSameFamily, Normal

from sb3_worldmodel import CheckpointError, ConvVAE, Preprocessing, WorldModel, cli, gmm_nll, init_world_model, vae_loss
from sb3_worldmodel.models.checkpoint import FORMAT_VERSION, HASH_KEY, content_sha256, save_checkpoint
from sb3_worldmodel.models.mdrnn import MDRNN, mdrnn_loss
from sb3_worldmodel.models.vae import frames_to_tensor


def test_vae_shapes():
    vae = ConvVAE()
    x = torch.rand(5, 3, 64, 64)
    recon, mu, logvar = vae(x)
    assert recon.shape == (5, 3, 64, 64) and mu.shape == (5, 32) and logvar.shape == (5, 32)
    assert recon.min() >= 0.0 and recon.max() <= 1.0


def test_vae_loss_falls_on_real_frames(car_frames):
    torch.manual_seed(0)
    vae = ConvVAE()
    x = frames_to_tensor(Preprocessing()(car_frames))
    assert x.shape == (len(car_frames), 3, 64, 64)
    optimizer = torch.optim.Adam(vae.parameters(), lr=1e-3)
    losses = []
    for _ in range(30):
        recon, mu, logvar = vae(x)
        loss, _, _ = vae_loss(recon, x, mu, logvar)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    assert losses[-1] < 0.5 * losses[0]


def test_vae_kl_free_bits_floor():
    mu = torch.zeros(4, 32)
    logvar = torch.zeros(4, 32)  # KL is exactly 0 here, so the floor applies
    x = torch.rand(4, 3, 64, 64)
    _, reconstruction, kl = vae_loss(x, x, mu, logvar, kl_tolerance=0.5)
    assert reconstruction.item() == 0.0
    assert kl.item() == pytest.approx(0.5 * 32)


def test_mdrnn_shapes_and_cell_equals_sequence():
    torch.manual_seed(0)
    mdrnn = MDRNN()
    z, actions = torch.randn(3, 12, 32), torch.rand(3, 12, 3)
    out, (h, c) = mdrnn(z, actions)
    assert out.mus.shape == (3, 12, 5, 32) and out.sigmas.shape == (3, 12, 5, 32)
    assert out.log_pi.shape == (3, 12, 5) and out.reward.shape == (3, 12) and out.done_logit.shape == (3, 12)
    assert torch.allclose(out.log_pi.exp().sum(-1), torch.ones(3, 12), atol=1e-6)
    state = mdrnn.initial_state(3)
    for t in range(12):
        state = mdrnn.step(z[:, t], actions[:, t], state)
        stepped = mdrnn.predict(state)
        assert torch.allclose(stepped.mus, out.mus[:, t], atol=1e-5)
    assert torch.allclose(state[0], h, atol=1e-5) and torch.allclose(state[1], c, atol=1e-5)


def test_gmm_nll_matches_torch_distributions():
    torch.manual_seed(0)
    mus, sigmas = torch.randn(4, 7, 5, 32), torch.rand(4, 7, 5, 32) + 0.1
    log_pi = torch.log_softmax(torch.randn(4, 7, 5), dim=-1)
    z = torch.randn(4, 7, 32)
    mixture = MixtureSameFamily(Categorical(logits=log_pi), Independent(Normal(mus, sigmas), 1))
    assert gmm_nll(z, mus, sigmas, log_pi).item() == pytest.approx(-mixture.log_prob(z).mean().item(), rel=1e-5)


def test_gmm_nll_stays_finite_far_from_the_mixture():
    mus, sigmas = torch.zeros(1, 5, 32), torch.full((1, 5, 32), 1e-2)
    log_pi = torch.log_softmax(torch.zeros(1, 5), dim=-1)
    nll = gmm_nll(torch.full((1, 32), 50.0), mus, sigmas, log_pi)
    # every component gives the same log-density, -0.5 (50 / 0.01)^2 - log 0.01 - 0.5 log 2 pi per dimension, which
    # underflows to 0 as a density: the NLL in log space is that sum, not inf
    per_dimension = -0.5 * (50.0 / 1e-2) ** 2 - np.log(1e-2) - 0.5 * np.log(2 * np.pi)
    assert torch.isfinite(nll) and nll.item() == pytest.approx(-32 * per_dimension, rel=1e-6)


def test_mdrnn_loss_combines_weighted_terms():
    torch.manual_seed(0)
    mdrnn = MDRNN()
    z, actions = torch.randn(2, 6, 32), torch.rand(2, 6, 3)
    out, _ = mdrnn(z, actions)
    rewards, dones = torch.randn(2, 6), torch.zeros(2, 6)
    loss = mdrnn_loss(out, z, rewards, dones, reward_weight=2.0, done_weight=3.0)
    assert loss.total.item() == pytest.approx((loss.gmm + 2 * loss.reward + 3 * loss.done).item(), rel=1e-6)


def test_save_load_gives_identical_outputs(tmp_path, car_frames):
    model = init_world_model(seed=3)
    path = tmp_path / "wm.pt"
    model.save(path, provenance={"data": "test"})
    loaded = WorldModel.load(path)
    assert loaded.provenance == {"data": "test"}
    assert loaded.config == model.config
    z = model.encode(car_frames[:4])
    assert torch.equal(z, loaded.encode(car_frames[:4]))
    action = torch.rand(4, 3)
    state = model.step(z, action, model.initial_state(4))
    assert torch.equal(state[0], loaded.step(z, action, loaded.initial_state(4))[0])
    # Only plain data and tensors inside: loads with weights_only=True
    assert isinstance(torch.load(path, weights_only=True), dict)


def test_half_precision_checkpoints_are_half_the_size_and_load_as_float32(tmp_path, car_frames):
    model = init_world_model(seed=3)
    model.save(tmp_path / "full.pt")
    model.save(tmp_path / "half.pt", half=True)
    ratio = (tmp_path / "half.pt").stat().st_size / (tmp_path / "full.pt").stat().st_size
    assert 0.45 < ratio < 0.55
    loaded = WorldModel.load(tmp_path / "half.pt")
    assert loaded.provenance["stored_as"] == "float16"
    assert all(p.dtype == torch.float32 for p in loaded.parameters())
    z, z_half = model.encode(car_frames[:4]), loaded.encode(car_frames[:4])
    assert not torch.equal(z, z_half) and torch.allclose(z, z_half, atol=1e-2)


def test_checkpoints_get_the_mode_of_a_plain_file(tmp_path):
    init_world_model().save(tmp_path / "wm.pt")
    (tmp_path / "plain").write_text("")
    assert (tmp_path / "wm.pt").stat().st_mode == (tmp_path / "plain").stat().st_mode
    assert not list(tmp_path.glob(".*.tmp")), "no temporary file is left behind"


def test_preprocessing_crop_and_resize_recorded(tmp_path, car_frames):
    from sb3_worldmodel.models.world_model import WorldModelConfig

    config = WorldModelConfig(preprocessing=Preprocessing(crop=[0, 84, 0, 96]))
    out = config.preprocessing(car_frames[:2])
    assert out.shape == (2, 64, 64, 3) and out.dtype == np.uint8
    WorldModel(config).save(tmp_path / "wm.pt")
    assert WorldModel.load(tmp_path / "wm.pt").config.preprocessing.crop == [0, 84, 0, 96]


@pytest.mark.parametrize(
    "make_bad, message",
    [
        (lambda p: None, "no such file"),
        (lambda p: p.write_text("hello"), "not a PyTorch checkpoint"),
        (lambda p: torch.save({"weights": torch.zeros(3)}, p), "not an sb3-worldmodel checkpoint"),
        (lambda p: p.write_bytes(_good_bytes(p)[:5000]), "truncated"),
        (
            lambda p: save_checkpoint(p, "world_model", {"config": {}}) or _bump_version(p),
            f"newer than this sb3-worldmodel reads ({FORMAT_VERSION})",
        ),
        (lambda p: _shape_mismatch(p), "weights do not match its config"),
        (lambda p: save_checkpoint(p, "vae", {}), "holds a 'vae'"),
    ],
    ids=["missing", "not-a-checkpoint", "foreign", "truncated", "newer-version", "shape-mismatch", "wrong-kind"],
)
def test_bad_checkpoints_give_clear_errors(tmp_path, make_bad, message):
    path = tmp_path / "bad.pt"
    make_bad(path)
    with pytest.raises(CheckpointError, match="bad.pt") as info:
        WorldModel.load(path)
    assert message in str(info.value)
    assert "\n" not in str(info.value)


def _good_bytes(path) -> bytes:
    init_world_model().save(path)
    return path.read_bytes()


def _bump_version(path) -> None:
    content = torch.load(path, weights_only=True)
    content["format_version"] = FORMAT_VERSION + 1
    torch.save(content, path)


def _shape_mismatch(path) -> None:
    init_world_model().save(path)
    content = torch.load(path, weights_only=True)
    content["config"]["hidden_size"] = 128
    content[HASH_KEY] = content_sha256(content)  # a consistent file whose weights do not fit its config
    torch.save(content, path)


def test_cli_init_wm_and_bad_checkpoint_exit_2(tmp_path, capsys):
    out = tmp_path / "wm.pt"
    cli.main(["init-wm", "--out", str(out), "--seed", "1"])
    assert WorldModel.load(out).provenance == {"trained": False, "seed": 1}
    capsys.readouterr()
    cli.main(["info", str(out)])
    assert '"hidden_size": 256' in capsys.readouterr().out
    # the real entry point in its own process: exit status 2 and one line, no traceback
    bad = tmp_path / "bad.pt"
    bad.write_text("not a model")
    run = subprocess.run([sys.executable, "-m", "sb3_worldmodel.cli", "info", str(bad)], capture_output=True, text=True)
    assert run.returncode == 2
    assert run.stderr.count("\n") == 1 and "bad.pt" in run.stderr and "Traceback" not in run.stderr
