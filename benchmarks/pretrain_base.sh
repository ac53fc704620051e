#!/usr/bin/env bash
# Pretrain the synthetic world's "PaliGemma" and "OccWorld" (issue 13) and build base/tiny-synthetic/.
#
#   benchmarks/pretrain_base.sh [RUN_ROOT]        # default runs/pretrain; re-run it to continue
#
# Every phase is resumable: synth and prepare are skipped once their output is complete, both trainings
# run with --resume (a fresh run directory starts from step 0, a run directory with checkpoints continues
# from its newest one, bit-exactly), and the export + model card are rebuilt from the finished runs.
# The two trainings run side by side, one thread each (OMP_NUM_THREADS=1), so that each takes one core;
# SEQUENTIAL=1 runs them one after the other on a single core.
#
# The VLM trains in two phases: phase 1 (tiny_vlm.yaml, ROOT/vlm) on the stage-1 mixture; its export
# (ROOT/vlm_phase1) starts phase 2 (tiny_vlm_actions.yaml, ROOT/vlm_actions): the same mixture with the
# chain of thought's action words weighted in the text loss. The base is phase 2's VLM.
#
# The world: 160 scenes x 40 frames (6,400 frames; 128 train / 32 val scenes) at the tiny preset's
# 112 px, seed 2026. Choices and their measurements: configs/pretrain/README.md (quoted in the card).
#
# FROM_BASE=DIR fine-tunes an earlier base on this world instead of starting from random weights: DIR is
# copied to ROOT/vlm_phase1 (phase 1 is not re-run: its tokenizer prepares both splits and phase 2 starts
# from it), and the VQ-VAE starts from DIR/vqvae for VQVAE_STEPS steps (default 300). Issue 24 re-trained
# the base on world version 2 this way: WORLD_VERSION=2 STREAM=1 FROM_BASE=base/tiny-synthetic.
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=${1:-runs/pretrain}
OCCVLA=${OCCVLA:-.venv/bin/occvla}
PY=${PY:-.venv/bin/python}
SCENES=${SCENES:-160}
FRAMES_PER_SCENE=${FRAMES_PER_SCENE:-40}
SEED=${SEED:-2026}
WORLD_VERSION=${WORLD_VERSION:-1}  # 2: the causal world (issue 24)
STREAM=${STREAM:-0}  # 1: also pretrain the occupancy stream (configs/pretrain/tiny_stream.yaml), after both
BASE_OUT=${BASE_OUT:-base/tiny-synthetic}
FROM_BASE=${FROM_BASE:-}  # an earlier base folder to fine-tune (see above); empty: from random weights
VQVAE_STEPS=${VQVAE_STEPS:-300}  # the VQ-VAE fine-tune's budget, with FROM_BASE only
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
# the settings that differ from the defaults, as the card's command line states them
COMMAND_ENV=""
[ "$WORLD_VERSION" != 1 ] && COMMAND_ENV+="WORLD_VERSION=$WORLD_VERSION "
[ "$STREAM" != 0 ] && COMMAND_ENV+="STREAM=$STREAM "
[ -n "$FROM_BASE" ] && COMMAND_ENV+="FROM_BASE=$FROM_BASE "
[ "$BASE_OUT" != base/tiny-synthetic ] && COMMAND_ENV+="BASE_OUT=$BASE_OUT "

mkdir -p "$ROOT"
tokenizer_args=()
if [ -n "$FROM_BASE" ]; then
    if [ ! -f "$ROOT/vlm_phase1/config.json" ]; then
        rm -rf "$ROOT/vlm_phase1.tmp" && cp -r "$FROM_BASE" "$ROOT/vlm_phase1.tmp" && mv "$ROOT/vlm_phase1.tmp" "$ROOT/vlm_phase1"
    fi
    tokenizer_args=(--tokenizer-from "$ROOT/vlm_phase1")
fi
if [ ! -f "$ROOT/world/synth_meta.json" ]; then
    "$OCCVLA" synth --out "$ROOT/world" --scenes "$SCENES" --frames-per-scene "$FRAMES_PER_SCENE" \
        --seed "$SEED" --workers "${SYNTH_WORKERS:-2}" --world-version "$WORLD_VERSION" --no-progress --overwrite
fi
if [ ! -f "$ROOT/prepared/train/summary.json" ]; then
    "$OCCVLA" prepare --synthetic "$ROOT/world" --split train --out "$ROOT/prepared/train" --workers 2 --overwrite \
        "${tokenizer_args[@]}"
fi
if [ ! -f "$ROOT/prepared/val/summary.json" ]; then
    "$OCCVLA" prepare --synthetic "$ROOT/world" --split val --out "$ROOT/prepared/val" \
        --tokenizer-from "$ROOT/prepared/train/tokenizer" --workers 2 --overwrite
fi

vqvae_args=()
[ -n "$FROM_BASE" ] && vqvae_args=(--set "init_from=$ROOT/vlm_phase1/vqvae" --set "max_steps=$VQVAE_STEPS")
train_vqvae() {
    "$OCCVLA" train --config configs/pretrain/tiny_vqvae.yaml --data "$ROOT/prepared" --out "$ROOT/vqvae" \
        "${vqvae_args[@]}" --resume --no-progress >> "$ROOT/vqvae.log" 2>&1
}
train_vlm() {
    [ -n "$FROM_BASE" ] && return 0  # phase 1 is the earlier base's, copied to ROOT/vlm_phase1
    "$OCCVLA" train --config configs/pretrain/tiny_vlm.yaml --data "$ROOT/prepared" --out "$ROOT/vlm" \
        --resume --no-progress >> "$ROOT/vlm.log" 2>&1
}
train_vlm_actions() {
    if [ ! -f "$ROOT/vlm_phase1/config.json" ]; then
        "$PY" -m occvla.eval.export_backbone "$ROOT/vlm" --out "$ROOT/vlm_phase1"
    fi
    "$OCCVLA" train --config configs/pretrain/tiny_vlm_actions.yaml --data "$ROOT/prepared" --out "$ROOT/vlm_actions" \
        --set "backbone_dir=$ROOT/vlm_phase1" --resume --no-progress >> "$ROOT/vlm_actions.log" 2>&1
}
if [ "${SEQUENTIAL:-0}" = 1 ]; then
    train_vqvae
    train_vlm
    train_vlm_actions
else
    train_vqvae & vq_pid=$!
    { train_vlm && train_vlm_actions; } & vlm_pid=$!
    wait "$vq_pid"
    wait "$vlm_pid"
fi

# The occupancy stream: stage 2 from the final VLM's export, decoding through the VQ-VAE (both finished).
if [ "$STREAM" = 1 ]; then
    final="$ROOT/vlm_actions"; [ -d "$final/checkpoints" ] || final="$ROOT/vlm"
    if [ ! -f "$ROOT/vlm_final/config.json" ]; then
        "$PY" -m occvla.eval.export_backbone "$final" --out "$ROOT/vlm_final"
    fi
    "$OCCVLA" train --config configs/pretrain/tiny_stream.yaml --data "$ROOT/prepared" --out "$ROOT/stream" \
        --set "backbone_dir=$ROOT/vlm_final" --set "vqvae_from=$ROOT/vqvae" --resume --no-progress >> "$ROOT/stream.log" 2>&1
fi

"$PY" -m occvla.experiments.base_card --root "$ROOT" --out "$BASE_OUT" \
    --command "${COMMAND_ENV}benchmarks/pretrain_base.sh $ROOT" --seed "$SEED" --notes configs/pretrain/README.md
