"""Export a trained OccVLA's PaliGemma2 as a Hugging Face directory that `backbone_dir` loads.

  python -m occvla.eval.export_backbone RUN_OR_CHECKPOINT --out DIR [--dtype bfloat16]

The directory is what `PaliGemmaForConditionalGeneration.save_pretrained` writes (config.json +
model.safetensors, Hugging Face parameter names) plus the run's tokenizer, i.e. the layout of a stock
`google/paligemma2-*` download: `--set backbone_dir=DIR` in stage 1 and `occvla prepare
--tokenizer-from DIR` read it through the same code as the real one. Only the backbone leaves: the
adapters, occupancy stream and heads of the run are OccVLA's own modules, which a PaliGemma2 directory
has no place for, so the run must be a plain PaliGemma2 (adapters kind none) for the export to be
the whole of what it learnt.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

from occvla.atomic_write import dir_swapped_in
from occvla.eval.trained_model import load_trained_model
from occvla.models.config import AdapterKind

DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16}


def export_backbone(checkpoint: Path, out: Path, dtype: torch.dtype = torch.float32) -> Path:
    """Write the backbone of `checkpoint` (a run directory or a step directory) and its tokenizer to
    `out` (which must not exist). bfloat16 halves the size; float32 is bit-exact."""
    out = Path(out)
    if out.exists():
        raise ValueError(f"{out} already exists; export into a new directory")
    trained = load_trained_model(Path(checkpoint))
    kind = trained.config.adapters.kind
    if kind is not AdapterKind.NONE:
        raise ValueError(f"{trained.checkpoint}: adapters kind {kind.value!r} live outside PaliGemma2; "
                         f"export a run trained with adapters kind 'none'")
    backbone = trained.model.backbone.to(dtype)
    with dir_swapped_in(out, tmp=out.with_name(out.name + ".partial"), create=False) as tmp:
        backbone.save_pretrained(tmp, safe_serialization=True)
        trained.tokenizer.save_pretrained(tmp)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m occvla.eval.export_backbone", description=__doc__.split("\n")[0])
    parser.add_argument("checkpoint", type=Path, help="an occvla train run directory or checkpoint")
    parser.add_argument("--out", type=Path, required=True, help="the Hugging Face directory to create")
    parser.add_argument("--dtype", choices=sorted(DTYPES), default="float32")
    args = parser.parse_args(argv)
    try:
        path = export_backbone(args.checkpoint, args.out, DTYPES[args.dtype])
    except (ValueError, FileNotFoundError) as exc:
        print(f"export_backbone: error: {exc}", file=sys.stderr)
        return 1
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
