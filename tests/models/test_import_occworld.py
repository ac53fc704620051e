"""`occvla import-occworld`: OccWorld's VQ-VAE checkpoint, with its exact parameter names and shapes,
becomes a VQ-VAE run that stage 2's `vqvae_from` takes, every tensor accounted for.

The OccWorld state dict is built here from wzzheng/OccWorld's own definitions, not from our mapping:
model/VAE/vae_2d_resnet.py (VAERes2D with `class_embeds`; Encoder2D / Decoder2D: `down.{i}` /
`up.{i}` by resolution, `block.{j}` ResnetBlocks with `nin_shortcut` when channels change, `attn.{j}`
AttnBlocks with separate q / k / v, `downsample.conv` / `upsample.conv`, `mid.block_1/attn_1/block_2`;
no `temb_proj` since temb_ch = 0), model/VAE/quantizer.py (`embedding`, `quant_conv`,
`post_quant_conv`, Conv2d for use_voxel=False), and config/train_vqvae.py (base channel 64, ch_mult
(1, 2, 4), 2 res blocks, attn_resolutions (50,) at resolution 200, in / out channels 16 x 8,
z_channels 128, double_z False, n_e 512, e_dim 128, 18 classes). A reference forward of OccWorld's
encoder and decoder, written from the same file, checks that the port computes what OccWorld does.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace

import pytest
import torch
import torch.nn.functional as F

from occvla.cli import main
from occvla.models.checkpoint import TRAINER_FILE, CheckpointKeyError, load_model_weights, resolve_checkpoint
from occvla.models.config_io import MODEL_CONFIG_FILE, config_to_json, read_model_config
from occvla.models.occupancy_head_config import OccupancyHeadConfig
from occvla.models.occworld_vqvae import (
    occworld_vqvae_config,
    unwrap_occworld_state,
    vqvae_state_from_occworld,
)
from occvla.models.presets import preset
from occvla.models.stage import Stage
from occvla.models.vqvae import SceneVQVAE, VQVAEConfig
from occvla.train.import_occworld_cli import import_occworld

# config/train_vqvae.py
BASE, CH_MULT, RES_BLOCKS, Z_DIM, EXPANSION, N_E, NUM_CLASSES = 64, (1, 2, 4), 2, 16, 8, 512, 18
Z_CHANNELS = E_DIM = BASE * 2
RESOLUTION, ATTN_RESOLUTIONS = 200, (50,)
SMALL_GRID_XY = (32, 32)  # same weights on a smaller grid: 8 x 8 latent, for fast forwards


def _occworld_state_dict(base: int = BASE, seed: int = 0) -> dict[str, torch.Tensor]:
    """VAERes2D(...).state_dict() names and shapes for config/train_vqvae.py (any `base`), random values."""
    g = torch.Generator().manual_seed(seed)
    sd: dict[str, torch.Tensor] = {}

    def conv(name, cin, cout, k):
        sd[f"{name}.weight"] = torch.randn(cout, cin, k, k, generator=g) / (cin * k * k) ** 0.5
        sd[f"{name}.bias"] = 0.1 * torch.randn(cout, generator=g)

    def norm(name, c):
        sd[f"{name}.weight"] = 1.0 + 0.1 * torch.randn(c, generator=g)
        sd[f"{name}.bias"] = 0.1 * torch.randn(c, generator=g)

    def resnet(name, cin, cout):
        norm(f"{name}.norm1", cin)
        conv(f"{name}.conv1", cin, cout, 3)
        norm(f"{name}.norm2", cout)
        conv(f"{name}.conv2", cout, cout, 3)
        if cin != cout:
            conv(f"{name}.nin_shortcut", cin, cout, 1)

    def attn(name, c):
        norm(f"{name}.norm", c)
        for part in ("q", "k", "v", "proj_out"):
            conv(f"{name}.{part}", c, c, 1)

    def mid(prefix, c):
        resnet(f"{prefix}.mid.block_1", c, c)
        attn(f"{prefix}.mid.attn_1", c)
        resnet(f"{prefix}.mid.block_2", c, c)

    in_ch = Z_DIM * EXPANSION
    z_channels = e_dim = base * 2
    # Encoder2D
    conv("encoder.conv_in", in_ch, base, 3)
    curr_res, block_in, in_ch_mult = RESOLUTION, base, (1, *CH_MULT)
    for i, mult in enumerate(CH_MULT):
        block_in, block_out = base * in_ch_mult[i], base * mult
        for j in range(RES_BLOCKS):
            resnet(f"encoder.down.{i}.block.{j}", block_in, block_out)
            block_in = block_out
            if curr_res in ATTN_RESOLUTIONS:
                attn(f"encoder.down.{i}.attn.{j}", block_in)
        if i != len(CH_MULT) - 1:
            conv(f"encoder.down.{i}.downsample.conv", block_in, block_in, 3)
            curr_res //= 2
    mid("encoder", block_in)
    norm("encoder.norm_out", block_in)
    conv("encoder.conv_out", block_in, z_channels, 3)  # double_z=False
    # Decoder2D
    block_in, curr_res = base * CH_MULT[-1], RESOLUTION // 2 ** (len(CH_MULT) - 1)
    conv("decoder.conv_in", z_channels, block_in, 3)
    mid("decoder", block_in)
    for i in reversed(range(len(CH_MULT))):
        block_out = base * CH_MULT[i]
        for j in range(RES_BLOCKS):
            resnet(f"decoder.up.{i}.block.{j}", block_in, block_out)
            block_in = block_out
            if curr_res in ATTN_RESOLUTIONS:
                attn(f"decoder.up.{i}.attn.{j}", block_in)
        if i != 0:
            conv(f"decoder.up.{i}.upsample.conv", block_in, block_in, 3)
            curr_res *= 2
    norm("decoder.norm_out", block_in)
    conv("decoder.conv_out", block_in, in_ch, 3)
    # VAERes2D + VectorQuantizer(use_voxel=False)
    sd["class_embeds.weight"] = torch.randn(NUM_CLASSES, EXPANSION, generator=g)
    sd["vqvae.embedding.weight"] = torch.empty(N_E, e_dim).uniform_(-1.0 / N_E, 1.0 / N_E, generator=g)
    conv("vqvae.quant_conv", z_channels, e_dim, 1)
    conv("vqvae.post_quant_conv", e_dim, z_channels, 1)
    return sd


# --- OccWorld's forward, from vae_2d_resnet.py / quantizer.py -----------------------------------


def _gn(sd, x, name):
    c = x.shape[1]
    groups = c // 4 if c <= 32 else 32  # OccWorld's Normalize()
    return F.group_norm(x, groups, sd[f"{name}.weight"], sd[f"{name}.bias"], eps=1e-6)


def _conv(sd, x, name, padding):
    return F.conv2d(x, sd[f"{name}.weight"], sd[f"{name}.bias"], padding=padding)


def _swish(x):
    return x * torch.sigmoid(x)


def _resnet(sd, x, name):
    h = _conv(sd, _swish(_gn(sd, x, f"{name}.norm1")), f"{name}.conv1", 1)
    h = _conv(sd, _swish(_gn(sd, h, f"{name}.norm2")), f"{name}.conv2", 1)
    if f"{name}.nin_shortcut.weight" in sd:
        x = _conv(sd, x, f"{name}.nin_shortcut", 0)
    return x + h


def _attn(sd, x, name):
    h_ = _gn(sd, x, f"{name}.norm")
    q, k, v = (_conv(sd, h_, f"{name}.{p}", 0) for p in ("q", "k", "v"))
    b, c, h, w = q.shape
    w_ = torch.bmm(q.reshape(b, c, h * w).permute(0, 2, 1), k.reshape(b, c, h * w)) * (int(c) ** (-0.5))
    w_ = torch.softmax(w_, dim=2)
    h_ = torch.bmm(v.reshape(b, c, h * w), w_.permute(0, 2, 1)).reshape(b, c, h, w)
    return x + _conv(sd, h_, f"{name}.proj_out", 0)


def _mid(sd, h, prefix):
    return _resnet(sd, _attn(sd, _resnet(sd, h, f"{prefix}.mid.block_1"), f"{prefix}.mid.attn_1"), f"{prefix}.mid.block_2")


def _occworld_encode(sd, x_BHWD):
    """VAERes2D.forward_encoder + VectorQuantizer.quant_conv -> (z in codebook space, code indices)."""
    bs, H, W, D = x_BHWD.shape
    h = sd["class_embeds.weight"][x_BHWD].reshape(bs, H, W, D * EXPANSION).permute(0, 3, 1, 2)
    h = _conv(sd, h, "encoder.conv_in", 1)
    for i in range(len(CH_MULT)):
        for j in range(RES_BLOCKS):
            h = _resnet(sd, h, f"encoder.down.{i}.block.{j}")
            if f"encoder.down.{i}.attn.{j}.q.weight" in sd:
                h = _attn(sd, h, f"encoder.down.{i}.attn.{j}")
        if i != len(CH_MULT) - 1:
            h = F.conv2d(h, sd[f"encoder.down.{i}.downsample.conv.weight"],
                         sd[f"encoder.down.{i}.downsample.conv.bias"], stride=2, padding=1)
    h = _conv(sd, _swish(_gn(sd, _mid(sd, h, "encoder"), "encoder.norm_out")), "encoder.conv_out", 1)
    z = _conv(sd, h, "vqvae.quant_conv", 0)
    flat = z.permute(0, 2, 3, 1).reshape(-1, E_DIM)
    emb = sd["vqvae.embedding.weight"]
    d = flat.pow(2).sum(1, keepdim=True) + emb.pow(2).sum(1) - 2 * torch.einsum("bd,dn->bn", flat, emb.T)
    return z, d.argmin(1).reshape(bs, z.shape[2], z.shape[3])


def _occworld_decode(sd, zq_BFxy):
    """post_quant_conv + Decoder2D + VAERes2D.forward_decoder -> logits (B, H, W, D, classes)."""
    h = _conv(sd, _conv(sd, zq_BFxy, "vqvae.post_quant_conv", 0), "decoder.conv_in", 1)
    h = _mid(sd, h, "decoder")
    for i in reversed(range(len(CH_MULT))):
        for j in range(RES_BLOCKS):
            h = _resnet(sd, h, f"decoder.up.{i}.block.{j}")
            if f"decoder.up.{i}.attn.{j}.q.weight" in sd:
                h = _attn(sd, h, f"decoder.up.{i}.attn.{j}")
        if i != 0:  # the skip shapes are exactly 2x here, so OccWorld's pad is empty
            h = _conv(sd, F.interpolate(h, scale_factor=2, mode="nearest"), f"decoder.up.{i}.upsample.conv", 1)
    h = _conv(sd, _swish(_gn(sd, h, "decoder.norm_out")), "decoder.conv_out", 1)
    bs, _, H, W = h.shape
    logits = h.permute(0, 2, 3, 1).reshape(-1, Z_DIM, EXPANSION) @ sd["class_embeds.weight"].T.unsqueeze(0)
    return logits.reshape(bs, H, W, Z_DIM, NUM_CLASSES)


# --- Our model filled module by module (not through the importer's name mapping) ----------------


@torch.no_grad()
def _fill_by_structure(model: SceneVQVAE, sd: dict[str, torch.Tensor]) -> None:
    def put(module, name):
        module.weight.copy_(sd[f"{name}.weight"])
        module.bias.copy_(sd[f"{name}.bias"])

    def resnet(block, name):
        for part in ("norm1", "conv1", "norm2", "conv2"):
            put(getattr(block, part), f"{name}.{part}")
        if not isinstance(block.shortcut, torch.nn.Identity):
            put(block.shortcut, f"{name}.nin_shortcut")

    def attn(block, name):
        put(block.norm, f"{name}.norm")
        put(block.proj_out, f"{name}.proj_out")
        block.qkv.weight.copy_(torch.cat([sd[f"{name}.{p}.weight"] for p in "qkv"]))
        block.qkv.bias.copy_(torch.cat([sd[f"{name}.{p}.bias"] for p in "qkv"]))

    def mid(m, prefix):
        resnet(m.block1, f"{prefix}.mid.block_1")
        attn(m.attn, f"{prefix}.mid.attn_1")
        resnet(m.block2, f"{prefix}.mid.block_2")

    enc, dec, top = model.encoder, model.decoder, len(model.config.channel_mults) - 1
    for part in ("conv_in", "norm_out", "conv_out"):
        put(getattr(enc, part), f"encoder.{part}")
        put(getattr(dec, part), f"decoder.{part}")
    for i, (level, down) in enumerate(zip(enc.levels, enc.downsamples, strict=True)):
        for j, (block, a) in enumerate(zip(level.blocks, level.attns, strict=True)):
            resnet(block, f"encoder.down.{i}.block.{j}")
            if not isinstance(a, torch.nn.Identity):
                attn(a, f"encoder.down.{i}.attn.{j}")
        if not isinstance(down, torch.nn.Identity):
            put(down.conv, f"encoder.down.{i}.downsample.conv")
    for k, (level, up) in enumerate(zip(dec.levels, dec.upsamples, strict=True)):
        i = top - k  # ours decode in order, OccWorld's up.{i} is by resolution
        for j, (block, a) in enumerate(zip(level.blocks, level.attns, strict=True)):
            resnet(block, f"decoder.up.{i}.block.{j}")
            if not isinstance(a, torch.nn.Identity):
                attn(a, f"decoder.up.{i}.attn.{j}")
        if not isinstance(up, torch.nn.Identity):
            put(up.conv, f"decoder.up.{i}.upsample.conv")
    mid(enc.mid, "encoder")
    mid(dec.mid, "decoder")
    put(enc.quant_conv, "vqvae.quant_conv")
    put(dec.post_quant_conv, "vqvae.post_quant_conv")
    model.quantizer.codebook.weight.copy_(sd["vqvae.embedding.weight"])
    dec.class_embed.weight.copy_(sd["class_embeds.weight"])


@pytest.fixture(scope="module")
def occworld_sd():
    return _occworld_state_dict()


def _training_checkpoint(sd):
    """What OccWorld's train.py torch.saves: the state dict beside optimizer / scheduler / counters."""
    names = list(sd)
    return {
        "state_dict": sd,
        "optimizer": {
            "state": {0: {"step": torch.tensor(1.0), "exp_avg": torch.zeros(3), "exp_avg_sq": torch.zeros(3)}},
            "param_groups": [{"lr": 1e-6, "betas": (0.9, 0.999), "eps": 1e-8, "weight_decay": 0.01,
                              "amsgrad": False, "params": list(range(len(names)))}],
        },
        "scheduler": {"t_initial": 200, "lr_min": 1e-6, "warmup_t": 200, "t_in_epochs": False,
                      "noise_range_t": None, "noise_type": "normal", "base_values": [1e-3]},
        "epoch": 200,
        "global_iter": 123,
    }


