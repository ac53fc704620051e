"""The base folder builder: finished pretraining runs -> a PaliGemma2 directory + a VQ-VAE run + a card
that states the runs' own steps and validation numbers; a rebuild replaces only a folder it wrote."""

import json
import shutil
from dataclasses import replace

import pytest
import torch
from safetensors.torch import load_file
from torch.utils.tensorboard import SummaryWriter  # the card's wall times come from a run's events

from occvla.data.tokenizer import TOKENIZER_DIRNAME, load_tokenizer
from occvla.experiments.base_card import VQVAE_DIR, build_base, learning_curve
from occvla.experiments.base_check import CHECK_FILE, SECTION_TITLE, CheckSlice, read_numbers
from occvla.experiments.base_stream import STREAM_DIR, STREAM_RUN
from occvla.models.checkpoint import (
    CHECKPOINTS_DIR,
    VQVAE_DECODER_PREFIX,
    CheckpointError,
    TrainerState,
    load_model_weights,
    resolve_checkpoint,
)
from occvla.models.config import AdapterConfig, AdapterKind
from occvla.models.config_io import config_to_json, read_model_config
from occvla.models.occvla import OccVLA
from occvla.models.presets import tiny
from occvla.models.stage import Stage
from occvla.models.vqvae import SceneVQVAE
from occvla.models.vqvae_config import VQVAEConfig
from occvla.output_dir import OutputError
from occvla.train import checkpoint as ckpt
from occvla.train.config import TrainConfig, config_to_dict
from occvla.train.distributed import DistInfo
from occvla.train.occ_stream_init import is_stream_key
from occvla.train.occvla_task import build_model
from occvla.train.stages import resolve_config
from occvla.train.vqvae_task import build_vqvae_task

# A released model's VQ-VAE: weights, config, what trained it, the manifest (no optimizer or RNG state).
WEIGHTS_ONLY = {"config.json", "manifest.json", "model.safetensors", "trainer.json"}
# The card's check, on the smallest world synth writes (the shipped base's is tests/experiments/test_base.py's).
SMALL_CHECK = CheckSlice(seed=8, scenes=2, frames_per_scene=2)


def _save(run, model, config_json, train_config, step):
    state = TrainerState(step=step, samples_seen=step * train_config.global_batch_size, world_size=1,
                              schedule={}, config=config_to_dict(train_config))
    optimizer = torch.optim.SGD(model.parameters(), lr=0.0)
    ckpt.save_checkpoint(run / CHECKPOINTS_DIR, model, optimizer, state, keep_last=1,
                         model_config_json=config_json)


