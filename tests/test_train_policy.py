"""``aqf train policy``: CLI run with TensorBoard logs and a loadable checkpoint, exact resume, refusal
of a run folder with another config, NaN handling, overfitting 32 samples, and a 2-process CPU
data-parallel run that matches a single-process step."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from aqf.cli import main
from aqf.config import load_config
from aqf.data.generate import generate_split
from aqf.errors import AQFError
from small import SMALL_DATA, SMALL_MODEL

SCHEDULED = [
    "train.policy.schedules.r_loss_weight={kind: cosine, start: 0.8, end: 0.2}",
    "train.policy.schedules.format_weight={kind: linear, start: 0.5, end: 0.1}",
    "train.policy.schedules.margin_weight={kind: sigmoid, start: 0.2, end: 0.05}",
]


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("policy") / "train"
    generate_split("train", 3, out, load_config("tiny", SMALL_DATA), workers=1, show_progress=False)
    return out


def cfg_of(*extra):
    return load_config("tiny", SMALL_MODEL + SCHEDULED + list(extra))


def losses(run: Path) -> dict[int, float]:
    state = json.loads(
        sorted((run / "checkpoints").glob("checkpoint-*"), key=lambda p: int(p.name.split("-")[1]))[-1]
        .joinpath("trainer_state.json")
        .read_text()
    )
    return {h["step"]: h["loss"] for h in state["log_history"] if "loss" in h}


def test_cli_trains_direct_fusion_with_logs_and_a_loadable_checkpoint(data_dir, tmp_path, capsys):
    from aqf.model.checkpoint import read_policy_meta
    from aqf.model.modeling_vla import load_policy

    out = tmp_path / "df"
    args = [
        "train",
        "policy",
        "--data",
        str(data_dir),
        "--out",
        str(out),
        "--interface",
        "direct_fusion",
        "--routing",
        "vision_encoder_frozen",
        "--steps",
        "4",
    ] + sum((["--set", s] for s in SMALL_MODEL + SCHEDULED), [])
    args += ["--set", "policy.head.progress_weight=0.5"]
    assert main(args) == 0
    assert "open loop on" in capsys.readouterr().out
    meta = read_policy_meta(out / "policy")
    assert meta["interface"] == "direct_fusion" and meta["routing"] == "vision_encoder_frozen" and meta["step"] == 4
    prov = meta["provenance"]
    assert prov["train"]["policy"]["schedules"]["r_loss_weight"]["kind"] == "cosine"
    assert prov["code_version"]["package"] and prov["dataset"]["train_rows"] > 0
    assert meta["model"]["policy"]["head"]["progress_weight"] == 0.5
    assert not {"eval", "analysis", "reproduce"} & (set(meta["model"]) | set(prov))  # evaluation's own
    pol = load_policy(out / "policy")
    assert type(pol.model.interface).__name__ == "DirectFusion" and pol.model.routing.name == "vision_encoder_frozen"
    with pytest.raises(AQFError, match="is a direct_fusion checkpoint, not action_qformer"):
        load_policy(out / "policy", expect_interface="action_qformer")
    with pytest.raises(AQFError, match="not a policy checkpoint"):
        load_policy(out / "policy" / "backbone")
    # every checkpoint is a policy folder too
    assert read_policy_meta(out / "checkpoints" / "checkpoint-3")["step"] == 3
    # TensorBoard: the parts of the loss, r, the scheduled values and the backbone's action-gradient norm
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    ev = EventAccumulator(str(out / "logs"))
    ev.Reload()
    tags = set(ev.Tags()["scalars"])
    for tag in (
        "train/loss/action",
        "train/loss/lang",
        "train/schedule/r_loss_weight",
        "train/schedule/format_weight",
        "train/schedule/start_weight",
        "train/schedule/end_weight",
        "train/schedule/margin_weight",
        "train/schedule/margin",
        "train/grad_norm/backbone_action",
        "train/loss/progress",
    ):
        assert tag in tags, tag
    r = [e.value for e in ev.Scalars("train/schedule/r_loss_weight")]
    assert r[0] == pytest.approx(0.8) and r[-1] < r[0]  # cosine from 0.8 towards 0.2
    m = json.loads((out / "metrics.json").read_text())
    assert m["effective_batch"] == 4 and m["open_loop"]["rows"] == 4
    # the trivial baselines beside the numbers: the mean chunk's ADE, the majority direction's agreement
    ol = m["open_loop"]
    assert ol["majority_direction"] in ("left", "right", "straight", "back", "stop")
    assert 0.0 <= ol["majority_direction_baseline_agreement"] <= 1.0 and ol["mean_chunk_baseline_ade_m"] > 0
    card = (out / "policy" / "README.md").read_text()
    assert f"most common direction ({ol['majority_direction']})" in card and "training rows of" in card


def test_bad_names_are_refused_before_training(data_dir, tmp_path, capsys):
    base = ["train", "policy", "--data", str(data_dir), "--out", str(tmp_path / "x")]
    assert main(base + ["--interface", "qformer"]) == 2
    assert "unknown interface 'qformer'" in capsys.readouterr().err
    assert main(base + ["--routing", "half_update"]) == 2
    assert "unknown gradient routing 'half_update'" in capsys.readouterr().err
    assert main(base + ["--set", "train.policy.schedules.r_loss_weight.end=1.5"]) == 2
    assert "leaves [0, 1]" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_resume_after_interruption_gives_the_same_losses(data_dir, tmp_path):
    from transformers import TrainerCallback

    from aqf.train.train_policy import train_policy

    class Interrupt(TrainerCallback):
        def on_step_end(self, args, state, control, **kw):
            if state.global_step == 5:  # checkpoint-3 exists, step 4-5 are lost
                raise KeyboardInterrupt

    full = tmp_path / "full"
    m_full = train_policy(data_dir, full, cfg_of(), steps=6)
    cut = tmp_path / "cut"
    with pytest.raises(KeyboardInterrupt):
        train_policy(data_dir, cut, cfg_of(), steps=6, callbacks=[Interrupt()])
    assert not (cut / "policy").exists()
    m = train_policy(data_dir, cut, cfg_of(), steps=6)
    assert m["resumed_from"].endswith("checkpoint-3")
    assert m["train_loss"] == pytest.approx(m_full["train_loss"], rel=1e-5)  # the whole run's mean
    a, b = losses(full), losses(cut)
    assert sorted(a) == sorted(b) == [1, 2, 3, 4, 5, 6]
    for step in a:
        assert b[step] == pytest.approx(a[step], rel=1e-5, abs=1e-6), step
    with pytest.raises(AQFError, match="different config or data"):
        train_policy(data_dir, cut, cfg_of("train.policy.routing=full_update", "train.policy.lr=1e-3"), steps=6)


def test_a_warm_started_run_with_a_faster_backbone_logs_both_losses_gradient_norms(data_dir, tmp_path):
    """train.policy.init_from starts from a finished run's weights (the first loss is that run's
    last state's, not a fresh model's), train.policy.backbone_lr_scale multiplies the backbone's
    rate only, and the backbone's L_lang gradient norm is logged beside L_action's."""
    from aqf.train.train_policy import train_policy

    first = train_policy(data_dir, tmp_path / "a", cfg_of("train.policy.lr=1e-3"), steps=4)
    fresh = train_policy(data_dir, tmp_path / "b", cfg_of(), steps=2)
    warm = train_policy(
        data_dir,
        tmp_path / "c",
        cfg_of(f"train.policy.init_from={tmp_path / 'a'}", "train.policy.backbone_lr_scale=4"),
        steps=2,
    )

    def first_log(m):
        return next(h for h in m["log_history"] if "loss/action" in h)

    assert first_log(warm)["loss/action"] != pytest.approx(first_log(fresh)["loss/action"], rel=1e-4)
    assert first_log(warm)["learning_rate"] == pytest.approx(4 * first_log(fresh)["learning_rate"])
    probed = [h for h in warm["log_history"] if "grad_norm/backbone_action" in h]
    assert probed and all(h["grad_norm/backbone_language"] > 0 for h in probed)
    assert first["steps"] == 4
    with pytest.raises(AQFError, match="is not a policy folder"):
        train_policy(data_dir, tmp_path / "d", cfg_of(f"train.policy.init_from={tmp_path}"), steps=1)
    assert not (tmp_path / "d").exists()


def test_a_loader_worker_gives_the_same_losses_as_encoding_in_process(data_dir, tmp_path):
    """train.policy.loader_workers: the rows are encoded (and cached) in a DataLoader process;
    the batches, and so every logged loss, are the in-process run's, across epochs (3 episodes'
    rows at batch 2 make several); a bad worker count is refused with the setting's name."""
    from aqf.errors import ConfigError
    from aqf.train.train_policy import train_policy

    here = train_policy(data_dir, tmp_path / "here", cfg_of(), steps=6)
    there = train_policy(data_dir, tmp_path / "there", cfg_of("train.policy.loader_workers=1"), steps=6)
    a, b = losses(tmp_path / "here"), losses(tmp_path / "there")
    assert sorted(a) == sorted(b) == [1, 2, 3, 4, 5, 6]
    for step in a:
        assert b[step] == pytest.approx(a[step], rel=1e-6, abs=1e-7), step
    assert there["train_loss"] == pytest.approx(here["train_loss"], rel=1e-6)
    with pytest.raises(ConfigError, match=r"train.policy.loader_workers must be in \[0, 16\], got -1"):
        cfg_of("train.policy.loader_workers=-1")


