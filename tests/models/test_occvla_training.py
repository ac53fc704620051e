"""What trains in each stage: the occupancy loss reaches the queries, projector, adapters and vision
tower and no frozen weight; the text loss never reaches the queries; the VQ-VAE decoder is in the graph
with learning rate 0; stage 3 trains the planning head alone. The shared fixture is the pretrained
recipe (text base frozen); `train_text_base` (the random-init presets' setting) is tested on its own."""

import dataclasses

import pytest
import torch

from occvla.models.config import AdapterConfig, AdapterKind, PlanningMetaSource
from occvla.models.occvla import OccVLA
from occvla.models.presets import tiny
from occvla.models.stage import Stage
from occvla.models.trainable import ParamKind, configure_stage, param_kind

from ..support.random_batch import random_driving_batch


@pytest.fixture(scope="module")
def setup():
    torch.manual_seed(0)
    config = dataclasses.replace(tiny(), train_text_base=False)
    model = OccVLA(config)
    return config, model, random_driving_batch(config, batch_size=2)


def _grads(model):
    return {n: p.grad for n, p in model.named_parameters()}


def test_occupancy_loss_reaches_queries_projector_adapters_and_vision_but_no_frozen_weight(setup):
    config, model, batch = setup
    plan = configure_stage(model, Stage.JOINT_OCC_LANGUAGE)
    model.zero_grad(set_to_none=True)
    out = model.joint_forward(batch.observation, batch.targets, with_occupancy=True)
    model.occ_head.loss(out.occ_logits_BCXYZ, batch.targets.occ_labels_BXYZ, batch.targets.occ_mask_BXYZ).backward()
    grads = _grads(model)

    def nonzero(name):
        return grads[name] is not None and grads[name].abs().sum() > 0

    assert nonzero("stream.queries_QD")
    assert nonzero("occ_head.projector.weight")
    assert nonzero("occ_head.decoder.conv_in.weight")  # lr 0, yet in the graph
    # The up-projections start at zero, so at init only they receive gradient (down's is exactly 0).
    assert all(nonzero(f"adapters.layers.{i}.attn.up.weight") for i in range(config.backbone.text_num_layers))
    assert nonzero("backbone.model.vision_tower.embeddings.patch_embedding.weight")
    assert nonzero("backbone.model.multi_modal_projector.linear.weight")
    frozen = [n for n, p in model.named_parameters() if not p.requires_grad]
    assert frozen and all(grads[n] is None for n in frozen)
    assert all(param_kind(n) is ParamKind.TEXT_BASE or param_kind(n) is ParamKind.PLANNING for n in frozen)
    assert {g.name: g.lr_scale for g in plan.groups} == {"main": 1.0, "vqvae_decoder": 0.0}


def test_text_loss_never_reaches_the_occupancy_queries(setup):
    _, model, batch = setup
    configure_stage(model, Stage.JOINT_OCC_LANGUAGE)
    model.zero_grad(set_to_none=True)
    out = model.joint_forward(batch.observation, batch.targets, with_occupancy=True)
    out.text_loss.backward()
    assert model.stream.queries_QD.grad is None
    assert model.occ_head.projector.weight.grad is None
    assert model.adapters.layers[0].mlp.up.weight.grad.abs().sum() > 0


def test_a_stage_two_step_moves_projector_and_queries_but_not_the_lr0_decoder(setup):
    _, model, batch = setup
    plan = configure_stage(model, Stage.JOINT_OCC_LANGUAGE)
    optimizer = torch.optim.AdamW(plan.optimizer_groups(lr=1e-3, weight_decay=0.01))
    before = {n: p.detach().clone() for n, p in model.named_parameters()}
    model.zero_grad(set_to_none=True)
    loss = model.compute_loss(batch.observation, batch.targets, Stage.JOINT_OCC_LANGUAGE)
    assert set(loss.terms) == {"text", "occ"}
    torch.testing.assert_close(
        loss.total, loss.terms["text"] + model.config.occ_loss_weight * loss.terms["occ"]
    )
    loss.total.backward()
    optimizer.step()
    after = dict(model.named_parameters())
    assert not torch.equal(after["stream.queries_QD"], before["stream.queries_QD"])
    assert not torch.equal(after["occ_head.projector.weight"], before["occ_head.projector.weight"])
    for name in before:
        if name.startswith("occ_head.decoder.") or param_kind(name) is ParamKind.TEXT_BASE:
            assert torch.equal(after[name], before[name]), name
    with torch.no_grad():  # leave the shared fixture as it was
        for name, p in model.named_parameters():
            p.copy_(before[name])


