"""`occvla drive --world-seed S --routes N [--scenario NAME] --policy expert|cv|admlp|CHECKPOINT --out DIR
[--resume] [--rerun FILE.rrd]`:
drive a policy closed-loop on N routes of a causal world seed (occvla.drive.closed_loop) and score it
the Bench2Drive way (occvla.drive.driving_score); per-route JSON and the summary table in DIR, and with
--rerun a Rerun recording of every route driven, one time line per route (occvla.drive.drive_rerun)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from occvla.data.errors import DataFormatError
from occvla.drive.drive_results import DriveResultsError
from occvla.drive.drive_run import DriveRun, run_drive
from occvla.drive.routes import SCENARIOS, draw_routes
from occvla.models.checkpoint import CheckpointError

DEFAULT_WORLD_SEED = 101  # not 0: the demo's models train on world seed 0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--world-seed", type=int, default=DEFAULT_WORLD_SEED,
                        help="the causal world (version 2) the routes are drawn from; held out from training")
    parser.add_argument("--routes", type=int, default=10, help="routes (one per scene, scenes 0, 1, ...)")
    parser.add_argument("--first-scene", type=int, default=0)
    parser.add_argument("--scenario", choices=SCENARIOS, default=None,
                        help="only routes of this scenario: scenes are drawn in order until --routes of it are found")
    parser.add_argument("--route-frames", type=int, default=30, help="0.5 s steps of the logged drive a route covers")
    parser.add_argument("--policy", required=True, help="expert | cv | admlp | an OccVLA checkpoint folder")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--resume", action="store_true", help="skip the routes already finished in --out")
    parser.add_argument("--video", action="store_true", help="a GIF per route in OUT/videos")
    parser.add_argument("--rerun", type=Path, metavar="FILE.rrd",
                        help="a Rerun recording of the routes as they are driven, one time line per route "
                             "(needs the rerun extra; not with --resume)")
    parser.add_argument("--image-size", type=int, default=112, help="camera images rendered for a model (px)")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--admlp-train-seed", type=int, default=0, help="the world seed the AD-MLP is fitted on")


def run(args: argparse.Namespace) -> int:
    if args.policy == "admlp" and args.admlp_train_seed == args.world_seed:
        print("occvla drive: error: --admlp-train-seed must differ from --world-seed (held-out routes)", file=sys.stderr)
        return 2
    try:
        if args.rerun is not None:  # refused before any route is driven
            from occvla.viz.rerun_recording import check_rrd_path, import_rerun

            if args.resume:
                raise ValueError("--rerun records routes as they are driven: the routes --resume skips keep no "
                                 "steps to record, drive into a new --out instead")
            check_rrd_path(args.rerun)
            import_rerun()
        routes = draw_routes(args.world_seed, args.routes, args.route_frames, args.first_scene, args.scenario)
        which = "" if args.scenario is None else f" {args.scenario}"
        header = (f"World seed {args.world_seed} (world version 2), {len(routes)}{which} routes of {args.route_frames} "
                  f"logged steps from scene {args.first_scene}; policy {args.policy}.")
        summary = run_drive(DriveRun(routes, args.policy, args.out, args.resume, args.video,
                                     (args.image_size, args.image_size), args.device, args.admlp_train_seed, args.rerun),
                            header)
    except (ValueError, DriveResultsError, CheckpointError, DataFormatError, FileNotFoundError) as err:
        print(f"occvla drive: error: {err}", file=sys.stderr)
        return 2
    print(json.dumps({"policy": summary.policy, "routes": summary.routes, "driving_score": summary.driving_score,
                      "success_rate_pct": summary.success_rate_pct}))
    if args.rerun is not None:
        print(f"wrote {args.rerun}", file=sys.stderr)
    return 0
