"""The presets themselves, together: every stage-1 preset chains into every stage-2 preset and then
``lift3dvla eval``, each config file read as it is with its smoke file (``configs/smoke/tiny-*.yaml``)
last; and the package's layers import downwards only."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest
import torch
import yaml

from lift3dvla.cli import main
from lift3dvla.parsing.lightning import parse_fit
from lift3dvla.sweeps.smoke import SMOKE_CONFIGS, SMOKE_EVAL, model_class, smoke_sweep

ROOT = Path(__file__).resolve().parents[1]
STAGE1 = ["configs/gcmae/cpu.yaml", "configs/gcmae/paper.yaml"]
STAGE2 = ["configs/policy/mlp-cpu.yaml", "configs/policy/mlp-paper.yaml", "configs/policy/vla-cpu.yaml",
          "configs/policy/vla-paper.yaml"]
SMOKE_FILES = sorted(set(SMOKE_CONFIGS.values()))


def _yaml(path: str) -> dict:
    return yaml.safe_load((ROOT / path).read_text())


def _smoke(preset: str) -> str:
    return SMOKE_CONFIGS[model_class([str(ROOT / preset)])]


# --- the smoke files -------------------------------------------------------------------------------

@pytest.mark.parametrize("preset", STAGE1 + STAGE2)
def test_each_preset_has_a_smoke_file_whose_callbacks_mirror_its_own(preset):
    """A later config's list replaces the earlier one: the smoke file must list the preset's callbacks
    (same classes, same order), only smaller, or the smoke run would check other callbacks."""
    classes = [c["class_path"] for c in _yaml(preset)["trainer"]["callbacks"]]
    assert [c["class_path"] for c in _yaml(_smoke(preset))["trainer"]["callbacks"]] == classes


def test_the_smoke_files_share_their_trainer_settings():
    trainers = [{k: v for k, v in _yaml(f)["trainer"].items() if k not in ("logger", "callbacks")} for f in SMOKE_FILES]
    assert all(t == trainers[0] for t in trainers), trainers
    assert trainers[0]["accelerator"] == "cpu" and trainers[0]["max_steps"] == 2 and "precision" not in trainers[0]


@pytest.mark.parametrize("preset", STAGE1 + STAGE2)
def test_every_preset_parses_with_its_smoke_file_last(preset, monkeypatch):
    monkeypatch.setattr(sys, "argv", ["lift3dvla"])
    assert parse_fit(["-c", str(ROOT / preset), "-c", str(ROOT / _smoke(preset))]) is None


def test_a_smoke_file_of_another_kind_of_stage_is_refused(monkeypatch):
    """Why there are three files: LightningCLI refuses model keys the model does not take."""
    monkeypatch.setattr(sys, "argv", ["lift3dvla"])
    error = parse_fit(["-c", str(ROOT / "configs/policy/mlp-paper.yaml"), "-c", str(ROOT / "configs/smoke/tiny-vla.yaml")])
    assert error is not None and ("llm" in error or "action_layers" in error), error


def test_the_paper_vla_fsdp_strategy_wraps_modules_the_vla_has():
    """FSDP needs CUDA (the smoke file trains unsharded on a CPU): build the preset's FSDPStrategy as
    LightningCLI does and check that the classes it wraps and checkpoints are the VLA's decoder layers,
    so a typo or a transformers rename fails on a CPU, not on the first GPU node."""
    from jsonargparse import ArgumentParser
    from lightning.pytorch.strategies import FSDPStrategy, Strategy

    from lift3dvla.models import LiftedPointEncoder
    from lift3dvla.models.language import LLMConfig
    from lift3dvla.models.vla import ActionLayersConfig
    from lift3dvla.policies import VLAPolicy

    parser = ArgumentParser()
    parser.add_argument("--strategy", type=Strategy)
    config = {"strategy": _yaml("configs/policy/vla-paper.yaml")["trainer"]["strategy"]}
    strategy = parser.instantiate_classes(parser.parse_object(config)).strategy
    assert isinstance(strategy, FSDPStrategy)
    vla = VLAPolicy(LiftedPointEncoder(depth=1, num_groups=8, group_size=8), state_dim=4, action_dim=4,
                    llm=LLMConfig(layers=2, width=32, heads=2), action_layers=ActionLayersConfig(count=2, stride=1))
    for policy in (strategy.kwargs["auto_wrap_policy"], strategy._activation_checkpointing_kwargs["auto_wrap_policy"]):
        assert sum(isinstance(m, tuple(policy._module_classes)) for m in vla.modules()) == 2  # the 2 decoder layers


# --- stage 1 -> stage 2 at the paper's settings, in-process --------------------------------------

def _build(config: str, *args: str):
    """``lift3dvla fit -c config -c <its smoke file> args`` built (model and data), nothing trained."""
    from lift3dvla.parsing.lightning import CheckedLightningCLI, run_lightning_cli

    return run_lightning_cli(["-c", str(ROOT / config), "-c", str(ROOT / _smoke(config)), *args],
                             cli_class=CheckedLightningCLI, run=False)


def test_the_paper_stage1_export_builds_each_paper_stage2_encoder_with_the_same_function(rgb_store_dir, tmp_path, monkeypatch):
    """gcmae/paper.yaml trains LoRA r = 8; mlp-paper.yaml asks for r = 2 (merged first: same function,
    fresh rank-2 adapters, only they learn); vla-paper.yaml keeps the rank-8 adapters, frozen. (A policy
    is built for its data's sizes, so stage 2 is built on a store.)"""
    monkeypatch.setattr(sys, "argv", ["lift3dvla"])
    monkeypatch.chdir(tmp_path)  # the smoke loggers' runs/smoke
    torch.manual_seed(0)
    stage1 = _build("configs/gcmae/paper.yaml", "--data.init_args.data_dir", str(tmp_path)).model.model.encoder
    assert {p.shape[0] for n, p in stage1.named_parameters() if "lora_A" in n} == {8}
    for name, param in stage1.named_parameters():
        if "lora_B" in name:  # peft starts B at zero: give stage 1's adapters an effect to keep
            param.data.normal_(0, 0.5)
    stage1.eval()
    points, camera = torch.rand(2, 256, 3) * 0.4 - torch.tensor([0.2, -0.5, -0.1]), torch.eye(4).expand(2, 4, 4)
    reference = stage1(points, camera).tokens
    stage1.save_export(tmp_path / "encoder.pt")
    ranks = {"configs/policy/mlp-paper.yaml": 2, "configs/policy/vla-paper.yaml": 8}
    for config, rank in ranks.items():
        policy = _build(config, "--model.init_args.encoder_path", str(tmp_path / "encoder.pt"),
                        "--data.init_args.data_dir", str(rgb_store_dir), "--data.init_args.tasks", "button-press").model
        encoder = policy.encoder.eval()
        assert {p.shape[0] for n, p in encoder.named_parameters() if "lora_A" in n} == {rank}, config
        torch.testing.assert_close(encoder(points, camera).tokens, reference, atol=1e-4, rtol=1e-4)
        learning = {n for n, p in encoder.named_parameters() if p.requires_grad}
        assert learning == ({n for n, _ in encoder.named_parameters() if "lora_" in n} if rank == 2 else set()), config


def test_merging_stage1_lora_keeps_its_function_and_each_adapter_weight_counts(tmp_path):
    """The merge (peft's LoraLayer.merge) folds B A into the base qkv weights: the rank-2 encoder computes
    the rank-8 one's function, and an export with one adapter weight changed loads to another function."""
    from lift3dvla.models import LiftedPointEncoder, load_lifted_encoder

    torch.manual_seed(0)
    encoder = LiftedPointEncoder(depth=2, num_groups=8, group_size=8, lora_rank=8, lora_alpha=16, trainable="lora+tokenizer")
    for name, param in encoder.named_parameters():
        if "lora_B" in name:
            param.data.normal_(0, 0.5)
    encoder.eval()
    points, camera = torch.rand(2, 64, 3) * 0.4 - torch.tensor([0.2, -0.5, -0.1]), torch.eye(4).expand(2, 4, 4)
    reference = encoder(points, camera).tokens
    export = encoder.export()
    torch.save(export, tmp_path / "encoder.pt")
    merged = load_lifted_encoder(tmp_path / "encoder.pt", lora_rank=2, trainable="lora").eval()
    torch.testing.assert_close(merged(points, camera).tokens, reference, atol=1e-4, rtol=1e-4)
    base = "vit.blocks.0.attn.qkv.base_layer.weight"
    assert not torch.allclose(merged.state_dict()[base], export["state_dict"][base])  # the update is in the weights now
    key = next(k for k in export["state_dict"] if "blocks.1" in k and "lora_B" in k)
    export["state_dict"][key] = export["state_dict"][key].clone()
    export["state_dict"][key][0, 0] += 1.0
    torch.save(export, tmp_path / "changed.pt")
    changed = load_lifted_encoder(tmp_path / "changed.pt", lora_rank=2, trainable="lora").eval()
    assert (changed(points, camera).tokens - reference).abs().max() > 1e-3


# --- the chains, through the command line -------------------------------------------------------

def _run(argv: list[str]) -> None:
    code = main(argv)
    assert code == 0, f"lift3dvla {' '.join(argv)} exited {code}"


def _fit(config: str, data_dir: Path, task: str, *args: str) -> Path:
    """The run directory of ``lift3dvla fit -c CONFIG -c SMOKE ... --data.init_args.data_dir DIR --data.init_args.tasks TASK``."""
    smoke = _smoke(config)
    name = _yaml(smoke)["trainer"]["logger"]["init_args"]["name"]
    before = set((Path("runs/smoke") / name).glob("version_*"))
    _run(["fit", "-c", str(ROOT / config), "-c", str(ROOT / smoke), *args,
          "--data.init_args.data_dir", str(data_dir), "--data.init_args.tasks", task])
    (run,) = set((Path("runs/smoke") / name).glob("version_*")) - before
    return run


def _chain(stage1: str, stage2s: list[str], data_dir: Path, task: str, out: Path) -> None:
    encoder = _fit(stage1, data_dir, task) / "checkpoints" / "encoder.pt"
    assert encoder.is_file()
    for stage2 in stage2s:
        ckpt = _fit(stage2, data_dir, task, "--model.init_args.encoder_path", str(encoder)) / "checkpoints" / "last.ckpt"
        result = out / f"{Path(stage1).stem}-{Path(stage2).stem}.json"
        _run(["eval", "--ckpt", str(ckpt), "--out", str(result), "--no-progress",
              *(arg for k, v in SMOKE_EVAL.items() for arg in (f"--{k.replace('_', '-')}", str(v)))])
        report = json.loads(result.read_text())
        assert [(r["task"], r["steps"], r["error"]) for r in report["per_episode"]] == [(task, 5, None)], stage2


def test_paper_gcmae_then_paper_mlp_then_eval_run_on_a_cpu(rgb_store_dir, tmp_path, monkeypatch):
    """The done-when sequence: ``lift3dvla fit -c configs/gcmae/paper.yaml -c configs/smoke/tiny-gcmae.yaml
    --data.init_args.data_dir DIR --data.init_args.tasks TASK``, the same for mlp-paper.yaml (its
    smoke file tiny-mlp.yaml) with that run's encoder.pt, then ``lift3dvla eval``: bf16-mixed as CPU
    autocast, LoRA r = 8 merged under r = 2, the presets' callbacks (rollouts included)."""
    monkeypatch.setattr(sys, "argv", ["lift3dvla"])
    monkeypatch.chdir(tmp_path)
    _chain("configs/gcmae/paper.yaml", ["configs/policy/mlp-paper.yaml"], rgb_store_dir, "button-press", tmp_path)


@pytest.mark.slow
@pytest.mark.parametrize("stage1", STAGE1)
def test_every_stage1_preset_chains_into_every_stage2_preset_and_eval(stage1, rgb_store_dir, tmp_path, monkeypatch):
    monkeypatch.setattr(sys, "argv", ["lift3dvla"])
    monkeypatch.chdir(tmp_path)
    _chain(stage1, STAGE2, rgb_store_dir, "button-press", tmp_path)


# --- the sweep's smoke run ------------------------------------------------------------------------

def test_a_smoke_sweep_reads_each_stage_smoke_file_after_every_override():
    from lift3dvla.sweeps import load_sweep
    from lift3dvla.sweeps.stages import eval_args, fit_args

    sweep = smoke_sweep(load_sweep(str(ROOT / "sweeps/mask_ratio.yaml"), "paper", level="confirmation"))
    point = sweep.grid_points()[0]
    args = fit_args(sweep, point, "pretrain", seed=0, save_dir="s", trial=0, trial_id=0, encoder=None)
    smoke_at = next(i for i, a in enumerate(args) if a.endswith("configs/smoke/tiny-gcmae.yaml"))
    overrides = [i for i, a in enumerate(args) if a.startswith(("--model.", "--data."))]
    assert "--model.init_args.encoder.init_args.pretrained_path=/models/clip-vit-b16/open_clip_pytorch_model.bin" in args
    assert args[smoke_at - 1] == "-c" and overrides and max(overrides) < smoke_at  # the smoke's pretrained_path: null wins
    args = fit_args(sweep, point, "finetune", seed=0, save_dir="s", trial=0, trial_id=0, encoder="e.pt")
    assert any(a.endswith("configs/smoke/tiny-mlp.yaml") for a in args)
    evaluate = eval_args(sweep, point, "last.ckpt", "eval.json")
    assert evaluate[evaluate.index("--episodes") + 1] == "1" and evaluate[evaluate.index("--max-steps") + 1] == "5"


def test_smoke_needs_dry_run(capsys):
    from lift3dvla.cli.sweep import main as sweep_main

    with pytest.raises(SystemExit) as exit_:
        sweep_main([str(ROOT / "sweeps/mask_ratio.yaml"), "--smoke"])
    assert exit_.value.code == 2 and "--smoke goes with --dry-run" in capsys.readouterr().err


@pytest.mark.slow
def test_sweep_dry_run_smoke_runs_one_paper_cell_to_eval(rgb_store_dir, tmp_path, capsys, monkeypatch):
    from lift3dvla.cli.sweep import main as sweep_main

    monkeypatch.setattr(sys, "argv", ["lift3dvla"])
    monkeypatch.chdir(ROOT)
    data = [f"--set={stage}.data.init_args.{key}={value}" for stage in ("pretrain", "finetune")
            for key, value in (("data_dir", rgb_store_dir), ("tasks", "button-press"))]
    code = sweep_main([str(ROOT / "sweeps/mask_ratio.yaml"), "--level", "confirmation", "--preset", "paper", "--points", "0.6", "--seeds", "0",
                       "--runs-dir", str(tmp_path), "--dry-run", "--smoke", *data])
    out = capsys.readouterr()
    assert code == 0, out.err
    assert [line.split(":")[0].strip() for line in out.out.splitlines() if "smoke " in line and ": ok" in line] == \
        ["smoke pretrain", "smoke finetune", "smoke evaluate"], out.out
    assert not list(tmp_path.iterdir())  # a dry run writes nothing


# --- scripts/gpu_check.sh: the paper presets for a few steps on one GPU ----------------------------

def _gpu_check():
    import importlib.util

    spec = importlib.util.spec_from_file_location("gpu_check", ROOT / "scripts" / "gpu_check.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("preset,weights_at", [("configs/gcmae/paper.yaml", "encoder"), ("configs/policy/mlp-paper.yaml", None),
                                               ("configs/policy/vla-paper.yaml", "model")])
