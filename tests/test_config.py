"""Config: presets, overrides, type errors naming key and file, round trip through a run dir."""

from __future__ import annotations

import numpy as np
import pytest
import yaml

from ecsv_recon.config import Config, apply_override, dump_yaml, from_dict, load_config, preset_names, to_dict
from ecsv_recon.errors import ConfigError


def test_bundled_presets_load_and_differ():
    names = preset_names()
    assert {"kitti", "handheld"} <= set(names)
    k, h = load_config("kitti"), load_config("handheld")
    assert (k.ingest.width, k.ingest.height, k.ingest.max_pixels) == (None, None, 384 * 112)  # aspect kept
    assert h.consistency.min_views == 3 and k.consistency.min_views == 2
    assert k.preset == "kitti"


def test_override_parses_yaml_scalars_and_promotes_int_to_float():
    cfg = load_config("kitti", ["fusion.voxel_size=0.05", "fusion.depth_max=30", "ttt.enabled=false",
                                "export.mesh_formats=[ply, glb]", "poses.backend=gt"])
    assert cfg.fusion.voxel_size == 0.05
    assert isinstance(cfg.fusion.depth_max, float) and cfg.fusion.depth_max == 30.0
    assert cfg.ttt.enabled is False
    assert cfg.export.mesh_formats == ["ply", "glb"]
    assert cfg.poses.backend == "gt"
    assert load_config(None, ["fusion.voxel_size=null"]).fusion.voxel_size is None


def test_unknown_key_in_file_names_key_and_file(tmp_path):
    p = tmp_path / "mine.yaml"
    p.write_text("fusion:\n  voxel: 0.1\n")
    with pytest.raises(ConfigError) as exc:
        load_config(p)
    assert "fusion.voxel" in str(exc.value) and str(p) in str(exc.value)


def test_wrong_type_in_file_names_key_and_file(tmp_path):
    p = tmp_path / "bad.yaml"
    p.write_text("consistency:\n  neighbours: four\n")
    with pytest.raises(ConfigError) as exc:
        load_config(p)
    msg = str(exc.value)
    assert "consistency.neighbours" in msg and "integer" in msg and str(p) in msg


@pytest.mark.parametrize("item, needle", [
    ("fusion.voxel_size=abc", "fusion.voxel_size"),
    ("fusion.use_consistency=3", "fusion.use_consistency"),
    ("nosuch.key=1", "nosuch"),
    ("fusion=1", "section.key"),
    ("fusion.voxel_size", "section.key=value"),
    ("ingest.stride=1.5", "ingest.stride"),
])
def test_bad_overrides(item, needle):
    with pytest.raises(ConfigError) as exc:
        apply_override(Config(), item, "--set")
    assert needle in str(exc.value) and "--set" in str(exc.value)


