"""OccVLA: PaliGemma2 + the implicit occupancy stream + occupancy and planning heads.

Shape legend: B batch, V camera views, L training text length, P prompt length, N image tokens
(V x tokens per view), Q occupancy queries, D text hidden size, Vo vocabulary, T future waypoints,
C occupancy classes, X/Y/Z the model's occupancy grid.

The text path is the stock Hugging Face forward (`PaliGemmaForConditionalGeneration`), untouched: the
occupancy stream reads the image K/V from that forward's cache afterwards, so text logits are bit
for bit those of stock PaliGemma with the same weights, whether the stream runs or not, and skipping
it at inference costs nothing. The only verbs are `compute_loss(observation, targets, stage)` and
`predict(observation)`: inference takes the inputs alone (`occvla.data.batch.Observation`), never a label.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch
import torch.distributed as dist
from torch import nn
from torch.distributed.fsdp import FSDPModule
from torch.nn import functional as F
from transformers import PaliGemmaForConditionalGeneration
from transformers.cache_utils import Cache

from occvla.core.meta_action import MetaAction, parse_meta_action
from occvla.data.batch import Observation, Targets
from occvla.models.adapters import ResidualAdapters, inject_lora
from occvla.models.backbone import build_backbone, count_parameters, load_backbone
from occvla.models.config import AdapterKind, OccVLAConfig, PlanningMetaSource
from occvla.models.occupancy_head import OccupancyHead
from occvla.models.occupancy_stream import OccupancyStream, first_image_index, image_kv_from_cache
from occvla.models.outputs import LossOutput, Prediction
from occvla.models.planning_head import PlanningHead
from occvla.models.stage import Stage
from occvla.models.vqvae import SceneDecoder

IGNORE_INDEX = -100  # Hugging Face's "no loss here" label
PALIGEMMA_POSITION_OFFSET = 1  # PaliGemma's position ids are 1-based


def position_ids_from_mask(attention_mask_BL: torch.Tensor) -> torch.Tensor:
    """The position ids `generate` gives PaliGemma (cumulative over real tokens, 1-based, pads at 1), so
    a forward of a left-padded prompt is the same computation as generate's prefill."""
    positions = (attention_mask_BL.long().cumsum(-1) - 1).masked_fill(attention_mask_BL == 0, 0)
    return positions + PALIGEMMA_POSITION_OFFSET


def cache_of(output) -> Cache:
    """The K/V cache of a Hugging Face forward or `generate` output. Transformers renamed the field
    `past_key_values` -> `cache` within 5.x (5.17, on the GPU machine, has only `past_key_values`; 5.27
    has `cache` and warns on the old name); pyproject allows both (transformers>=5.0,<6)."""
    fields = getattr(output, "__dataclass_fields__", {})
    return output.cache if "cache" in fields else output.past_key_values


class _FirstOutput:
    """Forward hook keeping a module's first output: generate's prefill is the final norm's first call."""

    def __init__(self) -> None:
        self.value: torch.Tensor | None = None

    def __call__(self, module: nn.Module, inputs: tuple, output: torch.Tensor) -> None:
        if self.value is None:
            self.value = output


@dataclass
class JointOutput:
    """One text forward (training or prompt layout) and, when asked, the occupancy stream on its cache."""

    text_logits_BKV: torch.Tensor  # logits at positions [N, L): every position that can carry text loss
    text_loss: torch.Tensor | None  # mean next-token CE over labelled tokens (None without labels)
    final_hidden_BLD: torch.Tensor  # final-normed hidden states of every position
    cache: Cache
    query_hidden_BQD: torch.Tensor | None = None
    occ_logits_BCXYZ: torch.Tensor | None = None


