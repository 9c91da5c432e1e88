"""The layer-wise VLA: layer selection, heads on their layers, DDPM/DDIM, the KV cache, pretrained LLaMA
loading, and multi-task training with rollouts on real MetaWorld stores."""

from __future__ import annotations

import copy
import json
import sys
from functools import partial
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F
import yaml
from lightning.pytorch import Trainer
from lightning.pytorch.loggers import TensorBoardLogger
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
from torch.overrides import TorchFunctionMode
from transformers.models.llama.modeling_llama import LlamaRMSNorm

from lift3dvla.callbacks import RolloutEvaluation
from lift3dvla.data import ActionChunkDataModule
from lift3dvla.data.collect import CollectConfig, collect
from lift3dvla.evaluation import load_policy
from lift3dvla.models import LiftedPointEncoder, prefix_cache
from lift3dvla.models.language import LLMConfig, add_llm_lora, build_llm
from lift3dvla.models.prefix_cache import DecoderLayers, PrefixCache
from lift3dvla.models.vla import ActionLayersConfig, DiffusionConfig, LayerwiseActionModel, action_layers, step_groups
from lift3dvla.policies import VLAPolicy
from lift3dvla.training import LayerwiseVLA
from lift3dvla.training.optim import AdamWConfig

ROOT = Path(__file__).resolve().parents[1]
TASKS = ("reach", "button-press")


def tiny_encoder(**kwargs) -> LiftedPointEncoder:
    return LiftedPointEncoder(depth=1, num_groups=16, group_size=8, trainable="none", **kwargs)


DIMS = {"state_dim": 4, "action_dim": 4}  # MetaWorld's (``lift3dvla fit`` takes them from the data)
TINY_LLM = LLMConfig(layers=4, width=64, heads=4)


def tiny_vla(**kwargs) -> LayerwiseVLA:
    defaults = dict(llm=TINY_LLM, action_layers=ActionLayersConfig(count=2, stride=2), horizon=4, optimizer=AdamWConfig(lr=1e-3))
    return LayerwiseVLA(encoder=tiny_encoder(), **{**DIMS, **defaults, **kwargs})


def tiny_action_model(num_layers=2, width=32, count=4, stride=2, **kwargs) -> LayerwiseActionModel:
    llm, _ = build_llm(None, num_layers, width, 2, None, 128)
    return LayerwiseActionModel(llm, state_dim=4, action_dim=3, layers=ActionLayersConfig(count, stride), **kwargs)


@pytest.fixture(scope="module")
def two_task_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("two_tasks")
    collect(CollectConfig(tasks=TASKS, episodes=2, out=str(out), num_points=64, rgb=False))
    return out


def datamodule(store_dir, **kwargs) -> ActionChunkDataModule:
    defaults = dict(batch_size=16, num_points=64, horizon=4, val_episodes=0.0, num_workers=0, balance_tasks=True)
    return ActionChunkDataModule(str(store_dir), ",".join(TASKS), **{**defaults, **kwargs})


@pytest.mark.parametrize(
    "n, s, layers", [(4, 4, [20, 24, 28, 32]), (2, 4, [28, 32]), (1, 4, [32]), (1, 1, [32]), (4, 1, [29, 30, 31, 32])]
)
def test_action_layers_end_at_the_last_layer(n, s, layers):
    assert action_layers(32, n, s) == layers


def test_steps_split_into_consecutive_groups():
    assert [list(g) for g in step_groups(8, 4)] == [[0, 1], [2, 3], [4, 5], [6, 7]]
    assert [list(g) for g in step_groups(4, 1)] == [[0, 1, 2, 3]]


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(action_layers=ActionLayersConfig(3, 2)), "action_layers.stride \\* \\(action_layers.count - 1\\)"),  # 2 * 2 >= 4
        (dict(action_layers=ActionLayersConfig(4, 1), horizon=2), "action_layers.count=4 must be <= horizon=2"),
        (dict(action_layers=ActionLayersConfig(2, 1), horizon=3), "horizon=3 must be a multiple of action_layers.count=2"),
        (dict(execute_steps=5), "execute_steps"),
        (dict(llm=LLMConfig(layers=4, width=66, heads=4)), "llm.width=66 must be a multiple of llm.heads=4"),
        (dict(llm=LLMConfig(layers=4, width=64, heads=4, lora_rank=-1)), "llm.lora_rank must be >= 0"),
        (dict(diffusion=DiffusionConfig(train_timesteps=10, inference_steps=20)), "diffusion.inference_steps must be in"),
    ],
)
def test_bad_settings_fail_at_construction(kwargs, message):
    with pytest.raises(ValueError, match=message):
        tiny_vla(**kwargs)


