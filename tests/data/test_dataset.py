"""DrivingDataset + collate_driving on the prepared micro world: the DrivingBatch contract."""

import numpy as np
import pytest
import torch

from occvla.constants import FUTURE_STEPS, HISTORY_STEPS, NUM_VIEWS
from occvla.data.dataset import DatasetConfig, DrivingDataset
from occvla.data.dataset_options import OccMaskMode, TextTask
from occvla.data.errors import DataFormatError
from occvla.data.occ3d import load_occ3d_label
from occvla.data.occ_pool import pool_mask, pool_semantics
from occvla.data.records import read_index
from occvla.data.tokenizer import IGNORE_INDEX, load_tokenizer

ALL_TASKS = (TextTask.COT, TextTask.QA, TextTask.DESCRIPTION)


@pytest.fixture(scope="module")
def tokenizer(micro_splits):
    return load_tokenizer(micro_splits["train"] / "tokenizer")


def test_batch_follows_the_driving_batch_contract(micro_splits, tokenizer):
    config = DatasetConfig.tiny(tasks=ALL_TASKS)
    ds = DrivingDataset(micro_splits["train"], config, tokenizer)
    index = read_index(micro_splits["train"])
    # A CoT item only where the frame has a meta-action label; a description for every frame.
    labelled = sum(e.has_meta_action for e in index.entries)
    assert 0 < labelled < len(index.entries)
    assert len(ds) == labelled + len(index.entries) + sum(e.num_qa for e in index.entries)
    rows = [0, 1, 2]  # frame 0: cot, its first question, ... (frame-major, task order)
    batch = ds.collate_fn([ds[i] for i in rows])
    b, n_img = len(rows), NUM_VIEWS * config.image_tokens_per_view
    assert batch.observation.images_BVCHW.shape == (b, NUM_VIEWS, 3, 112, 112) and batch.observation.images_BVCHW.dtype == torch.float32
    assert -1.0 <= batch.observation.images_BVCHW.min() and batch.observation.images_BVCHW.max() <= 1.0
    assert batch.targets.occ_labels_BXYZ.shape == (b, 100, 100, 8) and batch.targets.occ_labels_BXYZ.dtype == torch.int64
    assert batch.targets.occ_mask_BXYZ.dtype == torch.bool
    assert batch.observation.ego_history_BT2.shape == (b, HISTORY_STEPS, 2) and batch.targets.ego_future_BT2.shape == (b, FUTURE_STEPS, 2)
    assert batch.targets.future_valid_BT.dtype == torch.bool and batch.targets.meta_velocity_B.dtype == torch.int64
    assert batch.tasks[0] == "cot" and batch.target_texts[0].endswith(".")
    image_id = tokenizer.convert_tokens_to_ids("<image>")
    for row in range(b):
        real = batch.targets.attention_mask_BL[row].bool()
        ids = batch.targets.input_ids_BL[row][real]
        assert ids[:n_img].eq(image_id).all() and ids[n_img] == tokenizer.bos_token_id
        target = batch.targets.labels_BL[row] != IGNORE_INDEX
        assert tokenizer.decode(batch.targets.input_ids_BL[row][target]) == batch.target_texts[row] + "<eos>"
        assert batch.targets.token_type_ids_BL[row][target].eq(1).all() and batch.targets.token_type_ids_BL[row][real & ~target].eq(0).all()
        assert real[: int(real.sum())].all()  # right padded
        prompt = batch.observation.prompt_ids_BP[row][batch.observation.prompt_mask_BP[row].bool()]
        assert batch.observation.prompt_mask_BP[row][-1] == 1  # left padded
        assert tokenizer.decode(prompt[n_img + 1 :]) == batch.prompt_texts[row] + "\n"
        assert torch.equal(prompt, ids[: len(prompt)])


def test_occupancy_is_the_pooled_label_with_the_configured_mask(micro_splits, tokenizer):
    split = micro_splits["train"]
    ds_cam = DrivingDataset(split, DatasetConfig.tiny(), tokenizer)
    record = ds_cam.record(0)
    label = load_occ3d_label(ds_cam.occ3d_root / record.occ_path)
    sample = ds_cam[0]
    assert np.array_equal(sample.occ_labels_XYZ.numpy(), pool_semantics(label.semantics_XYZ, (100, 100, 8)))
    assert np.array_equal(sample.occ_mask_XYZ.numpy(), pool_mask(label.mask_camera_XYZ, (100, 100, 8)))
    lidar = DrivingDataset(split, DatasetConfig.tiny(occ_mask=OccMaskMode.LIDAR), tokenizer)[0]
    assert np.array_equal(lidar.occ_mask_XYZ.numpy(), pool_mask(label.mask_lidar_XYZ, (100, 100, 8)))
    assert DrivingDataset(split, DatasetConfig.tiny(occ_mask=OccMaskMode.NONE), tokenizer)[0].occ_mask_XYZ.all()
    full = DrivingDataset(split, DatasetConfig.tiny(occ_grid_xyz=(200, 200, 16)), tokenizer)[0]
    assert np.array_equal(full.occ_labels_XYZ.numpy(), label.semantics_XYZ)