def test_stage_one_trains_adapters_and_vision_only_and_stage_three_the_planning_head_only(setup):
    config, model, batch = setup
    stage1 = configure_stage(model, Stage.DRIVING_FINETUNE)
    assert {param_kind(n) for n in stage1.trainable_names} == {ParamKind.ADAPTER, ParamKind.VISION}
    assert set(model.compute_loss(batch.observation, batch.targets, Stage.DRIVING_FINETUNE).terms) == {"text"}

    gt_config = dataclasses.replace(config, planning_meta_source=PlanningMetaSource.GROUND_TRUTH)
    planner = OccVLA(gt_config)
    planner.load_state_dict(model.state_dict())
    stage3 = configure_stage(planner, Stage.PLANNING_HEAD)
    assert {param_kind(n) for n in stage3.trainable_names} == {ParamKind.PLANNING}
    loss = planner.compute_loss(batch.observation, batch.targets, Stage.PLANNING_HEAD)
    loss.total.backward()
    grads = _grads(planner)
    assert all(grads[n] is not None for n in stage3.trainable_names)
    assert all(g is None for n, g in grads.items() if n not in stage3.trainable_names)

    with pytest.raises(ValueError, match="standalone SceneVQVAE"):
        configure_stage(model, Stage.VQVAE)


def test_hf_gradient_checkpointing_dropping_the_cache_is_a_clear_error(setup):
    _, model, batch = setup
    model.train()
    model.backbone.gradient_checkpointing_enable()
    try:
        with pytest.raises(ValueError, match="K/V cache"):
            model.compute_loss(batch.observation, batch.targets, Stage.JOINT_OCC_LANGUAGE)
    finally:
        model.backbone.gradient_checkpointing_disable()


def test_text_loss_is_the_hugging_face_causal_lm_loss(setup):
    config, model, batch = setup
    with torch.no_grad():
        ours = model.joint_forward(batch.observation, batch.targets, with_occupancy=False).text_loss
        hf = model.backbone(
            input_ids=batch.targets.input_ids_BL,
            pixel_values=batch.observation.images_BVCHW.flatten(0, 1),
            attention_mask=batch.targets.attention_mask_BL,
            token_type_ids=batch.targets.token_type_ids_BL,
            labels=batch.targets.labels_BL,
        ).loss
    torch.testing.assert_close(ours, hf)


def test_train_text_base_trains_decoder_embeddings_and_lm_head_in_stages_one_and_two_only():
    config = tiny()
    assert config.train_text_base  # the random-initialised presets train the text base
    model = OccVLA(config)
    for stage in (Stage.DRIVING_FINETUNE, Stage.JOINT_OCC_LANGUAGE):
        kinds = {param_kind(n) for n in configure_stage(model, stage).trainable_names}
        assert ParamKind.TEXT_BASE in kinds, stage
        assert model.backbone.get_input_embeddings().weight.requires_grad
        assert model.language_model.layers[0].self_attn.q_proj.weight.requires_grad
    stage3 = configure_stage(model, Stage.PLANNING_HEAD)
    assert {param_kind(n) for n in stage3.trainable_names} == {ParamKind.PLANNING}
    assert not model.backbone.get_input_embeddings().weight.requires_grad


def test_a_stage_with_nothing_to_train_is_refused():
    config = tiny()
    config = dataclasses.replace(
        config, adapters=AdapterConfig(kind=AdapterKind.NONE), train_vision_tower=False, train_text_base=False
    )
    with pytest.raises(ValueError, match="nothing trains in stage 1"):
        configure_stage(OccVLA(config), Stage.DRIVING_FINETUNE)


def test_rows_up_to_max_sequence_length_train_stage_two_and_one_more_token_is_refused(setup):
    """The local layers' cache keeps `sliding_window - 1` tokens; `max_sequence_length` is the bound
    the data layer is given, so a row of exactly that length must still reach every image K/V."""
    config, model, _ = setup
    bb = config.backbone
    n_img = bb.num_image_tokens
    longest = bb.max_sequence_length
    assert longest == bb.sliding_window - 1
    prompt_len = longest - n_img - 1 - 3  # bos + prompt, then 2 target words + eos
    batch = random_driving_batch(config, batch_size=1, prompt_lengths=(prompt_len,), target_lengths=(2,))
    assert batch.targets.input_ids_BL.shape[1] == longest
    loss = model.compute_loss(batch.observation, batch.targets, Stage.JOINT_OCC_LANGUAGE)
    assert torch.isfinite(loss.total)
    too_long = random_driving_batch(config, batch_size=1, prompt_lengths=(prompt_len + 1,), target_lengths=(2,))
    with pytest.raises(ValueError, match="sliding"):
        model.compute_loss(too_long.observation, too_long.targets, Stage.JOINT_OCC_LANGUAGE)
