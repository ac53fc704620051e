"""The shared validators (occvla.config_validation) word every config's refusals alike: the head,
labelling, synthesis and occupancy-dataset configs use them rather than copies of their own."""

import math

import pytest

from occvla.config_validation import fraction, int_at_least, non_negative_number
from occvla.data.cot import CoTConfig
from occvla.data.dataset_options import OccMaskMode
from occvla.data.labeller import LabellerConfig
from occvla.data.lane_map import LaneMatchConfig
from occvla.models.occupancy_head_config import OccupancyHeadConfig
from occvla.models.planning_head_config import PlanningHeadConfig
from occvla.models.vqvae_config import VQVAEConfig
from occvla.sim.synth import SynthConfig
from occvla.train.occ_dataset import OccupancyDataset


def test_int_at_least_refuses_below_the_bound_floats_and_bools():
    int_at_least("A", "n", 2, 2)
    for bad in (1, 2.0, True, "3"):
        with pytest.raises(ValueError, match=rf"A\.n must be an int >= 2, got {bad!r}"):
            int_at_least("A", "n", bad, 2)


def test_fraction_is_half_open():
    for ok in (0, 0.0, 0.5, 1.0 - 1e-15):
        fraction("A", "f", ok)
    for bad in (1, 1.0, -0.1, math.nan, math.inf, True, "0.5"):
        with pytest.raises(ValueError, match=r"A\.f must be a number in \[0, 1\), got"):
            fraction("A", "f", bad)


def test_non_negative_number_takes_zero_and_refuses_the_rest():
    for ok in (0, 0.0, 2.5):
        non_negative_number("A", "w", ok)
    for bad in (-1e-9, math.nan, math.inf, False, None):
        with pytest.raises(ValueError, match=r"A\.w must be a non-negative number, got"):
            non_negative_number("A", "w", bad)


@pytest.mark.parametrize(
    ("build", "message"),
    [
        (lambda: VQVAEConfig(codebook_size=0), r"VQVAEConfig\.codebook_size must be a positive int, got 0"),
        (lambda: VQVAEConfig(grid_xyz=(100, 0, 8)), r"VQVAEConfig\.grid_xyz\[1\] must be a positive int, got 0"),
        (lambda: VQVAEConfig(channel_mults=(1, 2.0)), r"VQVAEConfig\.channel_mults\[1\] must be a positive int"),
        (lambda: VQVAEConfig(vq_weight=-1.0), r"VQVAEConfig\.vq_weight must be a non-negative number, got -1\.0"),
        (lambda: OccupancyHeadConfig(16, (5, -5), 5, 32),
         r"OccupancyHeadConfig\.query_grid\[1\] must be a positive int, got -5"),
        (lambda: OccupancyHeadConfig(16, (5, 5), 5, 32, num_classes=2, class_weights=(1.0, -1.0)),
         r"OccupancyHeadConfig\.class_weights\[1\] must be a non-negative number, got -1\.0"),
        (lambda: OccupancyHeadConfig(16, (5, 5), 5, 32, loss_mask="camera"),
         r"OccupancyHeadConfig\.loss_mask must be a OccLossMask \('camera', 'none'\), got 'camera'"),
        (lambda: PlanningHeadConfig(visual_dim=16, use_ego_history=1),
         r"PlanningHeadConfig\.use_ego_history must be true or false, got 1"),
        (lambda: PlanningHeadConfig(visual_dim=16, velocity_scale_mps=math.inf),
         r"PlanningHeadConfig\.velocity_scale_mps must be a positive number, got inf"),
        (lambda: CoTConfig(min_visibility=5), r"CoTConfig\.min_visibility must be an int in \[1, 4\], got 5"),
        (lambda: CoTConfig(max_objects=0), r"CoTConfig\.max_objects must be a positive int, got 0"),
        (lambda: CoTConfig(lookahead_m=math.nan), r"CoTConfig\.lookahead_m must be a positive number, got nan"),
        (lambda: LaneMatchConfig(turn_judged_before_end_steps=1.0),
         r"LaneMatchConfig\.turn_judged_before_end_steps must be a number in \[0, 1\), got 1\.0"),
        (lambda: LaneMatchConfig(max_hops=0), r"LaneMatchConfig\.max_hops must be a positive int, got 0"),
        (lambda: LaneMatchConfig(resolution_m=0), r"LaneMatchConfig\.resolution_m must be a positive number"),
        (lambda: LabellerConfig(dt_s=-0.5), r"LabellerConfig\.dt_s must be a positive number, got -0\.5"),
        (lambda: LabellerConfig(turn_heading_deg=180), r"LabellerConfig\.turn_heading_deg must be < 180"),
    ],
)
def test_model_and_labelling_configs_use_the_shared_wording(build, message):
    with pytest.raises(ValueError, match=message):
        build()


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"scenes": 0}, r"SynthConfig\.scenes must be a positive int, got 0"),
        ({"frames_per_scene": 1}, r"SynthConfig\.frames_per_scene must be an int >= 2, got 1"),
        ({"image_size": 8}, r"SynthConfig\.image_size must be an int in \[16, 1600\], got 8"),
        ({"image_size": (1600, 2000)}, r"SynthConfig\.image_size\[1\] must be an int in \[16, 1600\], got 2000"),
        ({"image_size": (1600, 900, 3)}, r"SynthConfig\.image_size must be an int or a \(width, height\) pair"),
        ({"image_size": True}, r"SynthConfig\.image_size must be an int in \[16, 1600\], got True"),
        ({"seed": -1}, r"SynthConfig\.seed must be a non-negative int, got -1"),
        ({"workers": 0}, r"SynthConfig\.workers must be a positive int, got 0"),
        ({"val_fraction": 1.0}, r"SynthConfig\.val_fraction must be a number in \[0, 1\), got 1\.0"),
    ],
)
def test_synth_config_uses_the_shared_wording(tmp_path, kwargs, message):
    with pytest.raises(ValueError, match=message):
        SynthConfig(out=tmp_path / "w", **kwargs)


def test_occupancy_dataset_takes_the_mask_mode_enum_not_its_value():
    for mode in OccMaskMode:
        assert OccupancyDataset([], (4, 4, 2), mode).mask_mode is mode
    assert OccupancyDataset([], (4, 4, 2)).mask_mode is OccMaskMode.CAMERA
    with pytest.raises(ValueError, match=r"OccupancyDataset\.mask_mode must be a OccMaskMode \('camera', 'lidar', "
                                         r"'none'\), got 'camera'"):
        OccupancyDataset([], (4, 4, 2), "camera")