def test_occworlds_config_is_our_paper_vqvae_and_every_key_maps_exactly_once(occworld_sd):
    config = occworld_vqvae_config(occworld_sd, "occworld")
    assert config == VQVAEConfig.full() == preset("paligemma2-3b-224").vqvae
    ours = vqvae_state_from_occworld(occworld_sd, config, "occworld")
    expected = SceneVQVAE(config).state_dict()
    assert ours.keys() == expected.keys()
    assert all(ours[k].shape == expected[k].shape for k in expected)
    # 6 attention blocks (2 + mid per side) store q, k, v apart: 4 more tensors each than our qkv.
    assert len(occworld_sd) == len(expected) + 6 * 4 == 222
    assert sum(v.numel() for v in occworld_sd.values()) == sum(v.numel() for v in ours.values())
    assert torch.equal(ours["decoder.levels.0.blocks.0.conv1.weight"], occworld_sd["decoder.up.2.block.0.conv1.weight"])
    assert torch.equal(ours["decoder.upsamples.1.conv.bias"], occworld_sd["decoder.up.1.upsample.conv.bias"])
    v = occworld_sd["encoder.down.2.attn.1.v.weight"]
    assert torch.equal(ours["encoder.levels.2.attns.1.qkv.weight"][2 * v.shape[0]:], v)


