"""`occvla eval` and `occvla predict` end to end on a micro synthetic world with a tiny random-initialised
OccVLA (real model, real data layer, real metrics): outputs are checked against numbers recomputed
independently from the written predictions, the predict JSON against its schema, and the occupancy
file against the data layer's Occ3D loader."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import jsonschema
import numpy as np
import pytest
import torch
from PIL import Image

from occvla.cli import main as occvla_main
from occvla.constants import CAMERA_NAMES, HISTORY_STEPS, OCC_GRID_SHAPE
from occvla.data.errors import DataFormatError
from occvla.data.occ3d import load_occ3d_label
from occvla.data.records import read_index, read_record
from occvla.eval.predict import prediction_schema, read_ego_state
from occvla.eval.report import REPORT_SECTIONS, SECTION_COT

# 2 scenes -> 1 train + 1 val scene; every one of its 12 key frames is evaluated, the first 6 (with all 6
# future key frames) are the planning and meta-action frames.
SCENES, FRAMES_PER_SCENE, IMAGE_PX = 2, 12, 112


@pytest.fixture(scope="module")
def setup(tmp_path_factory) -> dict[str, Path]:
    from occvla.data.prepare import PrepareSources, prepare_split
    from occvla.data.tokenizer import load_tokenizer
    from occvla.eval.trained_model import save_inference_checkpoint
    from occvla.models.occvla import OccVLA
    from occvla.models.presets import preset

    root = tmp_path_factory.mktemp("evalpred")
    assert occvla_main(["synth", "--out", str(root / "world"), "--scenes", str(SCENES), "--frames-per-scene",
                        str(FRAMES_PER_SCENE), "--image-size", str(IMAGE_PX), "--seed", "3", "--workers", "1",
                        "--no-progress"]) == 0
    sources = PrepareSources.synthetic(root / "world")
    prepare_split(sources, "train", root / "train")
    prepare_split(sources, "val", root / "val", tokenizer_from=root / "train" / "tokenizer")
    torch.manual_seed(0)
    model = OccVLA(preset("tiny").with_tokenizer(load_tokenizer(root / "train" / "tokenizer")))
    save_inference_checkpoint(model, root / "run", "tiny")
    return {"root": root, "val": root / "val", "run": root / "run"}


@pytest.fixture(scope="module")
def evaluated(setup) -> Path:
    out = setup["root"] / "eval"
    assert occvla_main(["eval", "--split", str(setup["val"]), "--checkpoint", str(setup["run"]), "--out", str(out),
                        "--max-questions", "3", "--pictures", "1", "--no-progress"]) == 0
    return out


def test_eval_scores_every_frame_and_its_l2_matches_the_written_predictions(setup, evaluated):
    metrics = json.loads((evaluated / "metrics.json").read_text())
    index = read_index(setup["val"])
    assert metrics["num_frames"] == len(index.entries) and metrics["num_questions"] == 3
    rows = [json.loads(line) for line in (evaluated / "predictions.jsonl").read_text().splitlines()]
    assert [r["sample_token"] for r in rows] == [e.sample_token for e in index.entries]
    assert all(r["gt_text"] == read_record(setup["val"], r["sample_token"]).cot.target for r in rows)
    # Recompute planning L2 in both conventions from the written waypoints and the records: ST-P3 / VAD
    # score only the frames with all 6 future waypoints, not the scene's last 6 frames; UniAD scores every
    # frame, its official formula masking the missing waypoints and dividing the per-step sums by all frames.
    per_frame = []
    records = [read_record(setup["val"], row["sample_token"]) for row in rows]
    for row, record in zip(rows, records, strict=True):
        if record.has_full_future:
            per_frame.append(np.linalg.norm(np.asarray(row["waypoints"]) - np.asarray(record.ego_future), axis=1))
    l2_FT = np.stack(per_frame)
    assert 0 < len(per_frame) < len(rows)
    mask_BT2 = np.repeat(np.stack([r.future_valid for r in records])[..., None], 2, axis=-1)
    diff_BT2 = np.asarray([row["waypoints"] for row in rows]) - np.stack([r.ego_future for r in records])
    uniad_T = np.sqrt((diff_BT2 ** 2 * mask_BT2).sum(axis=-1)).sum(axis=0) / len(rows)
    counts = metrics["frame_counts"]
    # QA and occupancy are on every key frame of the split, counted in the world's sample table.
    samples = json.loads((setup["root"] / "world" / "nuscenes" / "v1.0-synth" / "sample.json").read_text())
    val_names = json.loads((setup["root"] / "world" / "occ3d" / "annotations.json").read_text())["val_split"]
    scenes = json.loads((setup["root"] / "world" / "nuscenes" / "v1.0-synth" / "scene.json").read_text())
    val_scenes = {s["token"] for s in scenes if s["name"] in val_names}
    key_frames = sum(s["scene_token"] in val_scenes for s in samples)
    assert counts["occupancy"] == counts["driving"] == key_frames == len(rows)
    assert counts["planning"] == len(per_frame) == metrics["results"]["planning_l2"]["num_frames"]
    assert counts["planning"] == metrics["results"]["collision"]["num_frames"]
    assert counts["planning_uniad"] == len(rows) == metrics["results"]["planning_l2"]["num_frames_uniad"]
    assert counts["planning_uniad"] == metrics["results"]["collision"]["num_frames_uniad"]
    frame_sets = metrics["planning_frame_sets"]
    assert {name: (s["frame_set"], s["frames"]) for name, s in frame_sets.items()} == {
        "st_p3": ("full_future", len(per_frame)), "uniad": ("every_frame", len(rows)),
        "any_collision": ("full_future", len(per_frame))}
    report = (evaluated / "report.md").read_text()
    assert (f"planning L2 / collision, ST-P3 / VAD conventions {len(per_frame)} frames (all 6 future waypoints), "
            f"UniAD convention {len(rows)} frames") in report
    assert f"'UniAD: at waypoint T' {len(rows)} frames, every evaluated key frame" in report
    assert counts["meta_action"] == sum(r.meta_action is not None for r in records)
    assert counts["qa_questions"] == 3 and counts["qa_frames"] >= 1
    assert all((row["gt_meta_action"] is None) == (r.meta_action is None) for row, r in zip(rows, records, strict=True))
    assert f"Occ3D mIoU {key_frames} frames" in (evaluated / "report.md").read_text()
    scalars = metrics["scalars"]
    for name, waypoint in (("1s", 2), ("2s", 4), ("3s", 6)):
        assert math.isclose(scalars[f"l2_at_{name}_m"], uniad_T[waypoint - 1], rel_tol=1e-5, abs_tol=1e-6)
        assert math.isclose(scalars[f"l2_mean_upto_{name}_m"], l2_FT[:, :waypoint].mean(), rel_tol=1e-5, abs_tol=1e-6)
    assert 0.0 <= scalars["occ_miou_pct"] <= 100.0 and "model_grid_occ_miou_pct" in scalars
    assert "qa_acc_pct" in scalars and "meta_overall_acc_pct" in scalars
    # The official row is scored at the label resolution: every camera-visible label voxel counts.
    visible = sum(int(load_occ3d_label(Path(index.occ3d_root) / read_record(setup["val"], e.sample_token).occ_path,
                                       ("semantics", "mask_camera")).mask_camera_XYZ.sum()) for e in index.entries)
    assert metrics["results"]["occupancy"]["num_voxels"] == visible


def _assert_same_numbers(ours, theirs, where="results"):
    """Equal structure, equal integers and strings, floats equal up to summation order."""
    if isinstance(ours, dict):
        assert ours.keys() == theirs.keys(), where
        for key in ours:
            _assert_same_numbers(ours[key], theirs[key], f"{where}.{key}")
    elif isinstance(ours, list):
        assert len(ours) == len(theirs), where
        for i, (a, b) in enumerate(zip(ours, theirs, strict=True)):
            _assert_same_numbers(a, b, f"{where}[{i}]")
    elif isinstance(ours, float) or isinstance(theirs, float):
        assert math.isclose(ours, theirs, rel_tol=1e-6, abs_tol=1e-9), (where, ours, theirs)
    else:
        assert ours == theirs, (where, ours, theirs)


def _as_written(result) -> dict:
    return json.loads(json.dumps(dataclasses.asdict(result)))


def test_every_metric_family_recomputed_with_the_metric_functions_equals_metrics_json(setup, evaluated):
    """Planning L2 and meta-action accuracy from predictions.jsonl alone. predictions.jsonl holds neither
    the decoded occupancy nor the QA answers, so those are predicted again from the checkpoint, in the
    same batches, and scored with the metric functions: the occupancy from the prompt's prefill (what
    predict() decodes from its generation cache, without generating), the answers by predict()."""
    from occvla.core.meta_action import DirectionAction, VelocityAction
    from occvla.data.dataset import DrivingDataset, collate_driving
    from occvla.data.dataset_options import TextTask
    from occvla.eval.evaluate import EvalConfig
    from occvla.eval.trained_model import dataset_config_for, load_trained_model
    from occvla.metrics import (
        MetaActionAccuracyMetric,
        OccupancyMetric,
        PlanningL2Metric,
        QAAccuracyMetric,
        upsample_to_grid,
    )

    metrics = json.loads((evaluated / "metrics.json").read_text())
    written = metrics["results"]
    rows = [json.loads(line) for line in (evaluated / "predictions.jsonl").read_text().splitlines()]
    records = [read_record(setup["val"], row["sample_token"]) for row in rows]
    # Planning L2 (the metric masks the frames without all 6 future waypoints itself).
    l2 = PlanningL2Metric(sync=False)
    l2.update(torch.tensor([row["waypoints"] for row in rows], dtype=torch.float32),
              torch.tensor(np.stack([r.ego_future for r in records]), dtype=torch.float32),
              torch.tensor(np.stack([r.future_valid for r in records]), dtype=torch.bool))
    _assert_same_numbers(_as_written(l2.compute()), written["planning_l2"], "planning_l2")
    # Meta action: the written prediction against the written label, on the labelled frames.
    velocity = {v.text: int(v) for v in VelocityAction}
    direction = {d.text: int(d) for d in DirectionAction}
    labelled = [row for row in rows if row["gt_meta_action"] is not None]
    assert 0 < len(labelled) < len(rows)
    meta = MetaActionAccuracyMetric(sync=False)
    meta.update(*(torch.tensor([table[row[field][key]] for row in labelled])
                  for field in ("meta_action", "gt_meta_action")
                  for key, table in (("velocity", velocity), ("direction", direction))),
                torch.tensor([row["meta_action_parsed"] for row in labelled]))
    _assert_same_numbers(_as_written(meta.compute()), written["meta_action"], "meta_action")

    trained = load_trained_model(setup["run"], split_dir=setup["val"])
    model, batch_size = trained.model, EvalConfig().batch_size
    driving = DrivingDataset(setup["val"], dataclasses.replace(dataset_config_for(model.config, (TextTask.COT,)),
                                                               cot_on_every_frame=True), trained.tokenizer)
    assert [driving.record(driving.items[i].frame).sample_token for i in range(len(driving))] == [
        row["sample_token"] for row in rows]
    official, model_grid = OccupancyMetric(sync=False), OccupancyMetric(sync=False)
    with torch.inference_mode():
        for start in range(0, len(driving), batch_size):
            chunk = range(start, min(start + batch_size, len(driving)))
            batch = collate_driving([driving[i] for i in chunk], driving.pad_token_id)
            occupancy_BXYZ = model.prefill(batch.observation, with_occupancy=True).occ_logits_BCXYZ.argmax(dim=1)
            model_grid.update(occupancy_BXYZ, batch.targets.occ_labels_BXYZ, batch.targets.occ_mask_BXYZ)
            labels = [load_occ3d_label(driving.occ3d_root / records[i].occ_path, ("semantics", "mask_camera"))
                      for i in chunk]
            official.update(upsample_to_grid(occupancy_BXYZ, OCC_GRID_SHAPE),
                            torch.from_numpy(np.stack([lab.semantics_XYZ for lab in labels]).astype(np.int64)),
                            torch.from_numpy(np.stack([lab.mask_camera_XYZ for lab in labels])))
        _assert_same_numbers(_as_written(official.compute()), written["occupancy"], "occupancy")
        _assert_same_numbers(_as_written(model_grid.compute()), written["occupancy_model_grid"], "occupancy_model_grid")
        assert written["occupancy"]["miou_pct"] > 0  # some class is right somewhere: a number, not a zero
        qa_set = DrivingDataset(setup["val"], dataset_config_for(model.config, (TextTask.QA,)), trained.tokenizer)
        questions = list(range(metrics["num_questions"]))
        qa = QAAccuracyMetric(sync=False)
        for start in range(0, len(questions), batch_size):
            chunk = questions[start:start + batch_size]
            batch = collate_driving([qa_set[i] for i in chunk], qa_set.pad_token_id)
            answers = model.predict(batch.observation, with_occupancy=False, max_new_tokens=EvalConfig().qa_max_new_tokens).texts
            qa.update_from_pairs([a.strip() for a in answers],
                                 [qa_set.record(qa_set.items[i].frame).qa[qa_set.items[i].qa] for i in chunk])
    _assert_same_numbers(_as_written(qa.compute()), written["qa"], "qa")


def test_eval_report_holds_every_table_and_its_pictures(evaluated):
    report = (evaluated / "report.md").read_text()
    for section in REPORT_SECTIONS:
        assert section in report, section
    for header in ("L2 1s (m)", "Col. 3s (%)", "exist h0 (%)", "speed (%)", "Ego trajectory", "mIoU (%)"):
        assert header in report, header
    table4 = report.split("Table 4")[1].split("###")[0]
    assert "| OccVLA (tiny, step 0) | ✗ |" in table4  # never trained with occupancy supervision
    pictures = [line.split("](")[1].rstrip(")") for line in report.splitlines() if line.startswith("![")]
    assert len(pictures) == 3  # one frame: views, BEV, 3D voxels
    # The pictured frame's chain of thought, generated and true, quoted line by line.
    example = json.loads((evaluated / "metrics.json").read_text())["examples"][0]
    cot = report.split(SECTION_COT)[1]
    assert f"Frame `{example['sample_token']}`" in cot
    assert all(f"> {line}" in cot for line in example["gt_text"].splitlines())
    for picture in pictures:
        with Image.open(evaluated / picture) as image:
            assert image.format == "PNG" and min(image.size) > 200


def test_eval_without_occupancy_scores_driving_and_leaves_the_occupancy_tables_empty(setup, tmp_path):
    out = tmp_path / "noocc"
    assert occvla_main(["eval", "--split", str(setup["val"]), "--checkpoint", str(setup["run"]), "--out", str(out),
                        "--no-occupancy", "--max-frames", "1", "--max-questions", "1", "--pictures", "1",
                        "--no-progress"]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["num_frames"] == 1 and metrics["results"]["occupancy"] is None
    assert "l2_at_3s_m" in metrics["scalars"] and not any(k.startswith("occ_") for k in metrics["scalars"])
    report = (out / "report.md").read_text()
    assert "Occupancy was not decoded" in report
    assert len(metrics["pictures"]) == 1 and set(metrics["pictures"][0]) == {"views", "bev"}


def test_eval_refuses_an_existing_output_and_a_missing_checkpoint(setup, evaluated, tmp_path, capsys):
    args = ["eval", "--split", str(setup["val"]), "--no-progress"]
    assert occvla_main(args + ["--checkpoint", str(setup["run"]), "--out", str(evaluated)]) == 2
    assert "already exists" in capsys.readouterr().err
    assert occvla_main(args + ["--checkpoint", str(tmp_path / "nothing"), "--out", str(tmp_path / "o")]) == 2
    assert "no complete checkpoint" in capsys.readouterr().err and not (tmp_path / "o").exists()


def test_predict_on_a_split_frame_matches_the_schema_eval_and_writes_a_readable_occ3d_file(
        setup, evaluated, tmp_path, capsys):
    out = tmp_path / "pred"
    capsys.readouterr()
    assert occvla_main(["predict", "--checkpoint", str(setup["run"]), "--split", str(setup["val"]), "--frame", "1",
                        "--occupancy", "--out", str(out)]) == 0
    result = json.loads(capsys.readouterr().out)
    jsonschema.validate(result, prediction_schema())
    assert json.loads((out / "prediction.json").read_text()) == result
    row = [json.loads(line) for line in (evaluated / "predictions.jsonl").read_text().splitlines()][1]
    assert result["source"]["sample_token"] == row["sample_token"]
    assert result["text"] == row["text"]
    np.testing.assert_allclose(result["waypoints"], row["waypoints"], atol=1e-5)
    label = load_occ3d_label(Path(result["occupancy"]["labels_npz"]))
    assert label.semantics_XYZ.shape == OCC_GRID_SHAPE and label.mask_camera_XYZ.all()
    assert int((label.semantics_XYZ != 17).sum()) == result["occupancy"]["occupied_voxels"]
    for picture in result["occupancy"]["pictures"].values():
        assert Image.open(picture).format == "PNG"


def test_predict_from_six_images_and_an_ego_state_equals_the_prepared_frame(setup, tmp_path, capsys):
    index = read_index(setup["val"])
    frame = HISTORY_STEPS  # the first frame with a full history: the ego state gives all 4 points
    record = read_record(setup["val"], index.entries[frame].sample_token)
    assert all(record.history_valid)
    ego = {"ego_history": [list(p) for p in record.ego_history], "velocity": list(record.velocity),
           "acceleration": list(record.acceleration),
           "past_meta_action": {"velocity": record.past_meta_action.velocity.text,
                                "direction": record.past_meta_action.direction.text}}
    (tmp_path / "ego.json").write_text(json.dumps(ego))
    by_name = {c.name: Path(index.nuscenes_dataroot) / c.path for c in record.cameras}
    images = [str(by_name[name]) for name in CAMERA_NAMES]
    common = ["predict", "--checkpoint", str(setup["run"])]
    assert occvla_main(common + ["--images", *images, "--ego-state", str(tmp_path / "ego.json"),
                                 "--tokenizer", str(setup["val"] / "tokenizer")]) == 0
    from_images = json.loads(capsys.readouterr().out)
    jsonschema.validate(from_images, prediction_schema())
    assert from_images["source"]["kind"] == "images" and from_images["occupancy"] is None
    assert occvla_main(common + ["--split", str(setup["val"]), "--frame", str(frame)]) == 0
    from_split = json.loads(capsys.readouterr().out)
    assert from_images["prompt"] == from_split["prompt"] == record.cot.prompt
    assert from_images["text"] == from_split["text"]
    np.testing.assert_allclose(from_images["waypoints"], from_split["waypoints"], atol=1e-5)


def test_prediction_schema_rejects_malformed_outputs():
    schema = prediction_schema()
    good = {
        "format": "occvla-prediction-v1", "source": {"kind": "split", "split": "s", "sample_token": "t"},
        "checkpoint": "c", "step": 0, "prompt": "p", "text": "", "occupancy": None,
        "meta_action": {"velocity": "accelerate", "direction": "stop", "parsed": True},
        "waypoints": [[0.0, 0.0]] * 6, "waypoint_times_s": [0.5, 1.0, 1.5, 2.0, 2.5, 3.0],
        "timing": {"predict_s": 0.1, "with_occupancy": False},
    }
    jsonschema.validate(good, schema)
    for bad in ({"waypoints": [[0.0, 0.0]] * 5}, {"meta_action": {"velocity": "fast", "direction": "stop", "parsed": True}},
                {"source": {"kind": "images", "images": {"CAM_FRONT": "a"}, "ego_state": "e"}}, {"extra": 1}):
        with pytest.raises(jsonschema.ValidationError):
            jsonschema.validate({**good, **bad}, schema)


def test_ego_state_errors_name_the_file_and_the_field(tmp_path):
    path = tmp_path / "ego.json"
    path.write_text(json.dumps({"ego_history": [[0, 0]] * 3, "velocity": [1, 0], "acceleration": [0, 0]}))
    with pytest.raises(DataFormatError, match=r"ego\.json: ego_history must hold 4"):
        read_ego_state(path)
    path.write_text(json.dumps({"ego_history": [[-8, 0], [-6, 0], [-4, 0], [-2, 0]], "velocity": [4, 0]}))
    with pytest.raises(DataFormatError, match=r"missing field\(s\) \['acceleration'\]"):
        read_ego_state(path)
    path.write_text(json.dumps({"ego_history": [[-8, 0], [-6, 0], [-4, 0], [-2, 0]], "velocity": [4, 0],
                                "acceleration": [0, 0]}))
    state = read_ego_state(path)  # no past_meta_action: labelled from the history
    assert state.past_meta_action.velocity.text == "maintain speed"
    assert state.past_meta_action.direction.text == "go straight"


def test_comparison_report_reads_evaluations_back_and_shows_the_seed_spread(evaluated, tmp_path):
    from occvla.eval.compare import ComparedRun, comparison_report, load_results
    from occvla.metrics import to_scalars

    loaded = load_results(evaluated)
    scalars = json.loads((evaluated / "metrics.json").read_text())["scalars"]
    for result in (loaded.planning.l2, loaded.planning.collision, loaded.meta_action, loaded.qa, loaded.occupancy):
        assert to_scalars(result).items() <= scalars.items()
    report = comparison_report([
        ComparedRun("OccVLA", (("Occupancy", "✓"),), (evaluated, evaluated)),
        ComparedRun("OccVLA", (("Occupancy", "✗"),), (evaluated,)),
    ], "ablation")
    table4 = report.split("(Table 4)")[1].split("##")[0]
    rows = [line for line in table4.splitlines() if line.startswith("| OccVLA")]
    assert len(rows) == 2 and "± 0.00" in rows[0] and "±" not in rows[1]  # two identical seeds: sd 0
    assert "| ✓ |" in rows[0] and "| ✗ |" in rows[1]
    assert "## Occupancy" in report and "## NuScenes-QA" in report
    assert loaded.planning.l2.num_frames_uniad == loaded.planning.collision.num_frames_uniad == \
        json.loads((evaluated / "metrics.json").read_text())["frame_counts"]["planning_uniad"]
    # An evaluation written before UniAD's frame set: it loads, and its table says what its UniAD row scored.
    older = json.loads((evaluated / "metrics.json").read_text())
    for family in ("planning_l2", "collision"):
        for key in ("num_frames_uniad", "l2_per_waypoint_uniad_m", "rate_per_waypoint_uniad_pct"):
            older["results"][family].pop(key, None)
    (tmp_path / "older").mkdir()
    (tmp_path / "older" / "metrics.json").write_text(json.dumps(older))
    assert load_results(tmp_path / "older").planning.l2.num_frames_uniad is None
    older_report = comparison_report([ComparedRun("OccVLA", (), (tmp_path / "older",))], "older")
    assert "an evaluation written before UniAD's frame set was scored" in older_report
    with pytest.raises(DataFormatError, match="not a finished `occvla eval` folder"):
        load_results(tmp_path)