def test_gpu_check_keeps_each_presets_accelerator_strategy_and_weights_after_its_smoke_file(preset, weights_at, tmp_path,
                                                                                            monkeypatch):
    """What the GPU run reads after the smoke file, checked on a CPU: the preset's strategy (vla-paper's
    FSDP), and local weights at the preset's own pretrained_path, in a config that parses."""
    gpu_check = _gpu_check()
    config = _yaml(preset)
    weights = str(tmp_path / "weights") if weights_at else None
    kept = gpu_check.kept_settings(config, preset, "gpu", 1, weights)
    assert kept["trainer"]["strategy"] == config["trainer"].get("strategy", "auto")
    assert "precision" not in kept["trainer"]  # the preset's bf16-mixed, never touched by the smoke file
    if weights_at == "encoder":
        assert kept["model"]["init_args"]["encoder"]["init_args"]["pretrained_path"] == weights
    elif weights_at == "model":
        assert kept["model"]["init_args"]["llm"]["pretrained_path"] == weights
    else:
        assert "model" not in kept
    (tmp_path / "kept.yaml").write_text(yaml.safe_dump(kept))
    monkeypatch.setattr(sys, "argv", ["lift3dvla"])
    args = gpu_check.fit_args(ROOT / preset, ROOT / _smoke(preset), tmp_path / "kept.yaml", tmp_path, 5, 16)
    assert parse_fit([*args, "--model.init_args.encoder_path", "e.pt"] if weights_at != "encoder" else args) is None