def test_cli_import_writes_a_vqvae_run_that_fits_the_paper_preset(occworld_sd, tmp_path, capsys):
    from occvla.train.occvla_task import _check_vqvae_matches

    path = tmp_path / "epoch_200.pth"
    torch.save(_training_checkpoint(occworld_sd), path)
    run = tmp_path / "occworld_vqvae"
    assert main(["import-occworld", str(path), "--out", str(run)]) == 0
    assert "it is the paligemma2-3b-224 preset's VQ-VAE" in capsys.readouterr().out
    source = resolve_checkpoint(run)  # manifest verified
    assert source == run / "checkpoints" / "step_00000000"
    assert read_model_config(source / MODEL_CONFIG_FILE) == VQVAEConfig.full()
    _check_vqvae_matches(source, preset("paligemma2-3b-224").vqvae)  # what vqvae_from checks first
    weights = load_model_weights(run)
    expected = vqvae_state_from_occworld(occworld_sd, VQVAEConfig.full(), "x")
    assert weights.keys() == expected.keys()
    assert all(torch.equal(weights[k], expected[k]) for k in expected)
    trainer = json.loads((source / TRAINER_FILE).read_text())
    assert trainer["step"] == 0 and trainer["config"]["stage"] == "vqvae"
    assert "imported from an OccWorld VQ-VAE checkpoint" in trainer["config"]["note"]
    assert trainer["config"]["imported_from"] == str(path.resolve())
    # A second import into the same run is refused rather than mixed in.
    assert main(["import-occworld", str(path), "--out", str(run)]) == 1
    assert "already holds checkpoints" in capsys.readouterr().err