def test_heads_read_the_layers_they_claim():
    torch.manual_seed(0)
    model = tiny_action_model(num_layers=32, width=32, horizon=8, count=4, stride=4).eval()
    assert model.layers == [20, 24, 28, 32]
    prefix, noisy, t = torch.randn(2, 5, 32), torch.randn(2, 8, 3), torch.tensor([10, 60])
    with torch.no_grad():
        clean = model(prefix, noisy, t)
        # Perturb the output of layer 24 (0-based module 23) for every token, before transformers records it.
        hook = model.llm.layers[23].register_forward_hook(lambda m, i, o: o + torch.randn_like(o), prepend=True)
        perturbed = model(prefix, noisy, t)
        hook.remove()
    changed = (perturbed - clean).abs().amax(dim=(0, 2))  # per step
    assert torch.all(changed[0:2] == 0), "steps of layer 20 must not see layer 24"
    assert torch.all(changed[2:] > 1e-4), "steps of layers 24, 28 and 32 must"


def test_ddim_four_steps_returns_the_overfit_training_action():
    torch.manual_seed(0)
    torch.set_num_threads(1)  # this tiny model is overhead-bound; threads only add contention
    model = tiny_action_model(horizon=4, count=2, stride=1)
    assert list(model.sample_scheduler.config.items()) and model.inference_steps == 4
    prefix, target = torch.randn(1, 6, 32), torch.rand(1, 4, 3) * 1.6 - 0.8

    def error() -> float:
        model.eval()
        return torch.stack([(model.sample(prefix, torch.Generator().manual_seed(s)) - target).abs().mean() for s in range(4)]).mean().item()

    before = error()
    model.train()
    optimizer = torch.optim.AdamW(model.parameters(), lr=3e-3)
    schedule = torch.optim.lr_scheduler.OneCycleLR(optimizer, 3e-3, total_steps=300)
    for _ in range(300):  # one sample, 64 noise draws per step
        loss = model.loss(prefix.expand(64, -1, -1), target.expand(64, -1, -1))
        optimizer.zero_grad(), loss.backward(), optimizer.step(), schedule.step()
    after = error()
    assert before > 0.2 and after < 0.06, (before, after)


@pytest.mark.parametrize("train_timesteps, inference_steps", [(100, 4), (100, 10), (50, 3), (10, 1)])
def test_ddim_steps_are_diffusers_step_bitwise(train_timesteps, inference_steps):
    model = tiny_action_model(count=1, diffusion=DiffusionConfig(train_timesteps=train_timesteps, inference_steps=inference_steps))
    scheduler, x, noise = model.sample_scheduler, torch.randn(3, 4, 3) * 2, torch.randn(inference_steps, 3, 4, 3)
    assert len(model.ddim.timesteps) == inference_steps
    expected = got = x
    for step, t in enumerate(scheduler.timesteps):
        expected, got = scheduler.step(noise[step], t, expected).prev_sample, model.ddim(step, noise[step], got)
        assert torch.equal(got, expected), (step, (got - expected).abs().max())


def _gqa_action_model() -> LayerwiseActionModel:
    """A LLaMA with 4 query heads sharing 2 key/value heads (as LLaMA-2 70B / LLaMA-3 share them)."""
    from transformers import LlamaConfig, LlamaModel

    config = LlamaConfig(vocab_size=16, hidden_size=32, intermediate_size=64, num_hidden_layers=4, num_attention_heads=4,
                         num_key_value_heads=2, max_position_embeddings=128)
    return LayerwiseActionModel(LlamaModel(config), state_dim=4, action_dim=3, layers=ActionLayersConfig(2, 2))