def test_nan_loss_stops_with_the_step_and_keeps_the_last_checkpoint(data_dir, tmp_path):
    from transformers import TrainerCallback

    from aqf.model.modeling_vla import load_policy
    from aqf.train.train_policy import TrainingDivergedError, train_policy

    class Poison(TrainerCallback):
        def on_step_begin(self, args, state, control, model=None, **kw):
            if state.global_step == 4:
                with torch.no_grad():
                    next(model.head.parameters()).fill_(float("nan"))

    out = tmp_path / "nan"
    with pytest.raises(TrainingDivergedError, match=r"non-finite loss .* at step 5, batch of sample ids \["):
        train_policy(data_dir, out, cfg_of(), steps=8, callbacks=[Poison()])
    good = load_policy(out / "checkpoints" / "checkpoint-3")
    assert all(torch.isfinite(p).all() for p in good.model.head.parameters())
    assert not (out / "policy").exists()


def _overfit_config(interface: str, rows: int, logging_steps: int):
    return cfg_of(
        f"policy.interface={interface}",
        f"train.policy.max_train_rows={rows}",
        "train.policy.lr=2e-3",
        f"train.policy.batch_setup.direct_fusion=[{min(rows, 8)},1]",
        f"train.policy.batch_setup.action_qformer=[{min(rows, 8)},1]",
        "train.policy.schedules.r_loss_weight={kind: constant, start: 0.0}",
        "train.policy.grad_norm_every=0",
        "train.policy.save_steps=1000",
        f"train.policy.logging_steps={logging_steps}",
        "train.policy.warmup_ratio=0.05",
        "train.policy.lr_scheduler=constant_with_warmup",
        "policy.head.train_timesteps=100",
        "policy.head.noise_draws=8",
    )