def test_imported_decode_is_bit_identical_to_our_model_loaded_directly_and_matches_occworlds_forward(
    occworld_sd, tmp_path
):
    path = tmp_path / "vqvae.pth"
    torch.save(occworld_sd, path)  # a bare state dict is accepted too
    written, _, _ = import_occworld(path, tmp_path / "run", grid_xy=SMALL_GRID_XY)
    config = read_model_config(written / MODEL_CONFIG_FILE)
    assert config == replace(VQVAEConfig.full(), grid_xyz=(*SMALL_GRID_XY, Z_DIM))
    imported = SceneVQVAE(config).eval()
    imported.load_state_dict(load_model_weights(written), strict=True)
    direct = SceneVQVAE(config).eval()
    _fill_by_structure(direct, occworld_sd)

    g = torch.Generator().manual_seed(1)
    zq_BFxy = 0.5 * torch.randn(2, E_DIM, *config.latent_xy, generator=g)
    labels_BXYZ = torch.randint(0, NUM_CLASSES, (2, *config.grid_xyz), generator=g)
    with torch.no_grad():
        logits = imported.decode(zq_BFxy)
        assert torch.equal(logits, direct.decode(zq_BFxy))
        assert torch.equal(imported.encode(labels_BXYZ), direct.encode(labels_BXYZ))
        ref_logits = _occworld_decode(occworld_sd, zq_BFxy)
        ref_z, ref_idx = _occworld_encode(occworld_sd, labels_BXYZ)
        _, _, idx = imported.quantize(ref_z)
        z = imported.encode(labels_BXYZ)
    # SDPA vs OccWorld's bmm-softmax and one qkv conv vs three: the same sums in another order.
    assert logits.shape == (2, NUM_CLASSES, *config.grid_xyz)
    scale = ref_logits.abs().max()
    torch.testing.assert_close(logits.permute(0, 2, 3, 4, 1), ref_logits, rtol=0, atol=1e-5 * scale)
    torch.testing.assert_close(z, ref_z, rtol=0, atol=1e-5 * ref_z.abs().max())
    assert torch.equal(idx, ref_idx)