def _lora_action_model() -> LayerwiseActionModel:
    """LoRA on the attention projections (peft's modules in place of q/k/v/o), its B matrices non-zero."""
    llm, _ = build_llm(None, 4, 32, 2, None, 128)
    add_llm_lora(llm, 2)
    for name, param in llm.named_parameters():
        if "lora_B" in name:
            torch.nn.init.normal_(param, std=0.5)
    return LayerwiseActionModel(llm, state_dim=4, action_dim=3, layers=ActionLayersConfig(2, 2))


class AttentionQueries(TorchFunctionMode):
    """The query rows of every ``scaled_dot_product_attention`` call: transformers' (its sdpa attention)
    and the prefix cache's alike, whether their projections run as modules or as fused matrices."""

    def __init__(self) -> None:
        super().__init__()
        self.rows: list[int] = []

    def __torch_function__(self, func, types, args=(), kwargs=None):
        if func is F.scaled_dot_product_attention:
            self.rows.append(args[0].shape[-2])
        return func(*args, **(kwargs or {}))


@pytest.mark.parametrize("build", [partial(tiny_action_model, num_layers=4, horizon=4, count=2, stride=2),
                                   partial(tiny_action_model, num_layers=5, horizon=4, count=4, stride=1), _gqa_action_model,
                                   _lora_action_model],
                         ids=["layers-2-4", "layers-2-3-4-5", "grouped-kv-heads", "lora"])
def test_cached_and_uncached_sampling_agree_and_the_prefix_runs_once(build):
    torch.manual_seed(0)
    model = build().eval()
    prefix = torch.randn(3, 20, 32)
    with AttentionQueries() as cached_queries:
        cached = model.sample(prefix, torch.Generator().manual_seed(1), use_cache=True)
    with AttentionQueries() as uncached_queries:
        uncached = model.sample(prefix, torch.Generator().manual_seed(1), use_cache=False)
    torch.testing.assert_close(cached, uncached, atol=1e-5, rtol=1e-5)
    # The prefix ran once, through the layers below the top action layer; the top one and every later
    # step attended from the 5 suffix rows alone.
    depth, layers = max(model.layers), model.llm.config.num_hidden_layers
    assert cached_queries.rows == [25] * (depth - 1) + [5] + [5] * depth * 3 and uncached_queries.rows == [25] * layers * 4
    assert cached.abs().max() <= 1.0  # samples stay in the normaliser's range


def _varied_norms(model: LayerwiseActionModel) -> LayerwiseActionModel:
    """RMSNorm weights away from their initial ones, so that folding them into the fused matrices shows."""
    for module in model.llm.modules():
        if isinstance(module, LlamaRMSNorm):
            torch.nn.init.normal_(module.weight, 1.0, 0.3)
    return model


def _cache_rows(model: LayerwiseActionModel, decoder: DecoderLayers, prefix: torch.Tensor, suffixes: torch.Tensor) -> list:
    cache = PrefixCache(model.llm, model.layers, prefix.shape[1], suffixes.shape[2], decoder)
    return [cache.prefill(torch.cat([prefix, suffixes[0]], dim=1))] + [cache.step(suffix) for suffix in suffixes[1:]]


class _WrappedLinear(torch.nn.Linear):
    """An ``nn.Linear`` subclass, as an adapter library's would be: its forward is not known to be plain."""


