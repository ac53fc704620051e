"""The `occvla` command. Each subcommand lives in its own module exposing
`add_arguments(parser)` and `run(args) -> int`; modules are imported only when their command runs,
so `occvla --help` stays fast."""

from __future__ import annotations

import argparse
import importlib
import sys

# name -> (module path, one-line help). A plain table, not a registry: jump to the module.
_COMMANDS: dict[str, tuple[str, str]] = {
    "synth": ("occvla.sim.synth_cli", "write a procedural synthetic world in nuScenes / Occ3D / NuScenes-QA formats"),
    "prepare": ("occvla.data.prepare_cli", "turn a nuScenes + Occ3D + NuScenes-QA source into a prepared split"),
    "annotate": ("occvla.annotate.annotate_cli", "a vision LLM (GPT-4o / any OpenAI-compatible server) writes checked CoT chains for a prepared split"),
    "viz": ("occvla.viz.viz_cli", "render a prepared frame: 6 views tiled and a BEV of its occupancy"),
    "train": ("occvla.train.train_cli", "train the VQ-VAE or an OccVLA stage (one process or torchrun)"),
    "import-occworld": ("occvla.train.import_occworld_cli", "OccWorld's pretrained scene VQ-VAE checkpoint -> a VQ-VAE run for vqvae_from"),
    "eval": ("occvla.eval.eval_cli", "evaluate a checkpoint on a prepared split: JSON + Markdown report"),
    "predict": ("occvla.eval.predict_cli", "run the model on one frame: CoT text, meta action, waypoints"),
    "demo": ("occvla.demo_cli", "the whole pipeline on the embedded synthetic default, with a report"),
    "drive": ("occvla.drive.drive_cli", "drive a policy closed-loop on routes of the causal world; Bench2Drive scores"),
    "pdm-score": ("occvla.drive.pdm_score_cli", "NAVSIM-style PDMS / EPDMS of occvla eval's predictions on a world or nuScenes"),
    "review": ("occvla.review.review_cli", "a local web page to accept, edit or reject annotated chains of thought"),
    "ablation": ("occvla.experiments.ablation_cli", "the paper's ablation: with / without occupancy and ego history, over seeds"),
}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="occvla", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    argv = sys.argv[1:] if argv is None else argv
    for name, (module_path, help_text) in _COMMANDS.items():
        p = sub.add_parser(name, help=help_text)
        # Only the chosen command's module is imported (its arguments are needed to parse).
        if argv and argv[0] == name:
            importlib.import_module(module_path).add_arguments(p)
    args = parser.parse_args(argv)
    module = importlib.import_module(_COMMANDS[args.command][0])
    return int(module.run(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
