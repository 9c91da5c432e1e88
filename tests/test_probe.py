"""Feature probes: the ridge read-out, the probe over stores, its CLI and callback, safe encoder loading."""

from __future__ import annotations

import csv
import json
import os

import numpy as np
import pytest
import torch
from lightning.pytorch import Trainer, seed_everything
from lightning.pytorch.loggers import CSVLogger

from lift3dvla.cli import main as cli
from lift3dvla.callbacks import FeatureProbe
from lift3dvla.data import GeometryDataModule
from lift3dvla.data.store import DemoStore, StoreLayout, store_path
from lift3dvla.evaluation import load_encoder
from lift3dvla.evaluation.probe import PROBE_TARGETS, ridge_probe, run_probe
from lift3dvla.models import LiftedPointEncoder, PointNetEncoder
from lift3dvla.training import GCMAE


def tiny_encoder() -> LiftedPointEncoder:
    torch.manual_seed(0)
    return LiftedPointEncoder(depth=1, num_groups=16, group_size=8)


def test_ridge_recovers_a_planted_linear_signal_and_not_shuffled_targets():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(600, 40))
    y = x @ rng.normal(size=(40, 3)) + 0.1 * rng.normal(size=(600, 3))
    groups = np.repeat(np.arange(60), 10)  # 60 "episodes" of 10 frames
    r2, _ = ridge_probe(x[:480], y[:480], x[480:], y[480:], groups[:480])
    assert r2.min() > 0.95, r2
    shuffled = rng.permutation(y)
    r2, alpha = ridge_probe(x[:480], shuffled[:480], x[480:], shuffled[480:], groups[:480])
    assert r2.max() < 0.1, r2
    assert (alpha >= 10).all()  # nothing to fit: the inner split picks a strong penalty


def test_a_target_the_features_cannot_read_leaves_the_others_penalty_alone():
    # A weak signal spread over many features wants a light penalty; a column of noise wants a strong
    # one. Probed together, each column must score what it scores alone.
    rng = np.random.default_rng(0)
    x = rng.normal(size=(400, 150))
    signal = x @ rng.normal(size=150) * 0.05 + 0.05 * rng.normal(size=400)
    y = np.stack([signal, rng.normal(size=400) * 10], 1)
    groups = np.repeat(np.arange(40), 10)
    together, alphas = ridge_probe(x[:320], y[:320], x[320:], y[320:], groups[:320])
    alone, _ = ridge_probe(x[:320], y[:320, :1], x[320:], y[320:, :1], groups[:320])
    assert alone[0] > 0.7 and together[0] == pytest.approx(alone[0]), (together, alone)
    assert alphas[1] > alphas[0]


def test_probe_on_a_store(small_store):
    result = run_probe(tiny_encoder(), [small_store], ["hand", "goal"], val_episodes=0.34, stride=3)
    row = result.r2["reach"]
    assert set(row) == {"pooled", "mean", "max", "mean_max"} and set(row["mean"]) == {"hand", "goal"}
    assert all(len(axes) == 3 for axes in row["mean"].values())
    # The goal is fixed within an episode: with one held-out episode every axis is constant (NaN).
    assert all(np.isnan(v) for v in row["mean"]["goal"])
    assert np.isfinite(row["mean"]["hand"]).all() and result.frames["reach"]["test"] > 0
    assert "reach" in result.table() and np.isfinite(result.summary()["mean"]["hand"])


def store_without_env_state(small_store, out) -> DemoStore:
    """A store as collected before env_state was recorded (layout without it), holding episode 0."""
    layout = StoreLayout(**{**small_store.attrs["layout"], "env_state_dim": 0})
    attrs = {k: v for k, v in small_store.attrs.items() if k not in ("layout", "num_episodes", "status", "format", "format_version")}
    store = DemoStore.create(store_path(out, "reach"), layout, attrs)
    span = small_store.episode_slice(0)
    store.append_episode({name: small_store.read(name, span) for name in layout.arrays()}, 0, int(small_store.success_steps[0]))
    store.update_attrs(status="complete")
    return DemoStore.open(store.path)


def test_bad_probe_input_is_refused_before_work(small_store, small_store_dir, tmp_path, capsys):
    def refused(*args: str) -> str:
        assert cli(["probe", "--encoder", "fresh", *args]) == 2
        return capsys.readouterr().err

    data = ["--data-dir", str(small_store_dir)]
    assert "--targets must be a comma list among hand, object, goal" in refused(*data, "--tasks", "reach", "--targets", "hand,elbow")
    assert "button-press not in" in refused(*data, "--tasks", "reach,button-press")
    assert "unknown MetaWorld task 'raech'" in refused(*data, "--tasks", "raech")
    old = store_without_env_state(small_store, tmp_path)
    assert old.num_episodes == 1 and "env_state" not in old.array_names  # old stores stay readable
    err = refused("--data-dir", str(tmp_path), "--tasks", "reach")
    assert "no data/env_state" in err and "re-collect" in err
    missing = refused(*data, "--tasks", "reach", "--encoder", str(tmp_path / "none.pt"))
    assert "does not exist" in missing


def test_probe_cli_writes_json(small_store_dir, tmp_path, capsys):
    out = tmp_path / "probe.json"
    encoder = tiny_encoder()
    encoder.save_export(tmp_path / "encoder.pt")
    assert cli(["probe", "--encoder", str(tmp_path / "encoder.pt"), "--data-dir", str(small_store_dir), "--tasks", "reach",
                "--val-episodes", "0.34", "--stride", "4", "--out", str(out)]) == 0
    report = json.loads(out.read_text())
    assert set(report["r2"]["reach"]) == {"pooled", "mean", "max", "mean_max"} and set(report["mean"]["mean"]) == set(PROBE_TARGETS)
    assert "(mean)" in capsys.readouterr().out