@pytest.mark.parametrize("fallback", ["every-layer", "one-projection"])
def test_fused_layers_match_their_modules(fallback, monkeypatch):
    """The fused matrices (norm weights folded in, one product for q/k/v and one for gate/up, transposed)
    against the layers' own modules, to float32 rounding; and the fallback runs the modules."""
    torch.manual_seed(0)
    model = _varied_norms(tiny_action_model(num_layers=4, horizon=4, count=2, stride=2)).eval()
    prefix, suffixes = torch.randn(2, 20, 32), torch.randn(3, 2, 5, 32)
    calls: list[int] = []
    for layer in model.llm.layers:
        layer.self_attn.k_proj.register_forward_hook(lambda module, inputs, output: calls.append(1))
    fused = _cache_rows(model, DecoderLayers(), prefix, suffixes)
    assert not calls  # the fused path calls no projection module
    if fallback == "every-layer":
        monkeypatch.setattr(prefix_cache, "FUSE_MAX_PARAMETERS", 0)
    else:
        attention = model.llm.layers[1].self_attn
        wrapped = _WrappedLinear(attention.k_proj.in_features, attention.k_proj.out_features, bias=False)
        wrapped.load_state_dict(attention.k_proj.state_dict())
        wrapped.register_forward_hook(lambda module, inputs, output: calls.append(1))
        attention.k_proj = wrapped
    modules = _cache_rows(model, DecoderLayers(), prefix, suffixes)
    assert len(calls) == (4 * 3 if fallback == "every-layer" else 3)  # the fallback's k_proj ran at every step
    for fused_rows, module_rows in zip(fused, modules):
        for got, expected in zip(fused_rows, module_rows):
            torch.testing.assert_close(got, expected, atol=1e-6, rtol=1e-6)


def _adamw_step(model: LayerwiseActionModel) -> None:
    optimizer = torch.optim.AdamW(model.parameters(), lr=0.05)
    model.loss(torch.randn(2, 20, 32), torch.rand(2, 4, 3) * 2 - 1).backward()
    optimizer.step()


def _load_other_weights(model: LayerwiseActionModel) -> None:
    other = _varied_norms(tiny_action_model(num_layers=4, horizon=4, count=2, stride=2))
    model.llm.load_state_dict(other.llm.state_dict())


def _add_lora(model: LayerwiseActionModel) -> None:
    add_llm_lora(model.llm, 2)
    for name, param in model.llm.named_parameters():
        if "lora_B" in name:
            torch.nn.init.normal_(param, std=0.5)


@pytest.mark.parametrize("change", [_adamw_step, _load_other_weights, _add_lora], ids=["optimizer-step", "load-state-dict", "lora-added"])
def test_fused_copies_follow_the_weights(change):
    """Sampling keeps the fused matrices across chunks; once the weights (or the modules) change, the
    cache's rows match full passes over the new ones instead of running stale copies. (Rows, not actions:
    DDIM's first step, (x - sqrt(1 - a) noise) / sqrt(a) at t = 99, magnifies the noise's rounding ~2000x.)"""
    torch.manual_seed(0)
    model = _varied_norms(tiny_action_model(num_layers=4, horizon=4, count=2, stride=2))
    prefix, suffixes = torch.randn(2, 20, 32), torch.randn(3, 2, 5, 32)
    model.eval().sample(prefix)  # builds the copies
    layers = model.cache_layers.layers
    model.sample(prefix)
    assert model.cache_layers.layers is layers  # kept while nothing changed
    change(model.train())
    rows = _cache_rows(model.eval(), model.cache_layers, prefix, suffixes)
    assert model.cache_layers.layers is not layers
    with torch.no_grad():
        for suffix, suffix_rows in zip(suffixes, rows):
            full = model.llm(inputs_embeds=torch.cat([prefix, suffix], dim=1), output_hidden_states=True).hidden_states
            for layer, got in zip(model.layers, suffix_rows):
                torch.testing.assert_close(got, full[layer][:, 20:], atol=1e-5, rtol=1e-5)
    copied = copy.deepcopy(model)  # builds its own copies from its own weights
    for copied_rows, suffix_rows in zip(_cache_rows(copied, copied.cache_layers, prefix, suffixes), rows):
        for got, expected in zip(copied_rows, suffix_rows):
            torch.testing.assert_close(got, expected, atol=0, rtol=0)
    assert copied.cache_layers.layers[0].projections is not model.cache_layers.layers[0].projections