class OccVLA(nn.Module):
    def __init__(
        self, config: OccVLAConfig, backbone: PaliGemmaForConditionalGeneration | None = None
    ) -> None:
        super().__init__()
        self.config = config
        self.backbone = backbone if backbone is not None else build_backbone(config.backbone)
        lm = self.language_model
        hidden = config.backbone.text_hidden_size
        if config.adapters.kind is AdapterKind.BOTTLENECK:
            self.adapters = ResidualAdapters(len(lm.layers), hidden, config.adapters.bottleneck_dim)
            self.adapters.attach(lm.layers)
        elif config.adapters.kind is AdapterKind.LORA:
            inject_lora(lm, config.adapters)
        self.stream = OccupancyStream(config.stream, config.occ_head.query_grid, hidden)
        self.occ_head = OccupancyHead(config.occ_head, SceneDecoder(config.vqvae))
        self.planning_head = PlanningHead(config.planning)
        self.tokenizer = None  # set with `attach_tokenizer`; predict() decodes with it

    @classmethod
    def from_backbone_dir(
        cls, config: OccVLAConfig, directory: str | Path, dtype: torch.dtype = torch.float32
    ) -> OccVLA:
        """OccVLA around PaliGemma2 weights from a local HF directory (stock or `save_pretrained`); every
        backbone key must match, the new modules (adapters, queries, heads) start fresh."""
        return cls(config, backbone=load_backbone(config.backbone, directory, dtype=dtype)).to(dtype)

    def attach_tokenizer(self, tokenizer) -> OccVLA:
        """Anything with `decode(ids, skip_special_tokens=True)` (the HF tokenizer of occvla.data.tokenizer)."""
        self.tokenizer = tokenizer
        return self

    def parameter_counts(self) -> dict[str, int]:
        """Parameters of the stock backbone and of each module OccVLA adds (tied weights once)."""
        counts = {"backbone": count_parameters(self.backbone)}
        if self.config.adapters.kind is AdapterKind.BOTTLENECK:
            counts["adapters"] = count_parameters(self.adapters)
        elif self.config.adapters.kind is AdapterKind.LORA:
            lora = sum(p.numel() for n, p in self.backbone.named_parameters() if ".lora_" in n)
            counts["backbone"] -= lora
            counts["lora"] = lora
        counts["occupancy queries"] = count_parameters(self.stream)
        counts["occupancy projector"] = count_parameters(self.occ_head.projector)
        counts["VQ-VAE decoder"] = count_parameters(self.occ_head.decoder)
        counts["planning head"] = count_parameters(self.planning_head)
        return counts

    @property
    def language_model(self) -> nn.Module:
        return self.backbone.model.language_model

    # ---- the text forward and the stream on its cache -------------------------------------------

    def _pixel_values(self, observation: Observation) -> torch.Tensor:
        dtype = self.backbone.model.vision_tower.dtype
        return observation.images_BVCHW.flatten(0, 1).to(dtype)  # (B*V, 3, H, W): V images per sample

    def text_forward(
        self,
        input_ids_BL: torch.Tensor,
        attention_mask_BL: torch.Tensor,
        token_type_ids_BL: torch.Tensor,
        pixel_values: torch.Tensor,
        labels_BL: torch.Tensor | None = None,
        with_occupancy: bool = False,
        label_weights_BL: torch.Tensor | None = None,
    ) -> JointOutput:
        n_img = self.config.backbone.num_image_tokens
        length = input_ids_BL.shape[1]
        capture = _FirstOutput()
        handle = self.language_model.norm.register_forward_hook(capture)
        try:
            out = self.backbone(
                input_ids=input_ids_BL,
                pixel_values=pixel_values,
                attention_mask=attention_mask_BL,
                token_type_ids=token_type_ids_BL,
                position_ids=position_ids_from_mask(attention_mask_BL),
                use_cache=True,
                # Image tokens never carry text loss; at the 3B scale their logits would be ~85 % of a
                # (B, L, 257k) tensor. Every position after the image block is kept.
                logits_to_keep=length - n_img,
            )
        finally:
            handle.remove()
        text_loss = None
        if labels_BL is not None and label_weights_BL is None:
            targets = labels_BL[:, n_img + 1 :].flatten()  # the logit at position t predicts token t + 1
            summed = F.cross_entropy(
                out.logits[:, :-1].float().flatten(0, 1), targets, ignore_index=IGNORE_INDEX, reduction="sum"
            )
            # Mean over labelled tokens; a batch without any gives 0, not NaN, and no host sync.
            text_loss = summed / (targets != IGNORE_INDEX).sum().clamp(min=1)
        elif labels_BL is not None:
            targets = labels_BL[:, n_img + 1 :].flatten()
            token_loss = F.cross_entropy(
                out.logits[:, :-1].float().flatten(0, 1), targets, ignore_index=IGNORE_INDEX, reduction="none"
            )
            # The weighted mean over labelled tokens (ignored ones give 0 loss and weigh 0).
            weights = label_weights_BL[:, n_img + 1 :].flatten().to(token_loss.dtype) * (targets != IGNORE_INDEX)
            text_loss = (token_loss * weights).sum() / weights.sum().clamp(min=1e-6)
        result = JointOutput(out.logits, text_loss, capture.value, cache_of(out))
        if with_occupancy:
            result.query_hidden_BQD = self.occupancy_from_cache(result.cache, input_ids_BL, attention_mask_BL)
            result.occ_logits_BCXYZ = self.occ_head(result.query_hidden_BQD)
        return result

    def joint_forward(self, observation: Observation, targets: Targets, with_occupancy: bool) -> JointOutput:
        """The training layout (right-padded prompt + target, the targets' text) on the observation's images."""
        return self.text_forward(
            targets.input_ids_BL,
            targets.attention_mask_BL,
            targets.token_type_ids_BL,
            self._pixel_values(observation),
            labels_BL=targets.labels_BL,
            with_occupancy=with_occupancy,
            label_weights_BL=targets.label_weights_BL,
        )

    def prefill(self, observation: Observation, with_occupancy: bool = False) -> JointOutput:
        """The generation layout (left-padded prompt), computed as generate's prefill computes it."""
        return self.text_forward(
            observation.prompt_ids_BP,
            observation.prompt_mask_BP,
            torch.zeros_like(observation.prompt_ids_BP),  # the whole prompt is the bidirectional prefix
            self._pixel_values(observation),
            with_occupancy=with_occupancy,
        )

    def occupancy_from_cache(
        self, cache: Cache, input_ids_BL: torch.Tensor, attention_mask_BL: torch.Tensor
    ) -> torch.Tensor:
        """(B, Q, D) occupancy-query states from a text forward's cache; images are not re-encoded."""
        if cache is None or len(cache.layers) != len(self.language_model.layers):
            # Hugging Face's gradient_checkpointing_enable() drops the cache inside checkpointed layers.
            raise ValueError(
                "the occupancy stream needs the text forward's K/V cache of every layer; it is missing "
                "(Hugging Face gradient checkpointing sets cache=None; checkpoint only modules that do not "
                "write the cache, e.g. each layer's mlp)"
            )
        start_B = first_image_index(input_ids_BL, self.config.backbone.image_token_id)
        image_kv = image_kv_from_cache(cache, start_B, self.config.backbone.num_image_tokens)
        rope_position_B = position_ids_from_mask(attention_mask_BL).gather(1, start_B[:, None])[:, 0]
        return self.stream(self.language_model, image_kv, rope_position_B)

    def pooled_visual(self, final_hidden_BLD: torch.Tensor, input_ids_BL: torch.Tensor) -> torch.Tensor:
        """(B, D) mean of the final hidden states at the image token positions (planning-head input)."""
        is_image_BL1 = (input_ids_BL == self.config.backbone.image_token_id).unsqueeze(-1)
        summed_BD = (final_hidden_BLD * is_image_BL1).sum(dim=1)
        return summed_BD / self.config.backbone.num_image_tokens

    # ---- the two verbs --------------------------------------------------------------------------

    def forward(self, observation: Observation, targets: Targets, stage: Stage) -> LossOutput:
        """= compute_loss, so DDP/FSDP wrappers that need a forward() call see the training step."""
        return self.compute_loss(observation, targets, stage)

    def compute_loss(self, observation: Observation, targets: Targets, stage: Stage) -> LossOutput:
        if stage is Stage.DRIVING_FINETUNE:
            text_loss = self.joint_forward(observation, targets, with_occupancy=False).text_loss
            return LossOutput(total=text_loss, terms={"text": text_loss.detach()})
        if stage is Stage.JOINT_OCC_LANGUAGE:
            out = self.joint_forward(observation, targets, with_occupancy=True)
            occ_loss = self.occ_head.loss(out.occ_logits_BCXYZ, targets.occ_labels_BXYZ, targets.occ_mask_BXYZ)
            total = out.text_loss + self.config.occ_loss_weight * occ_loss
            return LossOutput(total=total, terms={"text": out.text_loss.detach(), "occ": occ_loss.detach()})
        if stage is Stage.PLANNING_HEAD:
            return self._planning_loss(observation, targets)
        raise ValueError(f"OccVLA.compute_loss does not train {stage!r} (the VQ-VAE trains standalone)")

    def _planning_loss(self, observation: Observation, targets: Targets) -> LossOutput:
        # Stage 3 trains the planning head only: the VLM side runs without a graph.
        with torch.no_grad():
            if self.config.planning_meta_source is PlanningMetaSource.PREDICTED:
                generated = self._generate(observation, self.config.max_new_tokens)
                velocity_B, direction_B, _, _ = self._parse(generated.texts)
                velocity_B, direction_B = (
                    velocity_B.to(observation.velocity_B2.device),
                    direction_B.to(observation.velocity_B2.device),
                )
                pooled_BD = generated.pooled_BD
            else:
                out = self.prefill(observation)
                pooled_BD = self.pooled_visual(out.final_hidden_BLD, observation.prompt_ids_BP)
                # Teacher forcing: the labelled meta action (or stage 3's cached prediction of it).
                velocity_B, direction_B = targets.meta_velocity_B, targets.meta_direction_B
        return self.planning_loss_from(observation, targets, pooled_BD, velocity_B, direction_B)

    def planning_loss_from(self, observation: Observation, targets: Targets, pooled_BD: torch.Tensor,
                           velocity_B: torch.Tensor, direction_B: torch.Tensor) -> LossOutput:
        """Stage 3's loss given the VLM's side (pooled visual vectors, meta actions): what
        `compute_loss` computes after running the VLM, and what stage 3 computes from its cache of them."""
        waypoints_BT2 = self.plan(observation, velocity_B, direction_B, pooled_BD)
        # Frames without a meta-action label (too little future, see PrepareConfig.min_future_steps)
        # are not planner training frames; the missing waypoints of the others are masked.
        valid_BT = targets.future_valid_BT & targets.meta_action_valid_B[:, None]
        loss = self.planning_head.loss(waypoints_BT2, targets.ego_future_BT2, valid_BT)
        return LossOutput(total=loss, terms={"plan": loss.detach()})

    def plan(
        self,
        observation: Observation,
        velocity_B: torch.Tensor,
        direction_B: torch.Tensor,
        pooled_BD: torch.Tensor,
    ) -> torch.Tensor:
        """(B, T, 2) waypoints from the meta action, current velocity, pooled visual tokens, ego history:
        what `predict` does after generating. A head without the visual input (`use_visual` off) reads
        only `pooled_BD`'s shape, so given the meta actions `predict` would parse it plans the same
        without the VLM (`occvla.experiments.visual_control`)."""
        dtype = next(self.planning_head.parameters()).dtype
        return self.planning_head(
            velocity_B,
            direction_B,
            observation.velocity_B2.to(dtype),
            pooled_BD.to(dtype),
            observation.ego_history_BT2.to(dtype),
            observation.history_valid_BT,
        )

    @torch.no_grad()
    def predict(
        self,
        observation: Observation,
        with_occupancy: bool = False,
        max_new_tokens: int | None = None,
    ) -> Prediction:
        """Greedy CoT -> parsed meta action -> waypoints; occupancy (class ids) only when asked, from the
        prefill's cached image K/V. Text and waypoints do not depend on `with_occupancy`."""
        generated = self._generate(observation, max_new_tokens or self.config.max_new_tokens)
        velocity_B, direction_B, actions, parsed = self._parse(generated.texts)
        device = observation.velocity_B2.device
        waypoints_BT2 = self.plan(observation, velocity_B.to(device), direction_B.to(device), generated.pooled_BD)
        occupancy_BXYZ = None
        if with_occupancy:
            hidden_BQD = self.occupancy_from_cache(
                generated.cache, observation.prompt_ids_BP, observation.prompt_mask_BP
            )
            occupancy_BXYZ = self.occ_head(hidden_BQD).argmax(dim=1)
        return Prediction(
            texts=generated.texts,
            meta_actions=actions,
            meta_action_parsed=parsed,
            waypoints_BT2=waypoints_BT2.float(),
            occupancy_BXYZ=occupancy_BXYZ,
        )

    # ---- generation helpers ---------------------------------------------------------------------

    def _generate(self, observation: Observation, max_new_tokens: int) -> _Generated:
        if self.tokenizer is None:
            raise ValueError(
                "OccVLA has no tokenizer to decode generated text: call attach_tokenizer(tok) first"
            )
        bb = self.config.backbone
        capture = _FirstOutput()
        handle = self.language_model.norm.register_forward_hook(capture)
        try:
            out = self.backbone.generate(
                **self.generate_inputs(observation, max_new_tokens), return_dict_in_generate=True,
                synced_gpus=self._sharded_across_processes(),
            )
        finally:
            handle.remove()
        new_ids_BT = out.sequences[:, observation.prompt_ids_BP.shape[1] :].tolist()
        texts = []
        for row in new_ids_BT:
            if bb.eos_token_id in row:
                row = row[: row.index(bb.eos_token_id)]
            texts.append(self.tokenizer.decode(row, skip_special_tokens=True))
        pooled_BD = self.pooled_visual(capture.value, observation.prompt_ids_BP)
        return _Generated(texts=texts, pooled_BD=pooled_BD, cache=cache_of(out))

    def _sharded_across_processes(self) -> bool:
        """Under FSDP2 every forward gathers each layer's parameters with every process, so a process
        whose rows reached <eos> must keep stepping until all have (Hugging Face's `synced_gpus`).
        Transformers turns it on by itself only for modules it sharded itself; ours are sharded by
        `occvla.train.distributed`, so it is asked for here."""
        if not (dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1):
            return False
        return any(isinstance(m, FSDPModule) for m in self.modules())

    def generate_inputs(self, observation: Observation, max_new_tokens: int) -> dict:
        """The exact `generate` arguments predict() uses (the benchmark's stock baseline uses them too)."""
        bb = self.config.backbone
        return dict(
            input_ids=observation.prompt_ids_BP,
            attention_mask=observation.prompt_mask_BP,
            pixel_values=self._pixel_values(observation),
            token_type_ids=torch.zeros_like(observation.prompt_ids_BP),
            max_new_tokens=max_new_tokens,
            do_sample=False,
            pad_token_id=bb.pad_token_id,
            eos_token_id=bb.eos_token_id,
        )

    @staticmethod
    def _parse(texts: list[str]) -> tuple[torch.Tensor, torch.Tensor, list[MetaAction], list[bool]]:
        """Meta actions read from generated texts: (velocity ids (B,), direction ids (B,), actions,
        parsed flags); unreadable text gives the flagged fallback, never an exception."""
        results = [parse_meta_action(t) for t in texts]
        actions = [r.action for r in results]
        velocity_B = torch.tensor([int(a.velocity) for a in actions], dtype=torch.long)
        direction_B = torch.tensor([int(a.direction) for a in actions], dtype=torch.long)
        return velocity_B, direction_B, actions, [r.parsed for r in results]


@dataclass
class _Generated:
    texts: list[str]
    pooled_BD: torch.Tensor
    cache: Cache