def test_stage2_vqvae_from_puts_the_imported_decoder_into_the_occupancy_head(occworld_sd, tmp_path):
    from occvla.data.tokenizer import build_tiny_tokenizer
    from occvla.train.config import TrainConfig
    from occvla.train.occvla_task import build_model

    path = tmp_path / "vqvae.pth"
    torch.save(_training_checkpoint(occworld_sd), path)
    written, imported, _ = import_occworld(path, tmp_path / "occworld_vqvae", grid_xy=SMALL_GRID_XY)
    tiny = preset("tiny")  # tiny backbone, OccWorld's VQ-VAE (on the small grid)
    model_config = replace(tiny, vqvae=imported.config, occ_head=OccupancyHeadConfig.for_vqvae(
        imported.config, hidden_size=tiny.backbone.text_hidden_size, patch_size=2))
    config_file = tmp_path / "model.json"
    config_file.write_text(config_to_json(model_config))
    config = TrainConfig(stage=Stage.JOINT_OCC_LANGUAGE, model_config=str(config_file),
                         vqvae_from=str(tmp_path / "occworld_vqvae"))
    model, _ = build_model(config, build_tiny_tokenizer(["a scene", "go straight"], vocab_size=300))
    head = model.occ_head.decoder.state_dict()
    assert head.keys() == imported.decoder.state_dict().keys()
    assert all(torch.equal(v, imported.decoder.state_dict()[k]) for k, v in head.items())
    zq = torch.randn(1, E_DIM, *imported.config.latent_xy, generator=torch.Generator().manual_seed(2))
    with torch.no_grad():
        assert torch.equal(model.occ_head.decoder.eval()(zq), imported.eval().decode(zq))