def test_prefix_cache_steps_match_full_passes_layer_by_layer():
    """Every action layer's suffix rows, at every step, against a full pass over [prefix | that suffix]."""
    torch.manual_seed(0)
    model = tiny_action_model(num_layers=4, horizon=4, count=2, stride=2).eval()
    prefix, suffixes = torch.randn(2, 20, 32), torch.randn(3, 2, 5, 32)
    cache = PrefixCache(model.llm, model.layers, prefix_length=20, suffix_length=5)
    with pytest.raises(RuntimeError, match="before prefill"):
        cache.step(suffixes[0])
    with pytest.raises(ValueError, match="prefill takes P \\+ S = 25 tokens, got 24"):
        cache.prefill(torch.cat([prefix, suffixes[0, :, 1:]], dim=1))
    with torch.no_grad():
        for step, suffix in enumerate(suffixes):
            rows = cache.prefill(torch.cat([prefix, suffix], dim=1)) if step == 0 else cache.step(suffix)
            full = model.llm(inputs_embeds=torch.cat([prefix, suffix], dim=1), output_hidden_states=True).hidden_states
            for layer, got in zip(model.layers, rows):
                torch.testing.assert_close(got, full[layer][:, 20:], atol=1e-5, rtol=1e-5)


def _save_tiny_llama(folder: Path, words: list[str]) -> None:
    from tokenizers import Tokenizer, models, pre_tokenizers
    from transformers import LlamaConfig, LlamaForCausalLM, PreTrainedTokenizerFast

    vocab = {w: i for i, w in enumerate(["<pad>", "<unk>", "</s>", *sorted(set(words))])}
    backend = Tokenizer(models.WordLevel(vocab, unk_token="<unk>"))
    backend.pre_tokenizer = pre_tokenizers.Whitespace()
    tokenizer = PreTrainedTokenizerFast(tokenizer_object=backend, pad_token="<pad>", unk_token="<unk>", eos_token="</s>")
    config = LlamaConfig(vocab_size=len(vocab), hidden_size=32, intermediate_size=64, num_hidden_layers=3,
                         num_attention_heads=2, num_key_value_heads=2, max_position_embeddings=256)
    LlamaForCausalLM(config).save_pretrained(folder)
    tokenizer.save_pretrained(folder)


def test_a_saved_llama_loads_through_pretrained_path(tmp_path):
    from transformers import LlamaForCausalLM

    folder = tmp_path / "tiny-llama"
    _save_tiny_llama(folder, "press the button from the front".split())
    vla = VLAPolicy(tiny_encoder(), llm=LLMConfig(pretrained_path=str(folder), max_instruction_tokens=8),
                    action_layers=ActionLayersConfig(3, 1), horizon=3, **DIMS)
    saved = LlamaForCausalLM.from_pretrained(folder).model.state_dict()
    loaded = vla.action_model.llm.state_dict()
    assert vla.action_model.llm.config.num_hidden_layers == 3 and vla.action_model.layers == [1, 2, 3]
    assert all(torch.equal(saved[k], loaded[k]) for k in saved)
    ids = vla.instruction_tokenizer(["press the button"])[0].tolist()
    assert ids[:3] == [vla.instruction_tokenizer.tokenizer.convert_tokens_to_ids(w) for w in ("press", "the", "button")]
    assert ids[3:] == [0] * 5  # padded with the tokenizer's pad id

    for f in folder.glob("tokenizer*"):
        f.unlink()
    with pytest.raises(ValueError, match="pretrained_path .* has no tokenizer"):
        VLAPolicy(tiny_encoder(), llm=LLMConfig(pretrained_path=str(folder)), action_layers=ActionLayersConfig(1), **DIMS)
    for f in folder.glob("*.safetensors"):
        f.unlink()
    with pytest.raises(ValueError, match="pretrained_path .* has no weights"):
        VLAPolicy(tiny_encoder(), llm=LLMConfig(pretrained_path=str(folder)), action_layers=ActionLayersConfig(1), **DIMS)


def test_instruction_longer_than_the_context_fails_before_training(two_task_dir, tmp_path):
    vla = tiny_vla(llm=LLMConfig(layers=4, width=64, heads=4, max_instruction_tokens=10))
    trainer = Trainer(accelerator="cpu", max_steps=1, logger=False, default_root_dir=tmp_path, enable_progress_bar=False)
    with pytest.raises(ValueError, match="longer than llm.max_instruction_tokens=10"):
        trainer.fit(vla, datamodule=datamodule(two_task_dir))
    assert trainer.global_step == 0