def test_frame_cache_is_bounded_and_changes_nothing(micro_splits, tokenizer):
    split = micro_splits["train"]
    uncached = DrivingDataset(split, DatasetConfig.tiny(frame_cache_mib=0), tokenizer)
    # 2 MiB hold 5 frames of 6 x 112 x 112 x 3 views (226 kB) + (100 x 100 x 8) labels and masks (160 kB).
    cached = DrivingDataset(split, DatasetConfig.tiny(frame_cache_mib=2), tokenizer)
    for _ in range(2):
        for i in range(len(cached)):
            a, b = cached[i], uncached[i]
            assert torch.equal(a.occ_labels_XYZ, b.occ_labels_XYZ) and torch.equal(a.occ_mask_XYZ, b.occ_mask_XYZ)
            assert torch.equal(a.images_VCHW, b.images_VCHW)
    assert len(uncached._frames.entries) == 0
    assert len(cached._frames.entries) == min(len(cached.index.entries), 5)
    assert cached._frames.nbytes <= 2 << 20
    sample = cached[0]
    sample.occ_mask_XYZ[:] = False  # a caller changing its sample must not reach the cache
    sample.images_VCHW[:] = 0
    again = cached[0]
    assert torch.equal(again.occ_mask_XYZ, uncached[0].occ_mask_XYZ)
    assert torch.equal(again.images_VCHW, uncached[0].images_VCHW)


def test_items_are_deterministic_and_the_val_split_shares_the_train_tokenizer(micro_splits, tokenizer):
    a = DrivingDataset(micro_splits["train"], DatasetConfig.tiny(tasks=ALL_TASKS), tokenizer)
    b = DrivingDataset(micro_splits["train"], DatasetConfig.tiny(tasks=ALL_TASKS), tokenizer)
    b.set_epoch(3)
    for i in (0, len(a) - 1):
        x, y = a[i], b[i]
        assert torch.equal(x.images_VCHW, y.images_VCHW) and x.input_ids == y.input_ids
    val_tok = load_tokenizer(micro_splits["val"] / "tokenizer")
    assert val_tok.get_vocab() == tokenizer.get_vocab()


def test_task_repeats_list_each_item_of_a_task_that_many_times(micro_splits, tokenizer):
    plain = DrivingDataset(micro_splits["train"], DatasetConfig.tiny(tasks=ALL_TASKS), tokenizer)
    mixed = DrivingDataset(micro_splits["train"], DatasetConfig.tiny(tasks=ALL_TASKS, task_repeats=((TextTask.COT, 3),)),
                           tokenizer)
    frames = sum(e.has_meta_action for e in plain.index.entries)  # the frames with a CoT item
    assert len(mixed) == len(plain) + 2 * frames
    assert sum(item.task is TextTask.COT for item in mixed.items) == 3 * frames
    assert [i.task for i in mixed.items if i.task is not TextTask.COT] == [i.task for i in plain.items if i.task is not TextTask.COT]
    assert mixed[0].input_ids == mixed[1].input_ids == mixed[2].input_ids == plain[0].input_ids
    with pytest.raises(ValueError, match="task_repeats entries must be"):
        DatasetConfig.tiny(tasks=(TextTask.COT,), task_repeats=((TextTask.QA, 2),))
    with pytest.raises(ValueError, match=r"DatasetConfig\.task_repeats\[cot\] must be a positive int, got 0"):
        DatasetConfig.tiny(task_repeats=((TextTask.COT, 0),))
    with pytest.raises(ValueError, match="names a task twice"):
        DatasetConfig.tiny(task_repeats=((TextTask.COT, 2), (TextTask.COT, 3)))


def test_missing_image_at_load_time_names_the_file(micro_splits, tokenizer, tmp_path):
    import shutil

    ds = DrivingDataset(micro_splits["train"], DatasetConfig.tiny(), tokenizer)
    moved = tmp_path / "nuscenes"
    shutil.copytree(ds.nuscenes_dataroot, moved)
    path = moved / ds.record(0).cameras[2].path
    path.unlink()
    broken = DrivingDataset(micro_splits["train"], DatasetConfig.tiny(), tokenizer, nuscenes_dataroot=moved)
    with pytest.raises(DataFormatError, match=f"camera image {path} is missing"):
        broken[0]