@pytest.mark.slow
def test_gpu_check_runs_the_paper_chain_in_cpu_mode(tmp_path):
    """``scripts/gpu_check.sh --cpu``: collect, stage 1's encoder.pt into both stage-2 presets, bf16-mixed,
    a samples/s per stage and the closing JSON line."""
    import os
    import subprocess

    env = {**os.environ, "PYTHON": sys.executable, "GPU_CHECK_DIR": str(tmp_path), "STEPS": "2"}
    run = subprocess.run(["bash", str(ROOT / "scripts/gpu_check.sh"), "--cpu"], env=env, capture_output=True, text=True,
                         timeout=600)
    assert run.returncode == 0, run.stderr[-3000:]
    summary = json.loads(run.stdout.strip().splitlines()[-1])
    assert summary["ok"] and summary["device"] == "cpu", summary
    for stage in ("gcmae", "mlp", "vla"):
        result = json.loads((tmp_path / f"{stage}.json").read_text())
        assert (result["steps"], result["precision"], result["peak_gpu_mem_gib"]) == (2, "bf16-mixed", None), result
        assert result["samples_per_s"] > 0 and summary[f"{stage}_samples_per_s"] == pytest.approx(result["samples_per_s"], abs=1e-3)
    assert (tmp_path / "data" / "button-press.zarr").is_dir()
    assert (tmp_path / "runs/gcmae/gpu-check/checkpoints/encoder.pt").is_file()
