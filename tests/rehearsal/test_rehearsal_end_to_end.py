"""The paper-scale rehearsal: what a researcher with the real files runs, on files shaped like them.

A PaliGemma2 directory with the real config.json (only widths and depths shrunk), the real
vocabulary (257,216 embedding rows, a 257,153-entry Gemma tokenizer), bf16 safetensors in two shards;
nuScenes tables as v1.0 writes them (sweeps, 1600 x 900 images), Occ3D, NuScenes-QA and
OmniDrive-nuScenes files in their official layout. Through the command line, with the shipped `configs/paligemma2-3b-224_*.yaml`:
prepare with `--tokenizer-from` -> VQ-VAE -> stage 1 from `backbone_dir` -> stage 2 -> stage 3 -> eval
-> predict (JSON valid against its schema).

What the runs override, and why: the architecture's widths (a `model_config` file: the paper preset
with the fixture's backbone widths and a narrow VQ-VAE), and the budget — steps, batch sizes, loader
workers, validation batches and the generation budget (`max_new_tokens`), so a 2-core CPU finishes.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import jsonschema
import pytest

from occvla.cli import main
from occvla.models.checkpoint import resolve_checkpoint
from occvla.models.config_io import MODEL_CONFIG_FILE, config_to_json, read_occvla_config
from occvla.models.occupancy_head_config import OccupancyHeadConfig
from occvla.models.presets import paligemma2_3b_224
from occvla.train.architecture import backbone_checkpoint_config

REPO = Path(__file__).resolve().parents[2]
CONFIGS = REPO / "configs"
PREDICT_SCHEMA = REPO / "src" / "occvla" / "eval" / "predict_schema.json"
# The CPU budget: every stage takes one optimizer step of one sample.
BUDGET = [
    "max_steps=1",
    "global_batch_size=1",
    "micro_batch_size=1",
    "num_workers=0",
    "val_batches=0",
    "checkpoint_every=1",
    "optim.warmup_steps=0",
]
GENERATION_BUDGET = 12  # new tokens per generated answer (the paper preset's 256 is minutes on a CPU)


def rehearsal_model_config(backbone_dir: Path):
    """The paper preset with the fixture's backbone widths (read from its config.json) and a VQ-VAE
    narrow enough for a CPU; the 200 x 200 x 16 grid, its 50 x 50 x 128 latent and 625 queries stay."""
    paper = paligemma2_3b_224()
    backbone = backbone_checkpoint_config(backbone_dir, paper.backbone)
    vqvae = replace(paper.vqvae, base_channels=8, norm_groups=4)
    return replace(
        paper,
        backbone=backbone,
        vqvae=vqvae,
        occ_head=OccupancyHeadConfig.for_vqvae(
            vqvae, hidden_size=backbone.text_hidden_size, patch_size=paper.occ_head.patch_size
        ),
        planning=replace(paper.planning, visual_dim=backbone.text_hidden_size),
        max_new_tokens=GENERATION_BUDGET,
    )


def _train(stage_yaml: str, data: Path, out: Path, *overrides: str) -> Path:
    args = [
        "train",
        "--config",
        str(CONFIGS / stage_yaml),
        "--data",
        str(data),
        "--out",
        str(out),
        "--no-progress",
    ]
    for item in (*BUDGET, *overrides):
        args += ["--set", item]
    assert main(args) == 0, f"occvla {' '.join(args)}"
    return out


@pytest.mark.slow
def test_rehearsal_real_shaped_files_run_prepare_stages_eval_and_predict(
    real_shaped_paligemma, real_shaped_world, tmp_path, capsys
):
    hf_dir = real_shaped_paligemma.directory
    world = real_shaped_world
    prepared = tmp_path / "prepared"
    for split in ("train", "val"):
        assert (
            main(
                [
                    "prepare",
                    "--nuscenes",
                    str(world.dataroot),
                    "--version",
                    world.version,
                    "--occ3d",
                    str(world.occ3d),
                    "--qa",
                    str(world.qa),
                    # The paper preset's stage 1 trains on OmniDrive-nuScenes (the world writes its layout).
                    "--omnidrive",
                    str(world.root / "omnidrive"),
                    "--split",
                    split,
                    "--out",
                    str(prepared / split),
                    "--tokenizer-from",
                    str(hf_dir),
                ]
            )
            == 0
        )
    model_json = tmp_path / "rehearsal_model.json"
    model_json.write_text(config_to_json(rehearsal_model_config(hf_dir)))

    vqvae = _train("paligemma2-3b-224_vqvae.yaml", prepared, tmp_path / "vqvae", f"model_config={model_json}")
    stage1 = _train(
        "paligemma2-3b-224_stage1.yaml",
        prepared,
        tmp_path / "stage1",
        f"model_config={model_json}",
        f"backbone_dir={hf_dir}",
    )
    # The checkpoint describes itself: the backbone checkpoint's vocabulary (257,216 rows), not the
    # tokenizer's length (257,153), and the tokenizer it was trained with beside it.
    saved = read_occvla_config(resolve_checkpoint(stage1) / MODEL_CONFIG_FILE)
    assert saved.backbone.vocab_size == 257_216 and saved.backbone.image_token_id == 257_152
    assert saved == replace(rehearsal_model_config(hf_dir), backbone=saved.backbone)
    assert (stage1 / "tokenizer" / "tokenizer.json").is_file()
    stage2 = _train(
        "paligemma2-3b-224_stage2.yaml",
        prepared,
        tmp_path / "stage2",
        f"init_from={stage1}",
        f"vqvae_from={vqvae}",
    )
    stage3 = _train("paligemma2-3b-224_stage3.yaml", prepared, tmp_path / "stage3", f"init_from={stage2}")
    assert read_occvla_config(resolve_checkpoint(stage3) / MODEL_CONFIG_FILE) == saved

    evaluated = tmp_path / "eval"
    assert (
        main(
            [
                "eval",
                "--split",
                str(prepared / "val"),
                "--checkpoint",
                str(stage3),
                "--out",
                str(evaluated),
                "--max-frames",
                "3",
                "--max-questions",
                "6",
                "--pictures",
                "1",
                "--no-progress",
            ]
        )
        == 0
    )
    metrics = json.loads((evaluated / "metrics.json").read_text())
    assert metrics  # written; the numbers of an untrained model carry no meaning
    capsys.readouterr()
    assert (
        main(["predict", "--checkpoint", str(stage3), "--split", str(prepared / "val"), "--frame", "0"]) == 0
    )
    prediction = json.loads(capsys.readouterr().out)
    jsonschema.validate(prediction, json.loads(PREDICT_SCHEMA.read_text()))