class _Marker:
    """A pickle that would write a file when unpickled."""

    def __init__(self, path: str) -> None:
        self.path = path

    def __reduce__(self):
        return (os.system, (f"touch {self.path}",))


def test_load_encoder_reads_exports_and_policy_checkpoints_without_running_code(tmp_path):
    lifted = tiny_encoder()
    lifted.save_export(tmp_path / "encoder.pt")
    torch.testing.assert_close(load_encoder(tmp_path / "encoder.pt").state_dict(), lifted.state_dict())
    pointnet = PointNetEncoder(embed_dim=32, hidden_dims=(16, 32))
    checkpoint = {  # what a policy checkpoint holds of its encoder
        "encoder_class": "lift3dvla.models.pointnet.PointNetEncoder",
        "encoder_config": pointnet.config,
        "state_dict": {f"encoder.{k}": v for k, v in pointnet.state_dict().items()} | {"head.w": torch.zeros(2)},
    }
    torch.save(checkpoint, tmp_path / "policy.ckpt")
    loaded = load_encoder(tmp_path / "policy.ckpt")
    assert isinstance(loaded, PointNetEncoder) and not loaded.training
    torch.testing.assert_close(loaded.state_dict(), pointnet.state_dict())
    marker = tmp_path / "ran"
    torch.save({"format": "lift3dvla.encoder/1", "config": _Marker(str(marker))}, tmp_path / "evil.pt")
    with pytest.raises(ValueError, match="could run code: refused"):
        load_encoder(tmp_path / "evil.pt")
    assert not marker.exists()


def test_feature_probe_callback_logs_r2_each_validation(small_store_dir, small_store, tmp_path):
    module = GCMAE(encoder=tiny_encoder(), decoder_depth=1, reference_batches=1, reference_steps=10)
    dm = GeometryDataModule(str(small_store_dir), "reach", batch_size=8, num_points=64, val_episodes=0.34, frame_gap=4)
    probe = FeatureProbe(targets=["hand"], stride=4)
    trainer = Trainer(accelerator="cpu", max_steps=2, limit_val_batches=1, val_check_interval=2, logger=False,
                      enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False,
                      callbacks=[probe], default_root_dir=tmp_path)
    trainer.fit(module, datamodule=dm)
    metrics = trainer.callback_metrics
    assert {"probe/pooled/hand", "probe/mean/hand", "val/static_reference", "val/dynamic_copy_reference"} <= set(metrics)
    assert np.isfinite(metrics["probe/mean/hand"].item())
    assert metrics["val/static_reference"] > 0 and (module.model.reference_shape != 0).any()
    with pytest.raises(ValueError, match="probe targets must be among"):
        FeatureProbe(targets=["elbow"])


def test_feature_probe_logs_the_untrained_encoder_at_step_0_and_leaves_training_as_it_was(small_store_dir, small_store, tmp_path):
    def fit(callbacks: list, name: str) -> GCMAE:
        seed_everything(0)
        module = GCMAE(encoder=tiny_encoder(), decoder_depth=1, reference_batches=1, reference_steps=10)
        dm = GeometryDataModule(str(small_store_dir), "reach", batch_size=8, num_points=64, val_episodes=0.34, frame_gap=4)
        trainer = Trainer(accelerator="cpu", max_steps=2, limit_val_batches=1, val_check_interval=2, logger=CSVLogger(tmp_path, name=name),
                          enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False,
                          callbacks=callbacks, default_root_dir=tmp_path)
        trainer.fit(module, datamodule=dm)
        return module

    probe = FeatureProbe(targets=["hand"], stride=4)
    probed, bare = fit([probe], "probed"), fit([], "bare")
    assert all(torch.equal(a, b) for a, b in zip(probed.state_dict().values(), bare.state_dict().values()))
    untrained = run_probe(tiny_encoder(), [small_store], ["hand"], val_episodes=0.34, seed=0, stride=4)
    assert probe.start.mean("mean", "hand") == untrained.mean("mean", "hand") != probe.last.mean("mean", "hand")
    with open(tmp_path / "probed" / "version_0" / "metrics.csv") as f:
        logged = [(int(row["step"]), float(row["probe/mean/hand"])) for row in csv.DictReader(f) if row.get("probe/mean/hand")]
    assert logged[0] == (0, pytest.approx(untrained.mean("mean", "hand"))) and logged[-1][0] > 0


def test_feature_probe_is_off_with_a_warning_on_stores_without_env_state(small_store, tmp_path):
    store_without_env_state(small_store, tmp_path)
    module = GCMAE(encoder=tiny_encoder(), decoder_depth=1, reference_batches=1, reference_steps=10)
    dm = GeometryDataModule(str(tmp_path), "reach", batch_size=8, num_points=64, val_episodes=0.0, frame_gap=4)
    trainer = Trainer(accelerator="cpu", max_steps=1, logger=False, enable_checkpointing=False, enable_progress_bar=False,
                      enable_model_summary=False, callbacks=[FeatureProbe()], default_root_dir=tmp_path)
    with pytest.warns(UserWarning, match="FeatureProbe is off: .*no data/env_state"):
        trainer.fit(module, datamodule=dm)
    assert trainer.global_step == 1