def test_multitask_fit_logs_rollouts_per_task_and_reloads(two_task_dir, tmp_path):
    torch.manual_seed(0)
    vla = tiny_vla()
    callback = RolloutEvaluation(every_n_epochs=1, episodes=1, max_steps=8, workers=0, run_at_fit_end=False)
    trainer = Trainer(accelerator="cpu", max_epochs=1, limit_train_batches=4, log_every_n_steps=1, logger=TensorBoardLogger(tmp_path, name="tb"),
                      enable_checkpointing=False, enable_progress_bar=False, callbacks=[callback])
    trainer.fit(vla, datamodule=datamodule(two_task_dir))
    scalars = set(EventAccumulator(str(tmp_path / "tb/version_0")).Reload().Tags()["scalars"])
    assert {"train/loss", "rollout/success_mean", *(f"rollout/success/{t}" for t in TASKS)} <= scalars
    assert vla.policy.trained_tasks == list(TASKS)

    path = tmp_path / "vla.ckpt"
    trainer.save_checkpoint(path)
    loaded = load_policy(path)
    dm = datamodule(two_task_dir)
    dm.setup("fit")
    batch = next(iter(dm.train_dataloader()))
    vla.eval(), vla.policy.reset(), loaded.reset()
    torch.testing.assert_close(loaded.predict_action_chunk(batch), vla.policy.predict_action_chunk(batch))


def test_vla_cpu_config_trains_and_evaluates_through_the_cli(two_task_dir, tmp_path, capsys, monkeypatch):
    from lift3dvla.cli import main

    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "argv", ["lift3dvla"])  # LightningCLI warns when given args beside pytest's argv
    config = yaml.safe_load((ROOT / "configs/policy/vla-cpu.yaml").read_text())
    rollout = config["trainer"]["callbacks"][0]["init_args"]
    rollout.update(episodes=1, max_steps=5, workers=0)
    (tmp_path / "vla.yaml").write_text(yaml.safe_dump(config))
    encoder = tmp_path / "encoder.pt"
    tiny_encoder().save_export(encoder)
    assert main(["fit", "-c", str(tmp_path / "vla.yaml"), f"--model.init_args.encoder_path={encoder}",
                 "--model.init_args.llm.layers=2", "--model.init_args.llm.width=64", "--model.init_args.action_layers.count=1",
                 f"--data.init_args.data_dir={two_task_dir}", f"--data.init_args.tasks={','.join(TASKS)}",
                 "--data.init_args.num_points=64", "--data.init_args.num_workers=0", "--data.init_args.val_episodes=0",
                 "--trainer.max_steps=2", "--trainer.enable_progress_bar=false"]) == 0, capsys.readouterr().err[-3000:]
    ckpt = tmp_path / "runs/policy-vla-cpu/version_0/checkpoints/last.ckpt"
    out = tmp_path / "eval.json"
    assert main(["eval", "--ckpt", str(ckpt), "--episodes", "1", "--seeds", "0,1", "--max-steps", "5", "--workers", "0",
                 "--out", str(out), "--no-progress"]) == 0, capsys.readouterr().err[-3000:]
    report = json.loads(out.read_text())
    assert set(report["per_task"]) == set(TASKS) and len(report["per_episode"]) == 4


def test_paper_config_names_fsdp_over_llama_layers():
    from jsonargparse import ArgumentParser
    from lightning.pytorch.strategies import FSDPStrategy, Strategy
    from transformers.models.llama.modeling_llama import LlamaDecoderLayer

    config = yaml.safe_load((ROOT / "configs/policy/vla-paper.yaml").read_text())
    parser = ArgumentParser()
    parser.add_argument("--strategy", type=Strategy)
    strategy = parser.instantiate_classes(parser.parse_object({"strategy": config["trainer"]["strategy"]})).strategy
    assert isinstance(strategy, FSDPStrategy)
    assert LlamaDecoderLayer in strategy.kwargs["auto_wrap_policy"]._module_classes
    model = config["model"]["init_args"]
    assert (model["action_layers"], model["horizon"], model["optimizer"]["lr"]) == ({"count": 4, "stride": 4}, 4, 1e-4)
    assert action_layers(32, model["action_layers"]["count"], model["action_layers"]["stride"]) == [20, 24, 28, 32]