def _metrics(run, records):
    (run / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
    with SummaryWriter(str(run / "tensorboard")) as writer:
        for r in records:
            writer.add_scalar(f"{r['kind']}/loss", r["loss"], r["step"])


@pytest.fixture
def root(tmp_path, micro_prepared):
    root = tmp_path / "pretrain"
    (root / "world").mkdir(parents=True)
    (root / "world" / "synth_meta.json").write_text(json.dumps({
        "seed": 7, "args": {"frames_per_scene": 4, "image_size": 112},
        "counts": {"scenes": 3, "train_scenes": 2, "val_scenes": 1, "frames": 12, "questions": 30}}))
    for split, n in (("train", 8), ("val", 4)):
        (root / "prepared" / split).mkdir(parents=True)
        (root / "prepared" / split / "summary.json").write_text(json.dumps({"num_frames": n}))
    # A synthetic world's own tokenizer: the card's check tokenizes another world's texts with it.
    tokenizer = load_tokenizer(micro_prepared / "train" / TOKENIZER_DIRNAME)
    vlm_config = replace(tiny().with_tokenizer(tokenizer), adapters=AdapterConfig(kind=AdapterKind.NONE))
    torch.manual_seed(0)
    _save(root / "vlm", OccVLA(vlm_config), config_to_json(vlm_config),
          TrainConfig(stage=Stage.DRIVING_FINETUNE, max_steps=6, global_batch_size=4, micro_batch_size=2), step=4)
    tokenizer.save_pretrained(root / "vlm" / TOKENIZER_DIRNAME)
    _metrics(root / "vlm", [{"kind": "train", "step": 2, "loss": 3.0}, {"kind": "train", "step": 4, "loss": 2.0},
                            {"kind": "val", "step": 4, "loss": 2.25, "meta_overall_acc_pct": 12.5}])
    vq = SceneVQVAE(VQVAEConfig.tiny())
    _save(root / "vqvae", vq, config_to_json(vq.config), TrainConfig(stage=Stage.VQVAE, max_steps=4), step=4)
    _metrics(root / "vqvae", [{"kind": "train", "step": 4, "loss": 9.0},
                              {"kind": "val", "step": 4, "loss": 8.5, "occ_miou_pct": 33.25}])
    return root


def test_learning_curve_pairs_each_validation_with_the_mean_train_loss_before_it():
    records = [{"kind": "train", "step": 1, "loss": 4.0}, {"kind": "train", "step": 2, "loss": 2.0},
               {"kind": "val", "step": 2, "loss": 3.5, "occ_miou_pct": 10.0},
               {"kind": "train", "step": 3, "loss": 1.0}, {"kind": "val", "step": 3, "loss": 3.0}]
    assert learning_curve(records, ("loss", "occ_miou_pct")) == [
        {"step": 2, "train loss": 3.0, "loss": 3.5, "occ_miou_pct": 10.0},
        {"step": 3, "train loss": 1.0, "loss": 3.0},
    ]


def test_base_folder_holds_both_models_and_a_card_with_the_runs_numbers(root, tmp_path):
    out = build_base(root, tmp_path / "base", command="pretrain", seed=7, check=SMALL_CHECK)
    for name in ("config.json", "model.safetensors", "tokenizer.json", "vlm_metrics.jsonl", "README.md", CHECK_FILE):
        assert (out / name).is_file(), name
    vq_ckpt = resolve_checkpoint(out / VQVAE_DIR)
    source = load_model_weights(resolve_checkpoint(root / "vqvae"))
    copied = load_model_weights(vq_ckpt)
    assert copied.keys() == source.keys() and all(torch.equal(copied[k], source[k]) for k in source)
    card = (out / "README.md").read_text()
    assert "seed 7, 3 scenes x 4 frames" in card
    assert "step 4 of 6 (NOT finished" in card and "step 4 of 4 (finished)" in card
    assert "meta_overall_acc_pct 12.5" in card and "occ_miou_pct 33.25" in card
    assert f"backbone_dir={out.as_posix()}" in card
    check = read_numbers(out / CHECK_FILE)
    assert check.slice == SMALL_CHECK and check.occ_frames == 4 and check.text_tokens > 0
    assert SECTION_TITLE in card and "--seed 8 --scenes 2 --frames-per-scene 2 " in card
    assert f"text loss {check.text_loss:.4f}" in card and f"mIoU {check.occ_miou_pct:.2f} %" in card

    rebuilt = build_base(root, out, command="pretrain", check=SMALL_CHECK)  # a folder it wrote is replaced whole
    assert (rebuilt / "README.md").read_text() == card


def test_a_folder_it_did_not_write_or_another_worlds_seed_is_refused(root, tmp_path):
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("keep me")
    with pytest.raises(OutputError, match="no .occvla-output.json"):
        build_base(root, foreign, command="pretrain", check=SMALL_CHECK)
    assert (foreign / "notes.txt").read_text() == "keep me"
    with pytest.raises(ValueError, match="seed 7, not --seed 8"):
        build_base(root, tmp_path / "base", command="pretrain", seed=8, check=SMALL_CHECK)
    with pytest.raises(ValueError, match="seed 7 is the training world's"):
        build_base(root, tmp_path / "base", command="pretrain", check=CheckSlice(seed=7, frames_per_scene=2))


def _phase2(root, seed: int):
    """A phase-2 run (other weights than phase 1's) beside phase 1, as tiny_vlm_actions.yaml writes it."""
    run = root / "vlm_actions"
    config_json = (resolve_checkpoint(root / "vlm") / "config.json").read_text()
    torch.manual_seed(seed)
    model = OccVLA(read_model_config(resolve_checkpoint(root / "vlm") / "config.json"))
    _save(run, model, config_json, TrainConfig(stage=Stage.DRIVING_FINETUNE, max_steps=3, global_batch_size=4,
                                               micro_batch_size=2, cot_action_loss_weight=10.0,
                                               backbone_dir="ROOT/vlm_phase1"), step=3)
    _metrics(run, [{"kind": "train", "step": 3, "loss": 1.5}, {"kind": "val", "step": 3, "loss": 1.75}])
    load_tokenizer(root / "vlm" / TOKENIZER_DIRNAME).save_pretrained(run / TOKENIZER_DIRNAME)
    return model


def _exported_embeddings(out):
    weights = load_file(str(out / "model.safetensors"))
    return next(v for k, v in weights.items() if k.endswith("embed_tokens.weight"))


def test_phase_two_is_exported_and_the_card_states_both_phases(root, tmp_path):
    model = _phase2(root, seed=5)
    out = build_base(root, tmp_path / "base", command="pretrain", check=SMALL_CHECK)
    assert torch.equal(_exported_embeddings(out), model.backbone.get_input_embeddings().weight.detach())
    card = (out / "README.md").read_text()
    assert "- **VLM phase 1**: step 4 of 6" in card
    assert "- **VLM phase 2**: step 3 of 3 (finished)" in card and "lines weighted 10 in the text loss" in card
    assert "backbone_dir=ROOT/vlm_phase1" in card and "tiny_vlm_actions.yaml" in card
    assert [json.loads(x)["step"] for x in (out / "vlm_actions_metrics.jsonl").read_text().splitlines()] == [3, 3]
    assert (out / "vlm_metrics.jsonl").read_text().count("\n") == 3  # phase 1's curve


def test_without_phase_ones_run_the_card_quotes_the_base_folder_phase_two_started_from(root, tmp_path):
    _phase2(root, seed=5)
    phase1 = root / "vlm_phase1"
    phase1.mkdir()
    (phase1 / "README.md").write_text("# old base\n\n- **VLM**: step 750 of 750 (finished), 3000 samples\n"
                                      "- **VQ-VAE**: step 1500 of 1500 (finished), 61.5 min\n")
    (phase1 / "vlm_metrics.jsonl").write_text(json.dumps({"kind": "val", "step": 750, "loss": 0.6}) + "\n")
    shutil.rmtree(root / "vlm")
    shutil.rmtree(root / "vqvae" / "tensorboard")  # an earlier base's vqvae/ folder: weights, no run logs
    out = build_base(root, tmp_path / "base", command="pretrain", check=SMALL_CHECK)
    card = (out / "README.md").read_text()
    assert "an earlier base folder, whose card says: step 750 of 750 (finished), 3000 samples" in card
    assert "holds an earlier base's VQ-VAE, not its run; that base's card says: step 1500 of 1500 (finished), 61.5 min" in card
    assert json.loads((out / "vlm_metrics.jsonl").read_text())["step"] == 750
    # a base that was itself made in two phases (what a fine-tune of the shipped base starts from)
    (phase1 / "README.md").write_text("# two-phase base\n\n- **VLM phase 1**: step 750 of 750 (finished)\n"
                                      "- **VLM phase 2**: step 400 of 400 (finished)\n"
                                      "- **VQ-VAE**: step 1500 of 1500 (finished), 61.5 min\n")
    card = (build_base(root, tmp_path / "base3", command="pretrain", check=SMALL_CHECK) / "README.md").read_text()
    assert ("whose card says: phase 1: step 750 of 750 (finished) Then its phase 2: step 400 of 400 (finished)"
            in card)
    (phase1 / "README.md").write_text("# no VLM line\n- **VLM phase 1**: step 750 of 750 (finished)\n")
    with pytest.raises(FileNotFoundError, match="has no '- \\*\\*VLM\\*\\*:' line"):
        build_base(root, tmp_path / "base2", command="pretrain", check=SMALL_CHECK)


def test_the_base_vqvae_holds_weights_only_and_loads_as_vqvae_from_and_as_init_from(root, tmp_path, micro_prepared):
    out = build_base(root, tmp_path / "base", command="pretrain", check=SMALL_CHECK)
    vq_ckpt = resolve_checkpoint(out / VQVAE_DIR)  # verifies the manifest
    assert {p.name for p in vq_ckpt.iterdir()} == WEIGHTS_ONLY
    assert set(json.loads((vq_ckpt / "manifest.json").read_text())["files"]) == WEIGHTS_ONLY - {"manifest.json"}
    source = load_model_weights(resolve_checkpoint(root / "vqvae"))

    # Stage 2's occupancy head decodes through the base's VQ-VAE decoder.
    stage2 = resolve_config("tiny", Stage.JOINT_OCC_LANGUAGE, [f"vqvae_from={out / VQVAE_DIR}"])
    model, _ = build_model(stage2, load_tokenizer(micro_prepared / "train" / TOKENIZER_DIRNAME))
    decoder = model.occ_head.decoder.state_dict()
    assert decoder and all(torch.equal(v, source[VQVAE_DECODER_PREFIX + k]) for k, v in decoder.items())

    # A VQ-VAE fine-tune starts from the base's weights.
    finetune = resolve_config("tiny", Stage.VQVAE, [f"init_from={out / VQVAE_DIR}"])
    task = build_vqvae_task(finetune, DistInfo(rank=0, world_size=1, local_rank=0, device=torch.device("cpu")),
                            micro_prepared)
    started = task.model.state_dict()
    assert started.keys() == source.keys() and all(torch.equal(started[k], source[k]) for k in source)

    # It is not a run: resuming it is refused, saying what to do instead.
    optimizer = torch.optim.AdamW(task.model.parameters())
    with pytest.raises(CheckpointError, match=rf"holds weights only .* --set init_from={vq_ckpt}$"):
        ckpt.load_training_state(vq_ckpt, task.model, optimizer)


def test_a_pretrained_occupancy_stream_is_shipped_as_its_keys_only_and_starts_stage_2(root, tmp_path, micro_prepared):
    tokenizer = load_tokenizer(micro_prepared / "train" / TOKENIZER_DIRNAME)
    stream_config = tiny().with_tokenizer(tokenizer)
    torch.manual_seed(3)
    trained = OccVLA(stream_config)
    _save(root / STREAM_RUN, trained, config_to_json(stream_config),
          TrainConfig(stage=Stage.JOINT_OCC_LANGUAGE, max_steps=5, global_batch_size=4, micro_batch_size=2), step=5)
    _metrics(root / STREAM_RUN, [{"kind": "train", "step": 5, "loss": 4.0},
                                 {"kind": "val", "step": 5, "loss": 3.5, "occ_iou_car_pct": 41.5}])
    out = build_base(root, tmp_path / "base", command="pretrain", check=SMALL_CHECK)
    shipped = load_model_weights(resolve_checkpoint(out / STREAM_DIR))
    expected = {k for k, _ in trained.named_parameters() if is_stream_key(k)}
    assert set(shipped) == expected and all(torch.equal(shipped[k], trained.state_dict()[k]) for k in expected)
    assert {p.name for p in resolve_checkpoint(out / STREAM_DIR).iterdir()} == WEIGHTS_ONLY
    card = (out / "README.md").read_text()
    assert f"--set occ_stream_from={out.as_posix()}/{STREAM_DIR}" in card and "occ_iou_car_pct 41.5" in card
    # stage 2 takes it over a stage-1 start, the stream from the base and nothing else
    stage2 = resolve_config("tiny", Stage.JOINT_OCC_LANGUAGE, [f"occ_stream_from={out / STREAM_DIR}"])
    model, _ = build_model(stage2, tokenizer)
    state = model.state_dict()
    assert all(torch.equal(state[k], shipped[k]) for k in expected)