def test_history_padding_and_label_flags_reach_the_batch(micro_splits, tokenizer):
    every = DrivingDataset(micro_splits["train"], DatasetConfig.tiny(cot_on_every_frame=True), tokenizer)
    labelled = DrivingDataset(micro_splits["train"], DatasetConfig.tiny(), tokenizer)
    entries = every.index.entries
    assert len(every) == len(entries) and len(labelled) == sum(e.has_meta_action for e in entries)
    assert all(entries[item.frame].has_meta_action for item in labelled.items)
    batch = every.collate_fn([every[i] for i in range(len(every))])
    records = [every.record(i) for i in range(len(every))]
    assert batch.observation.history_valid_BT.dtype == torch.bool and batch.observation.history_valid_BT.shape == (len(every), HISTORY_STEPS)
    assert batch.observation.history_valid_BT.tolist() == [list(r.history_valid) for r in records]
    assert batch.targets.meta_action_valid_B.tolist() == [r.meta_action is not None for r in records]
    # A scene's first frame: the whole history is padding, zeros in the batch.
    first = next(i for i, r in enumerate(records) if r.frame_index == 0)
    assert not batch.observation.history_valid_BT[first].any() and batch.observation.ego_history_BT2[first].eq(0).all()
    # An unlabelled frame's CoT item has an empty target (evaluation runs its prompt only).
    last = next(i for i, r in enumerate(records) if r.meta_action is None)
    assert batch.target_texts[last] == "" and not batch.targets.meta_action_valid_B[last]


def test_dataset_config_is_validated():
    with pytest.raises(ValueError, match="axis 1 size 30 must divide"):
        DatasetConfig.tiny(occ_grid_xyz=(100, 30, 8))
    with pytest.raises(ValueError, match=r"DatasetConfig\.occ_mask must be a OccMaskMode \('camera', 'lidar', 'none'\), got 'camera'"):
        DatasetConfig.tiny(occ_mask="camera")
    with pytest.raises(ValueError, match="tasks must be a non-empty tuple"):
        DatasetConfig.tiny(tasks=())
    with pytest.raises(ValueError, match="image_size"):
        DatasetConfig(image_size=0)


def test_a_worker_process_loads_the_same_batch_as_the_main_process(micro_splits, tokenizer):
    from torch.utils.data import DataLoader

    ds = DrivingDataset(micro_splits["train"], DatasetConfig.tiny(tasks=ALL_TASKS), tokenizer)
    rows = list(range(min(4, len(ds))))
    loader = DataLoader(ds, batch_size=len(rows), sampler=rows, num_workers=1, collate_fn=ds.collate_fn)
    from_worker = next(iter(loader))
    local = ds.collate_fn([ds[i] for i in rows])
    for part, name in (("observation", "images_BVCHW"), ("targets", "occ_labels_BXYZ"), ("targets", "occ_mask_BXYZ"),
                       ("targets", "ego_future_BT2"), ("targets", "input_ids_BL"), ("targets", "labels_BL"),
                       ("observation", "prompt_ids_BP"), ("targets", "meta_direction_B")):
        worker_part, local_part = getattr(from_worker, part), getattr(local, part)
        assert torch.equal(getattr(worker_part, name), getattr(local_part, name)), name
    assert from_worker.target_texts == local.target_texts


def test_sample_images_are_contiguous_and_normalised_like_siglip(micro_splits, tokenizer):
    from PIL import Image

    ds = DrivingDataset(micro_splits["train"], DatasetConfig.tiny(), tokenizer)
    sample = ds[0]
    assert sample.images_VCHW.is_contiguous()
    camera = ds.record(0).cameras[3]
    raw = np.asarray(Image.open(ds.nuscenes_dataroot / camera.path).convert("RGB"), dtype=np.float32)
    assert raw.shape == (112, 112, 3)  # the micro world renders at the tiny size: no resize
    expected = torch.from_numpy((raw / 255.0 - 0.5) / 0.5).permute(2, 0, 1)
    torch.testing.assert_close(sample.images_VCHW[3], expected, rtol=0, atol=1e-6)


def test_views_larger_than_the_backbone_size_are_resized(micro_splits, tokenizer):
    from PIL import Image

    ds = DrivingDataset(micro_splits["train"], DatasetConfig.tiny(image_size=56, image_tokens_per_view=16), tokenizer)
    sample = ds[0]
    assert sample.images_VCHW.shape == (NUM_VIEWS, 3, 56, 56)
    with Image.open(ds.nuscenes_dataroot / ds.record(0).cameras[0].path) as image:
        small = np.asarray(image.convert("RGB").resize((56, 56), Image.BILINEAR), dtype=np.float32)
    # JPEG draft decoding at half scale differs from a full decode + resize by a few levels at most.
    ours = (sample.images_VCHW[0].permute(1, 2, 0).numpy() * 0.5 + 0.5) * 255.0
    assert np.abs(ours - small).mean() < 6.0
