"""`sb3-wm bench` runs and reports figures (their values are never asserted: timings belong to the bench)."""

from sb3_worldmodel.bench import bench_env_steps, run_bench


def test_bench_world_model_section_reports_every_row():
    report = run_bench(["world-model"], quick=True)
    names = [row.name for row in report.rows]
    for n_envs in (1, 2, 8):
        assert f"per-env wrapper, n_envs={n_envs}" in names
        assert f"VecWorldModel (batched), n_envs={n_envs}" in names
    assert all(row.value > 0 for row in report.rows)
    assert "| measure | value | unit | note |" in report.to_markdown()


def test_bench_env_section_reports_the_ratio():
    report = run_bench(["env"], quick=True)
    ratio = [row for row in report.rows if row.name == "fast / stock"]
    assert len(ratio) == 1 and ratio[0].value > 0


def test_bench_env_steps():
    assert bench_env_steps(fast=True, steps=20, seed=0) > 0


def test_bench_dream_section_reports_the_dream_real_ratio():
    report = run_bench(["dream"], quick=True)
    names = [row.name for row in report.rows]
    rows = ("real env + world model", "dream", "dream / real")
    assert names == [f"{what}, batch {n}" for n in (1, 16) for what in rows]
    assert all(row.value > 0 for row in report.rows)
    assert "dream / real, batch 16" in report.to_markdown()


def test_bench_train_section_reports_ppo_against_the_env_and_gradient_step_costs():
    report = run_bench(["train"], quick=True)
    names = [row.name for row in report.rows]
    assert names == [
        "env + world model (random actions)",
        "PPO, the paper's settings",
        "PPO, the paper's settings, fused_adam false",
        "PPO, ppo_best",
        *[
            "DDPG, the paper's networks",
            "DDPG, the paper's networks, fused_adam false",
            "DDPG, the paper's networks, 1 torch thread",
            "DDPG, ddpg_best's networks (critic 256, 256)",
            "SAC",
            "TQC",
            "CrossQ (critics 1024, 1024)",
            "CrossQ, qf_arch [256, 256] (SAC's critics)",
        ]
        * 2,  # at batch 32, then 256
    ]
    assert all(row.value > 0 for row in report.rows)
    assert "of the env + world model" in report.rows[1].note
    sections = [row.section for row in report.rows if row.unit == "ms / gradient step"]
    assert [section.split("(")[1].split(",")[0] for section in sections] == ["batch 32"] * 8 + ["batch 256"] * 8
    assert all("replay sample" in row.note for row in report.rows if row.unit == "ms / gradient step")


def test_bench_cmaes_section_compares_lockstep_batches_with_one_at_a_time():
    report = run_bench(["cmaes"], quick=True)
    assert [row.name for row in report.rows] == ["one at a time", "4 in lock-step", "1 env", "4 envs in turn"]
    assert all(row.value > 0 for row in report.rows) and report.rows[0].note == "1.00x one at a time"


def test_bench_help_lists_every_section_with_what_it_measures(capsys):
    import pytest

    from sb3_worldmodel.bench import SECTIONS
    from sb3_worldmodel.bench_sections import SECTION_HELP
    from sb3_worldmodel.cli import main

    assert list(SECTION_HELP) == list(SECTIONS)
    with pytest.raises(SystemExit):
        main(["bench", "--help"])
    help_text = " ".join(capsys.readouterr().out.split())
    assert all(f"{name}: {what}" in help_text for name, what in SECTION_HELP.items())
