"""bf16-mixed on CPU (issue #15): CPU detection, the Bf16WhereSupported plugin, losses and Chamfer in
float32 under autocast, bf16 against fp32 on fixed batches for GC-MAE and both policies, and bf16 fits
with EMA and precise BN whose checkpoints evaluate."""

from __future__ import annotations

import contextlib
import logging
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F
import yaml
from lightning.pytorch import LightningDataModule, LightningModule, Trainer
from lightning.pytorch.callbacks import EMAWeightAveraging
from lightning.pytorch.cli import LightningCLI

from lift3dvla.callbacks import PreciseBatchNorm
from lift3dvla.data import ActionChunkDataModule, GeometryDataModule
from lift3dvla.evaluation import evaluate, load_policy
from lift3dvla.geometry import chamfer_l2, gather_groups
from lift3dvla.models import LiftedPointEncoder
from lift3dvla.models.heads import masked_mse
from lift3dvla.models.language import LLMConfig
from lift3dvla.models.vla import ActionLayersConfig
from lift3dvla.policies import MLPPolicy, VLAPolicy
from lift3dvla.training import GCMAE, LayerwiseVLA, SingleTaskPolicy
from lift3dvla.training import precision as precision_module
from lift3dvla.training.precision import Bf16Support, Bf16WhereSupported, cpu_bf16_autocast, cpu_bf16_support, cpu_flags

ROOT = Path(__file__).resolve().parents[1]

log = logging.getLogger(__name__)
BF16 = torch.bfloat16
# bf16 against fp32 on the same weights and batch (bfloat16 rounds to 2^-9 = 0.2% relative per op).
# Measured here (2026-12, AMX CPU): losses within 0.02% (GC-MAE), 0.6% (MLP policy), 0.01% (VLA);
# gradient cosine 1.0000, 0.96, 1.0000. The bounds leave room for other seeds and CPUs.
LOSS_RTOL = 0.01
GRAD_COSINE = 0.99
# The MLP policy's BatchNorm head divides the pooled features by their spread over the batch, ~9% of
# their size here, so the bf16 matmuls' rounding of the features (0.35% of them) is ~4% of what the head
# sees: cosine 0.96, still far closer than two batches' fp32 gradients are to each other (0.29).
POLICY_GRAD_COSINE = 0.9


DIMS = {"state_dim": 4, "action_dim": 4}
VLA = {"llm": LLMConfig(layers=4, width=64, heads=4), "action_layers": ActionLayersConfig(count=2, stride=2), "horizon": 4}


def encoder(**kwargs) -> LiftedPointEncoder:
    """Small, but with the blocks and widths where bf16 rounding would show: 2 blocks of ViT-tiny's width."""
    return LiftedPointEncoder(depth=2, num_groups=16, group_size=8, **kwargs)


def first_batch(datamodule) -> dict:
    datamodule.setup("fit")
    return next(iter(datamodule.train_dataloader()))


@pytest.fixture(scope="module")
def geometry_batch(small_store_dir) -> dict:
    return first_batch(GeometryDataModule(str(small_store_dir), "reach", batch_size=8, num_points=64, val_episodes=0.0))


@pytest.fixture(scope="module")
def action_datamodule(small_store_dir) -> ActionChunkDataModule:
    dm = ActionChunkDataModule(str(small_store_dir), "reach", batch_size=16, num_points=64, horizon=4, val_episodes=0.0)
    dm.setup("fit")
    return dm


def with_normalizers(policy, datamodule):
    states, actions = datamodule.training_frames()
    policy.state_normalizer.fit(states)
    policy.action_normalizer.fit(actions)
    return policy