def test_unknown_preset_and_bad_yaml(tmp_path):
    with pytest.raises(ConfigError, match="unknown config preset"):
        load_config("nosuchpreset")
    p = tmp_path / "broken.yaml"
    p.write_text("fusion: [1, 2\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_config(p)
    p.write_text("- 1\n- 2\n")
    with pytest.raises(ConfigError, match="mapping"):
        load_config(p)


def test_round_trip_through_yaml():
    cfg = load_config("handheld", ["fusion.voxel_size=0.02", "ttt.enabled=false"])
    back = from_dict(yaml.safe_load(dump_yaml(cfg)), "config.yaml")
    assert to_dict(back) == to_dict(cfg)


def test_ttt_section_maps_onto_ttt_config():
    from ecsv_recon.ttt import TTTConfig

    cfg = load_config("kitti", ["ttt.epochs=3", "ttt.losses=[lr, t]", "ttt.lr=1e-4", "ttt.pairs=hierarchical"])
    t = cfg.ttt.trainer_config()
    assert isinstance(t, TTTConfig)
    assert (t.epochs, t.losses, t.lr, t.pairs) == (3, ("lr", "t"), 1e-4, "hierarchical")
    assert t.w_ms == TTTConfig().w_ms  # untouched keys keep the TTT module's defaults
    with pytest.raises(ConfigError, match="ttt.epoch"):
        load_config(None, ["ttt.epoch=3"])
    with pytest.raises(ConfigError, match="ttt.epochs.*integer"):
        load_config(None, ["ttt.epochs=many"])


def test_ttt_defaults_are_in_config_yaml_and_typed():
    """Every TTT setting, default or not, is written to config.yaml and read back typed."""
    from dataclasses import fields

    from ecsv_recon.ttt import TTTConfig

    data = yaml.safe_load(dump_yaml(load_config(None)))
    assert set(data["ttt"]) == {f.name for f in fields(TTTConfig)} | {"enabled"}
    assert data["ttt"]["lr"] == TTTConfig().lr and data["ttt"]["losses"] == list(TTTConfig().losses)
    back = from_dict(data, "config.yaml")
    assert back.ttt.losses == TTTConfig().losses and back.ttt.scales == TTTConfig().scales
    with pytest.raises(ConfigError, match="ttt.losses"):
        load_config(None, ["ttt.losses=7"])


def test_paper_preset_is_the_papers_ecsv():
    """configs/paper.yaml: the KITTI experiment of the paper (L^LR + L^T + L^C, Adam 4e-5, 20 epochs)."""
    cfg = load_config("paper")
    t = cfg.ttt.trainer_config()
    assert t.losses == ("lr", "t", "c") and t.contrastive == "squared"
    assert (t.lr, t.epochs, t.pairs, t.pairs_per_step, t.lam) == (4e-5, 20, "consecutive", 1, 0.1)
    assert t.lr_warmup == 0 and t.lr_schedule == "constant"  # the paper has no warm-up
    assert (cfg.ingest.width, cfg.ingest.height) == (384, 112)


def test_processing_size_keeps_the_aspect_within_the_pixel_budget():
    from ecsv_recon.config import IngestConfig
    from ecsv_recon.pipeline.stages import processing_size

    assert processing_size((1241, 376), IngestConfig()) == (376, 114)  # 3.30:1 kept, 42864 <= 43008 pixels
    assert processing_size((640, 480), IngestConfig()) == (239, 179)  # 4:3 stays 4:3
    assert processing_size((320, 120), IngestConfig()) == (320, 120)  # small clips keep their size
    assert processing_size((640, 480), IngestConfig(max_pixels=None)) == (640, 480)
    assert processing_size((640, 480), IngestConfig(width=320)) == (320, 240)
    assert processing_size((640, 480), IngestConfig(width=384, height=112)) == (384, 112)  # explicit: as given


@pytest.mark.parametrize("preset", [None, "kitti", "handheld"])
def test_the_default_backbone_is_the_ttt_net_with_ttt_and_sgbm_refined_without(preset):
    assert load_config(preset).depth.backend == "compact"
    assert load_config(preset, ["ttt.enabled=false"]).depth.backend == "compact-sgbm"
    assert load_config(preset, ["ttt.enabled=false", "depth.backend=compact"]).depth.backend == "compact"
    assert Config().depth.backend == "auto"  # made concrete by load_config and run_pipeline


@pytest.mark.parametrize("item, needle", [
    ("export.mesh_formats=[ply,xyz]", "export.mesh_formats: unknown 'xyz'"),
    ("export.depth_resolution=foo", "export.depth_resolution: unknown 'foo'"),
    ("fusion.device=tpu", "fusion.device: unknown 'tpu'"),
    ("ttt.device=tpu", "ttt.device: unknown 'tpu'"),
    ("depth.backend=foo", "depth.backend: unknown 'foo'"),
    ("poses.backend=foo", "poses.backend: unknown 'foo'"),
    ("ingest.height=-3", "ingest.height must be >= 16"),
    ("ingest.width=0", "ingest.width must be >= 16"),
    ("ingest.max_pixels=0", "ingest.max_pixels must be >= 256"),
    ("ingest.start=-5", "ingest.start must be >= 0"),
    ("consistency.cloud_stride=0", "consistency.cloud_stride must be >= 1"),
    ("consistency.min_views=0", "consistency.min_views must be >= 1"),
    ("consistency.rel_tol=-1", "consistency.rel_tol must be > 0"),
    ("ttt.losses=[]", "ttt.losses is empty"),
    ("ingest.no_ttt_size=half", "ingest.no_ttt_size must be one of"),
    ("poses.backend=file", "poses.file is not set"),
    ("depth.backend=sgbm", "has no weights for test-time training"),
])
def test_settings_out_of_range_fail_before_any_stage(item, needle):
    """Audit of session 19: these failed only in their stage (after TTT for the exports), with a
    traceback (ingest.height, consistency.cloud_stride), or not at all (ttt.device=tpu ran on the CPU)."""
    with pytest.raises(ConfigError, match=needle.replace("[", r"\[")):
        load_config(None, [item])


def test_a_bad_setting_names_the_key_and_where_it_came_from(tmp_path):
    """Audit of session 19: TTT's errors named neither the key's section nor the file or flag."""
    bad = tmp_path / "bad.yaml"
    bad.write_text("ttt:\n  lr: -1.0\nexport:\n  depth_resolution: plate\n")
    with pytest.raises(ConfigError) as err:
        load_config(bad)
    assert err.value.path == bad and err.value.message.startswith("ttt.lr (the learning rate) must be positive")
    with pytest.raises(ConfigError, match=r"^--set: ttt\.lr \(the learning rate\) must be positive"):
        load_config(None, ["ttt.lr=-1"], "--set")
    good = tmp_path / "good.yaml"
    good.write_text("ttt:\n  epochs: 3\n")
    with pytest.raises(ConfigError, match=r"^--set: ttt\.edge_share must be in"):
        load_config(good, ["ttt.edge_share=0.9"], "--set")  # the file is fine: the flag is named
    with pytest.raises(ConfigError, match=r"bad.yaml: "):
        load_config(bad, ["ttt.epochs=3"], "--set")  # the file is at fault, not the flag
    with pytest.raises(ConfigError, match=r"ttt\.losses: unknown loss"):
        load_config(None, ["ttt.losses=[lr,zz]"])


def test_run_pipeline_checks_a_config_built_in_python_before_any_stage(tmp_path):
    """A Config made in Python, not by load_config, is checked the same way: the run folder is
    not even created."""
    from ecsv_recon.config import Config
    from ecsv_recon.pipeline import run_pipeline

    cfg = Config()
    cfg.export.depth_resolution = "plate"
    with pytest.raises(ConfigError, match="export.depth_resolution: unknown 'plate'"):
        run_pipeline(tmp_path / "clip", tmp_path / "run", cfg)
    assert not (tmp_path / "run").exists()
    from ecsv_recon.config import check_config

    cfg = Config()
    cfg.ingest.width = "abc"  # merge's type checks are not run on a config made in Python
    with pytest.raises(ConfigError, match="'ingest.width' must be an integer"):
        check_config(cfg)
    cfg.ingest.width = np.int64(640)  # a number computed with numpy is a number
    cfg.consistency.rel_tol = np.float32(0.05)
    assert check_config(cfg) is cfg
    cfg.consistency.neighbours = -2
    with pytest.raises(ConfigError, match="consistency.neighbours must be >= 0"):
        check_config(cfg)


def test_the_config_knows_the_backbones_by_name():
    from ecsv_recon.config import BACKBONE_NAMES
    from ecsv_recon.depth import BACKBONES

    assert BACKBONE_NAMES == tuple(BACKBONES)
