"""`occvla review ANNOTATIONS --split SPLIT_DIR [--host 127.0.0.1] [--port 8765]`: a local web page to
accept, edit or reject the chains `occvla annotate` wrote. Decisions go to `ANNOTATIONS.review/`, one
JSON file per frame, each written atomically as it is made (`prepare --cot-from` reads them)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from occvla.data.errors import DataFormatError

DEFAULT_PORT = 8765
MISSING_FLASK = "occvla review: error: the review page needs Flask, not installed: pip install 'occvla[review]'"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("annotations", type=Path, help="the annotations JSONL file occvla annotate wrote")
    parser.add_argument("--split", required=True, type=Path, help="the prepared split the frames come from")
    parser.add_argument("--host", default="127.0.0.1",
                        help="address to bind (default 127.0.0.1: this machine only; anything else exposes the "
                             "page, which has no login, to the network)")
    parser.add_argument("--port", type=int, default=DEFAULT_PORT, help="port (0: a free one; the URL is printed)")


def run(args: argparse.Namespace) -> int:
    try:
        import flask  # noqa: F401  (the optional extra; everything below needs it)
    except ImportError:
        print(MISSING_FLASK, file=sys.stderr)
        return 2
    from werkzeug.serving import make_server

    from occvla.review.app import LOOPBACK_HOSTS, create_app
    from occvla.review.session import ReviewSession, ReviewSource

    if not 0 <= args.port <= 65535:
        print(f"occvla review: error: --port {args.port} is not in 0..65535", file=sys.stderr)
        return 2
    try:
        session = ReviewSession(ReviewSource(args.annotations, args.split))
    except (DataFormatError, OSError) as exc:
        print(f"occvla review: error: {exc}", file=sys.stderr)
        return 2
    # Bound to loopback, only loopback Host headers are served; bound elsewhere on purpose, any.
    app = create_app(session, trusted_hosts=LOOPBACK_HOSTS if args.host in LOOPBACK_HOSTS else None)
    try:
        server = make_server(args.host, args.port, app, threaded=True)
    except OSError as exc:
        print(f"occvla review: error: cannot listen on {args.host}:{args.port}: {exc}", file=sys.stderr)
        return 2
    host = f"[{args.host}]" if ":" in args.host else args.host
    counts = session.counts()
    print(f"occvla review: {counts['all']} frames ({counts['flagged']} flagged, {counts['undecided']} undecided); "
          f"decisions go to {session.decisions_folder}", flush=True)
    print(f"http://{host}:{server.server_port}/", flush=True)
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.server_close()
    return 0