@pytest.mark.parametrize("interface", ["direct_fusion", "action_qformer"])
def test_each_interface_learns_8_samples_fast(data_dir, tmp_path, interface):
    """The default tier's overfit check: 150 steps on 8 rows take the action loss below 1/2.5 of its
    start (measured 3.5x for direct fusion, 11x for the Action QFormer; about 28 s each)."""
    from aqf.train.train_policy import train_policy

    m = train_policy(data_dir, tmp_path / interface, _overfit_config(interface, 8, 10), steps=150)
    hist = [h["loss/action"] for h in m["log_history"] if "loss/action" in h]  # 10-step means
    assert hist[-1] < hist[0] / 2.5, hist


@pytest.mark.slow
@pytest.mark.parametrize("interface", ["direct_fusion", "action_qformer"])
def test_each_interface_overfits_32_samples(data_dir, tmp_path, interface):
    # 600 steps: on the short-scenario episodes of labeling version 2, 400 steps gave an 8.6x drop
    from aqf.train.train_policy import train_policy

    m = train_policy(data_dir, tmp_path / interface, _overfit_config(interface, 32, 20), steps=600)
    hist = [h["loss/action"] for h in m["log_history"] if "loss/action" in h]  # 20-step means
    assert hist[-1] < hist[0] / 10, hist


@pytest.mark.skipif(sys.platform != "linux", reason="gloo multi-process test runs on Linux")
def test_two_process_data_parallel_run_matches_a_single_process_step(data_dir, tmp_path):
    from aqf.train.train_policy import train_policy

    sets = SMALL_MODEL + SCHEDULED + ["train.policy.save_steps=1", "train.policy.grad_norm_every=1"]
    single = tmp_path / "single"
    one = cfg_of(
        "train.policy.batch_setup.action_qformer=[4,1]", "train.policy.save_steps=1", "train.policy.grad_norm_every=1"
    )
    train_policy(data_dir, single, one, steps=1)
    ddp = tmp_path / "ddp"
    import socket

    with socket.socket() as sock:  # a free port for the rendezvous
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--nproc_per_node",
        "2",
        "--master_port",
        str(port),
        "-m",
        "aqf",
        "train",
        "policy",
        "--data",
        str(data_dir),
        "--out",
        str(ddp),
        "--steps",
        "1",
    ]
    cmd += sum((["--set", s] for s in sets + ["train.policy.batch_setup.action_qformer=[2,1]"]), [])
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    m = json.loads((ddp / "metrics.json").read_text())
    assert m["world_size"] == 2 and m["effective_batch"] == 4
    a, b = losses(single), losses(ddp)
    assert b[1] == pytest.approx(a[1], rel=1e-4)
    from safetensors.torch import load_file

    wa = load_file(str(single / "policy" / "action.safetensors"))
    wb = load_file(str(ddp / "policy" / "action.safetensors"))
    for k in wa:
        torch.testing.assert_close(wb[k], wa[k], rtol=1e-4, atol=1e-5)


def test_bench_train_reports_both_interfaces(tmp_path, capsys):
    out = tmp_path / "bench.json"
    sets = [x for s in SMALL_MODEL for x in ("--set", s)]
    assert main(["bench", "train", "--steps", "1", "--samples", "2", "--json", str(out)] + sets) == 0
    res = json.loads(out.read_text())
    for k in (
        "df_step_s",
        "aqf_step_s",
        "df_samples_per_s",
        "aqf_samples_per_s",
        "aqf_df_step_ratio",
        "sample_few_ms",
        "sample_full_ms",
        "peak_rss_mb",
    ):
        assert res[k] > 0, k
    assert res["sample_full_steps"] == 20 and res["sample_few_steps"] == 3
    assert "aqf_df_step_ratio" in capsys.readouterr().out