def test_world_model_and_ddp_wrappings_unwrap_as_occworld_loads_them(occworld_sd):
    world = {**{f"vae.{k}": v for k, v in occworld_sd.items()},
             "transformer.blocks.0.weight": torch.zeros(2), "pose_encoder.fc.weight": torch.zeros(2)}
    state, notes = unwrap_occworld_state({"state_dict": {f"module.{k}": v for k, v in world.items()}}, "w")
    assert state.keys() == occworld_sd.keys()
    assert notes == ["stripped the 'module.' prefix",
                     "took the world model's 'vae.' part; left out transformer.* (1 tensors), pose_encoder.* (1 tensors)"]
    stray, _ = unwrap_occworld_state({**world, "img_neck.weight": torch.zeros(2)}, "w")
    with pytest.raises(CheckpointKeyError, match=r"left-over \(unmapped\) keys: img_neck\.weight"):
        vqvae_state_from_occworld(stray, VQVAEConfig.full(), "w")
    with pytest.raises(CheckpointKeyError, match="entries that are not tensors: epoch"):
        unwrap_occworld_state({"epoch": 3, **occworld_sd}, "w")


def test_a_missing_left_over_or_reshaped_key_is_refused_by_name(occworld_sd):
    config = VQVAEConfig.full()
    missing = {k: v for k, v in occworld_sd.items() if k != "decoder.up.1.upsample.conv.bias"}
    with pytest.raises(CheckpointKeyError, match=r"missing keys: decoder\.up\.1\.upsample\.conv\.bias$"):
        vqvae_state_from_occworld(missing, config, "ckpt")
    extra = {**occworld_sd, "decoder.up.0.block.0.temb_proj.weight": torch.zeros(64, 512)}
    with pytest.raises(CheckpointKeyError, match=r"left-over \(unmapped\) keys: decoder\.up\.0\.block\.0\.temb_proj\.weight$"):
        vqvae_state_from_occworld(extra, config, "ckpt")
    # use_voxel=True: OccWorld's 3D quant convs are not our 2D ones.
    voxel = {**occworld_sd, "vqvae.quant_conv.weight": occworld_sd["vqvae.quant_conv.weight"][..., None]}
    with pytest.raises(CheckpointKeyError, match=r"mismatched keys: vqvae\.quant_conv\.weight \(128, 128, 1, 1, 1\) "
                                                 r"!= encoder\.quant_conv\.weight \(128, 128, 1, 1\)"):
        vqvae_state_from_occworld(voxel, config, "ckpt")
    # An attention block at another level (attn_resolutions other than (50,)) is not our architecture.
    attn_elsewhere = {**occworld_sd, "encoder.down.1.attn.0.q.weight": torch.zeros(128, 128, 1, 1)}
    with pytest.raises(CheckpointKeyError, match=r"left-over \(unmapped\) keys: encoder\.down\.1\.attn\.0\.q\.weight"):
        vqvae_state_from_occworld(attn_elsewhere, config, "ckpt")


def test_checkpoints_that_are_not_our_architecture_are_refused_saying_why(occworld_sd):
    no_vq = {k: v for k, v in occworld_sd.items() if not k.startswith("vqvae.")}  # vqvae_cfg=None: a KL VAE
    with pytest.raises(CheckpointKeyError, match=r"missing keys: vqvae\.embedding\.weight"):
        occworld_vqvae_config(no_vq, "ckpt")
    double_z = {**occworld_sd, "encoder.conv_out.weight": torch.zeros(256, 256, 3, 3)}
    with pytest.raises(CheckpointKeyError, match="encoder.conv_out gives 256 channels but the codebook's vectors are 128"):
        occworld_vqvae_config(double_z, "ckpt")
    # base channel 16: OccWorld normalises 16 / 32 channels with C // 4 groups, 64 with 32.
    narrow = _occworld_state_dict(base=16)
    with pytest.raises(CheckpointKeyError, match=r"different GroupNorm group counts \{16: 4, 32: 8, 64: 32\}"):
        occworld_vqvae_config(narrow, "ckpt")


def test_a_file_that_needs_unpickling_code_is_refused(occworld_sd, tmp_path, capsys):
    path = tmp_path / "with_args.pth"
    torch.save({"state_dict": occworld_sd, "args": argparse.Namespace(lr=1e-3)}, path)
    assert main(["import-occworld", str(path), "--out", str(tmp_path / "run")]) == 1
    err = capsys.readouterr().err
    assert "weights_only=True) refused it" in err and "never unpickles code" in err
    assert not (tmp_path / "run" / "checkpoints").exists()
    (tmp_path / "garbage.pth").write_bytes(b"not a checkpoint")
    assert main(["import-occworld", str(tmp_path / "garbage.pth"), "--out", str(tmp_path / "run")]) == 1
    assert "garbage.pth" in capsys.readouterr().err