def loss_and_grads(module, loss_fn, bf16: bool, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """The loss and the flattened gradient of every trainable parameter, the random draws (masks,
    noise, timesteps) fixed by ``seed``, in bf16-mixed as Bf16WhereSupported runs it, or in fp32."""
    module.zero_grad(set_to_none=True)
    torch.manual_seed(seed)
    with cpu_bf16_autocast() if bf16 else contextlib.nullcontext():
        loss = loss_fn()
    loss.backward()
    grads = torch.cat([p.grad.flatten() for p in module.parameters() if p.requires_grad and p.grad is not None])
    return loss.detach(), grads


def assert_bf16_close_to_fp32(module, loss_fn, grad_cosine: float = GRAD_COSINE) -> None:
    loss32, grad32 = loss_and_grads(module, loss_fn, bf16=False)
    loss16, grad16 = loss_and_grads(module, loss_fn, bf16=True)
    cosine = F.cosine_similarity(grad16, grad32, dim=0)
    log.info("%s: loss fp32 %.6f bf16 %.6f, gradient cosine %.4f", type(module).__name__, loss32, loss16, cosine)
    assert loss16.dtype == torch.float32
    assert abs(loss16 - loss32) <= LOSS_RTOL * abs(loss32), (loss16.item(), loss32.item())
    assert cosine >= grad_cosine
    assert not torch.equal(loss16, loss32), "autocast changed nothing: the comparison would prove nothing"


class MSERecorder:
    """Stands in for F.mse_loss and records what enters it: the inputs' dtypes and whether autocast is on."""

    def __init__(self) -> None:
        self.calls: list[tuple[torch.dtype, torch.dtype, bool]] = []
        self.mse_loss = F.mse_loss

    def __call__(self, input, target, *args, **kwargs):
        self.calls.append((input.dtype, target.dtype, torch.is_autocast_enabled("cpu")))
        return self.mse_loss(input, target, *args, **kwargs)


# --- detection and the plugin ---------------------------------------------------------------------

X86_CPUINFO = "processor\t: 0\nvendor_id\t: GenuineIntel\nflags\t\t: fpu sse avx2 avx512f avx512_bf16 amx_bf16 amx_tile\n\nprocessor\t: 1\n"
ARM_CPUINFO = "processor\t: 0\nFeatures\t: fp asimd sve bf16 i8mm\nCPU implementer\t: 0x41\n"


def test_cpu_flags_are_read_from_cpuinfo_of_either_architecture(tmp_path):
    x86, arm = tmp_path / "x86", tmp_path / "arm"
    x86.write_text(X86_CPUINFO), arm.write_text(ARM_CPUINFO)
    assert {"avx512_bf16", "amx_bf16", "avx2"} <= cpu_flags(x86)
    assert "bf16" in cpu_flags(arm)
    assert cpu_flags(tmp_path / "missing") is None


@pytest.mark.parametrize("flags, native, named", [
    ({"avx2", "avx512f", "avx512_bf16", "amx_bf16"}, True, "amx_bf16, avx512_bf16"),
    ({"asimd", "bf16"}, True, "bf16"),
    ({"avx2", "avx512f"}, False, "none of amx_bf16"),
    (None, False, "no /proc/cpuinfo"),
])
def test_cpu_bf16_support_reads_the_flags_and_names_them(flags, native, named, monkeypatch):
    if flags is None:  # a machine without /proc/cpuinfo
        monkeypatch.setattr(precision_module, "cpu_flags", lambda: None)
    support = cpu_bf16_support(flags, capability="AVX512")
    assert support.native is native
    assert named in support.reason and "ATen CPU capability AVX512" in support.reason


def test_this_machines_detection_agrees_with_its_cpuinfo():
    flags = cpu_flags() or set()
    assert cpu_bf16_support().native == bool(flags & {"amx_bf16", "avx512_bf16", "bf16"})
    assert torch.backends.cpu.get_cpu_capability() in cpu_bf16_support().reason


@pytest.mark.parametrize("native", [True, False])
def test_bf16_where_supported_follows_the_cpu_and_says_so(native, monkeypatch):
    monkeypatch.setattr(precision_module, "cpu_bf16_support", lambda: Bf16Support(native, "CPU flags (test)"))
    said: list[str] = []  # recorded at the call: Lightning's logger may not propagate to caplog, by import order
    monkeypatch.setattr(precision_module, "rank_zero_info", said.append)
    plugin = Bf16WhereSupported()
    want = "bf16-mixed" if native else "32-true"
    assert any(f"training in {want} (CPU flags (test))" in line for line in said), said
    q = torch.randn(2, 3, 5, 8)
    with plugin.forward_context():
        assert torch.is_autocast_enabled("cpu") is native
        assert (torch.ones(2, 2) @ torch.ones(2, 2)).dtype == (BF16 if native else torch.float32)
        attention = F.scaled_dot_product_attention(q, q, q)
    assert attention.dtype == (BF16 if native else torch.float32)
    torch.testing.assert_close(attention, F.scaled_dot_product_attention(q, q, q).to(attention.dtype), rtol=0, atol=0)
    trainer = Trainer(accelerator="cpu", plugins=[plugin], logger=False, enable_checkpointing=False)
    assert trainer.precision == want


@pytest.mark.filterwarnings("ignore:LightningCLI's args parameter", "ignore:No seed found")
def test_the_plugin_parses_from_a_preset_through_lightning_cli(small_store_dir, tmp_path):
    """What a preset line ``trainer.plugins: [{class_path: ...Bf16WhereSupported}]`` builds, in Lightning's own
    CLI (``lift3dvla fit`` and the sweeps' override check are LightningCLIs)."""
    cli = LightningCLI(LightningModule, LightningDataModule, subclass_mode_model=True, subclass_mode_data=True, args=[
        "--model=lift3dvla.training.GCMAE", "--data=lift3dvla.data.GeometryDataModule",
        f"--data.init_args.data_dir={small_store_dir}", "--data.init_args.tasks=reach",
        "--trainer.accelerator=cpu", "--trainer.logger=false", f"--trainer.default_root_dir={tmp_path}",
        "--trainer.plugins=lift3dvla.training.precision.Bf16WhereSupported",
    ], run=False)
    assert isinstance(cli.trainer.precision_plugin, Bf16WhereSupported)
    assert cli.trainer.precision == ("bf16-mixed" if cpu_bf16_support().native else "32-true")


@pytest.mark.parametrize("preset", ["configs/gcmae/cpu.yaml", "configs/policy/mlp-cpu.yaml", "configs/policy/vla-cpu.yaml"])
def test_the_cpu_presets_train_in_bf16_where_the_cpu_has_it_and_plugins_null_is_float32(preset, tmp_path):
    """The CPU presets' trainer settings (accelerator, devices, plugins) built as LightningCLI builds them."""
    from jsonargparse import ArgumentParser

    settings = {key: yaml.safe_load((ROOT / preset).read_text())["trainer"].get(key) for key in ("accelerator", "devices", "plugins")}
    parser = ArgumentParser()
    parser.add_class_arguments(Trainer, "trainer", fail_untyped=False)
    quiet = {"logger": False, "enable_checkpointing": False, "default_root_dir": str(tmp_path)}
    for override, want in ((settings, "bf16-mixed" if cpu_bf16_support().native else "32-true"), ({**settings, "plugins": None}, "32-true")):
        trainer = parser.instantiate_classes(parser.parse_object({"trainer": {**override, **quiet}})).trainer
        assert trainer.precision == want, (preset, override)


# --- losses in float32 under autocast -------------------------------------------------------------

def test_chamfer_under_autocast_is_float32_exact_where_a_bf16_matmul_is_not():
    torch.manual_seed(0)
    target = 0.1 * torch.randn(512, 8, 3)
    pred = (target + 0.005 * torch.randn_like(target)).to(BF16).float().requires_grad_()  # a bf16 head's output
    reference = chamfer_l2(pred.double(), target.double())
    (grad_reference,) = torch.autograd.grad(reference, pred)
    with torch.autocast("cpu", dtype=BF16):
        loss = chamfer_l2(pred, target)
        naive = (pred.pow(2).sum(-1, keepdim=True) + target.pow(2).sum(-1).unsqueeze(1) - 2 * pred @ target.transpose(1, 2))
    (grad,) = torch.autograd.grad(loss, pred)
    assert loss.dtype == torch.float32
    torch.testing.assert_close(loss.double(), reference, rtol=1e-5, atol=0)
    torch.testing.assert_close(grad, grad_reference, rtol=1e-4, atol=1e-9)
    # What the same expanded form gives with autocast's bf16 matmul: far outside the tolerance above.
    naive = naive.clamp_min(0).float()
    naive_loss = (naive.min(2).values.mean(1) + naive.min(1).values.mean(1)).mean()
    assert abs(naive_loss - reference) > 0.05 * reference


def test_masked_mse_under_autocast_sees_float32_with_autocast_off(monkeypatch):
    recorder = MSERecorder()
    monkeypatch.setattr(F, "mse_loss", recorder)
    pred, target, mask = torch.randn(4, 2, 3), torch.randn(4, 2, 3), torch.tensor([[1, 1], [1, 0], [1, 1], [0, 0]])
    with torch.autocast("cpu", dtype=BF16):
        loss = masked_mse(pred.to(BF16), target, mask)
    assert recorder.calls == [(torch.float32, torch.float32, False)]
    expected = ((pred.to(BF16).float() - target).pow(2) * mask[..., None]).sum() / (mask.sum() * 3)
    torch.testing.assert_close(loss, expected)


def test_attention_runs_in_float32_inside_the_plugins_autocast(geometry_batch):
    q, k, v = (torch.randn(4, 8, 33, 24).to(BF16) for _ in range(3))
    with cpu_bf16_autocast() as attention:
        out = F.scaled_dot_product_attention(q, k, v)
        with torch.autocast("cpu", enabled=False):  # where autocast is off, attention is left alone
            F.scaled_dot_product_attention(q.float(), k.float(), v.float())
    assert attention.calls == 1 and out.dtype == BF16
    torch.testing.assert_close(out, F.scaled_dot_product_attention(q.float(), k.float(), v.float()).to(BF16), rtol=0, atol=0)
    # Every attention layer of a model is caught: timm's (the encoder's and both GC-MAE decoders') ...
    gcmae = GCMAE(encoder=encoder(), decoder_depth=1, decoder_heads=4)
    with torch.no_grad(), cpu_bf16_autocast() as attention:
        gcmae(geometry_batch)
    assert attention.calls == 2 + 1 + 1
    # ... and transformers' LLaMA layers.
    vla = VLAPolicy(encoder(trainable="none"), **DIMS, **VLA)
    with torch.no_grad(), cpu_bf16_autocast() as attention:
        vla.action_model(torch.randn(2, 10, 64), torch.randn(2, 4, 4), torch.tensor([3, 50]))
    assert attention.calls == 4


# --- bf16 against fp32 on a fixed batch -------------------------------------------------------------

def test_gcmae_bf16_matches_fp32_and_scores_its_bf16_predictions_in_float32(geometry_batch):
    torch.manual_seed(0)
    module = GCMAE(encoder=encoder(), decoder_depth=2, decoder_heads=4)
    batch = geometry_batch
    assert_bf16_close_to_fp32(module, lambda: module(batch).loss)
    with torch.no_grad(), torch.autocast("cpu", dtype=BF16):
        out = module(batch)
        frames = module.model.group(batch["point_cloud"], batch["next_point_cloud"])
    assert out.static_pred.dtype == BF16 and out.dynamic_pred is not None  # the decoders ran in bf16
    # The losses are the float32 Chamfer of those bf16 predictions (a bf16 Chamfer is ~1e-3 to 0.5 off).
    masked = gather_groups(frames.neighborhoods, out.mask.masked).flatten(0, 1)
    static = chamfer_l2(out.static_pred.flatten(0, 1).double(), masked.double())
    future = gather_groups(frames.future, out.mask.visible).flatten(0, 1)
    dynamic = chamfer_l2(out.dynamic_pred.flatten(0, 1).double(), future.double())
    assert out.static.dtype == out.dynamic.dtype == out.loss.dtype == torch.float32
    torch.testing.assert_close(out.static.double(), static, rtol=1e-5, atol=0)
    torch.testing.assert_close(out.dynamic.double(), dynamic, rtol=1e-5, atol=0)


def test_single_task_policy_bf16_matches_fp32_with_its_mse_in_float32(action_datamodule, monkeypatch):
    torch.manual_seed(0)
    policy = with_normalizers(MLPPolicy(encoder(trainable="all"), pooling="mean_max", horizon=4, execute_steps=1, **DIMS),
                              action_datamodule)
    batch = next(iter(action_datamodule.train_dataloader()))
    assert_bf16_close_to_fp32(policy, lambda: policy.compute_loss(batch), grad_cosine=POLICY_GRAD_COSINE)
    recorder = MSERecorder()
    monkeypatch.setattr(F, "mse_loss", recorder)
    with torch.autocast("cpu", dtype=BF16):
        assert policy.head(policy.features(batch)).dtype == BF16  # the head's output is bf16 ...
        policy.compute_loss(batch)
    assert recorder.calls == [(torch.float32, torch.float32, False)]  # ... its loss is not


def test_layerwise_vla_bf16_matches_fp32_with_its_mse_in_float32(action_datamodule, monkeypatch):
    torch.manual_seed(0)
    vla = with_normalizers(VLAPolicy(encoder(trainable="none"), **DIMS, **VLA), action_datamodule)
    batch = next(iter(action_datamodule.train_dataloader()))
    assert_bf16_close_to_fp32(vla, lambda: vla.compute_loss(batch))
    recorder = MSERecorder()
    monkeypatch.setattr(F, "mse_loss", recorder)
    with torch.autocast("cpu", dtype=BF16):
        vla.compute_loss(batch)
    assert recorder.calls == [(torch.float32, torch.float32, False)]


# --- bf16 fits: EMA, precise BN, checkpoints that evaluate ------------------------------------------

def bf16_trainer(tmp_path, max_steps: int, callbacks=(), **kwargs) -> Trainer:
    kwargs = {"precision": "bf16-mixed", **kwargs}
    return Trainer(accelerator="cpu", max_steps=max_steps, logger=False, callbacks=list(callbacks),
                   enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False,
                   default_root_dir=tmp_path, limit_val_batches=1, **kwargs)


def assert_float32_weights(module) -> None:
    tensors = {**dict(module.named_parameters()), **{k: v for k, v in module.named_buffers() if v.is_floating_point()}}
    assert {v.dtype for v in tensors.values()} == {torch.float32}
    assert all(bool(torch.isfinite(v).all()) for v in tensors.values())


def test_gcmae_fits_in_bf16(small_store_dir, tmp_path):
    module = GCMAE(encoder=encoder(), decoder_depth=1, decoder_heads=4, reference_batches=1, reference_steps=10)
    datamodule = GeometryDataModule(str(small_store_dir), "reach", batch_size=8, num_points=64, val_episodes=0.34)
    trainer = bf16_trainer(tmp_path, 3)
    trainer.fit(module, datamodule=datamodule)
    assert trainer.precision == "bf16-mixed" and torch.isfinite(trainer.callback_metrics["train/loss"])
    assert_float32_weights(module)
    metrics = trainer.validate(module, datamodule=datamodule, verbose=False)[0]  # validation under autocast too
    assert all(torch.isfinite(torch.tensor(metrics[key])) for key in ("val/loss", "val/static_reference", "val/dynamic_copy_reference"))


@pytest.mark.filterwarnings("ignore:You're using the WeightAveraging callback")
def test_policy_fits_in_bf16_with_ema_and_precise_bn_and_its_checkpoint_evaluates(small_store_dir, tmp_path, monkeypatch):
    """EMA copies the module before its setup fits the policy's normalisers (the module's
    ``configure_model`` does it first); precise BN recomputes the statistics with a float32 forward,
    the one rollouts run; the checkpoint holds the averaged float32 weights and evaluates."""
    torch.manual_seed(0)
    module = SingleTaskPolicy(encoder=encoder(trainable="all"), pooling="mean_max", hidden_dim=32, **DIMS)
    policy = module.policy
    autocast_on: list[bool] = []
    compute_loss = policy.compute_loss
    monkeypatch.setattr(policy, "compute_loss", lambda batch: autocast_on.append(torch.is_autocast_enabled("cpu")) or compute_loss(batch))
    ema, precise_bn = EMAWeightAveraging(decay=0.9), PreciseBatchNorm(num_batches=2)
    datamodule = ActionChunkDataModule(str(small_store_dir), "reach", batch_size=16, num_points=64, horizon=1, val_episodes=0.34)
    trainer = bf16_trainer(tmp_path, -1, [ema, precise_bn], max_epochs=1, limit_train_batches=3,
                           precision=None, plugins=[Bf16WhereSupported(force=True)])  # the presets' way, on any CPU
    trainer.fit(module, datamodule=datamodule)
    assert trainer.precision == "bf16-mixed" and torch.isfinite(trainer.callback_metrics["train/loss"])
    # the sanity check's validation batch (the averaged copy's normalisers loaded), 3 training steps in bf16,
    # precise BN's 2 batches in float32, the epoch's validation batch in bf16
    assert autocast_on == [True] + [True] * 3 + [False] * 2 + [True]
    assert int(ema._average_model.n_averaged) == 3
    assert_float32_weights(policy)
    path = tmp_path / "policy.ckpt"
    trainer.save_checkpoint(path)
    reloaded = load_policy(path)
    assert_float32_weights(reloaded)
    averaged = ema._average_model.module.policy.state_dict()
    assert all(torch.equal(value, averaged[name]) for name, value in reloaded.state_dict().items())
    results = evaluate(str(path), ["reach"], [0], 1, workers=0, max_steps=5, progress=False)
    assert len(results) == 1 and results[0].error is None


def test_vla_fits_in_bf16_and_its_checkpoint_plans_in_float32(small_store_dir, tmp_path):
    torch.manual_seed(0)
    vla = LayerwiseVLA(encoder=encoder(trainable="none"), **DIMS, **VLA)
    datamodule = ActionChunkDataModule(str(small_store_dir), "reach", batch_size=8, num_points=64, horizon=4, val_episodes=0.34)
    trainer = bf16_trainer(tmp_path, 2)
    trainer.fit(vla, datamodule=datamodule)
    assert trainer.precision == "bf16-mixed" and torch.isfinite(trainer.callback_metrics["train/loss"])
    path = tmp_path / "vla.ckpt"
    trainer.save_checkpoint(path)
    reloaded = load_policy(path)
    assert_float32_weights(reloaded)
    batch = first_batch(datamodule)
    reloaded.reset()
    actions = reloaded.predict_action_chunk(batch)
    assert actions.dtype == torch.float32 and bool(torch.isfinite(actions).all())
