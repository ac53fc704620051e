"""The review web app (Flask, server-rendered): a list of the annotated frames with a filter, and a frame
page with its six views, its BEV, the meta actions, the description, the chain and its flags, where a
person accepts, edits or rejects the chain.

Safety rules, each tested (tests/review/):
- a frame token from a URL is a checked name (occvla.data.safe_names) and one of the annotated frames,
  else 404; a camera image is served only under a name the frame's own record gives, from the path
  that record holds (itself a checked relative path), so a URL cannot name a file;
- a save names the decision revision the page was loaded from; `save_decision` refuses it (HTTP 409,
  shown on the page, nothing written) when another tab or reviewer saved since;
- a form carries a per-server random token, so another web page open in the same browser cannot post
  decisions to this local server; with the default 127.0.0.1 binding only local Host headers are
  served (a DNS-rebinding page cannot read it either).
"""

from __future__ import annotations

import datetime
import functools
import mimetypes
import secrets
from dataclasses import dataclass

from flask import Flask, abort, redirect, render_template, request, send_file, url_for
from jinja2 import DictLoader

from occvla.data.annotated_cot import StaleDecisionError, save_decision
from occvla.data.cot import CoTParseError, parse_cot
from occvla.data.errors import DataFormatError
from occvla.data.safe_names import check_relative_path
from occvla.review.bev_png import render_bev_png
from occvla.review.session import FILTERS, ReviewSession
from occvla.review.templates import TEMPLATES

LIST_PAGE_SIZE = 200
BEV_CACHE_FRAMES = 256  # ~50 KB each: back and forth over a few hundred frames draws each once
LOOPBACK_HOSTS = ("127.0.0.1", "localhost", "::1", "[::1]")


@dataclass(frozen=True)
class FrameRow:
    position: int
    token: str
    scene: str
    frame_index: int
    flags: tuple[str, ...]
    decision: str


def _normalise_chain(text: str) -> str:
    """A textarea posts CRLF line ends and often a trailing newline; chains are LF-separated lines."""
    return "\n".join(line.rstrip() for line in text.replace("\r\n", "\n").replace("\r", "\n").strip().split("\n"))


def _chain_problem(chain: str, ground_truth: str) -> str | None:
    """Why an edited chain cannot be trained on, or None: it must parse as the model's CoT layout and
    end in the frame's ground-truth meta action (training pairs it with that label)."""
    try:
        parsed = parse_cot(chain)
    except CoTParseError as err:
        return f"the edited chain does not parse: {err}"
    if parsed.action.to_text() != ground_truth:
        return (f"the edited chain ends in {parsed.action.to_text()!r}, but this frame's ground-truth meta "
                f"action is {ground_truth!r}")
    return None


def create_app(session: ReviewSession, trusted_hosts: tuple[str, ...] | None = LOOPBACK_HOSTS) -> Flask:
    """The app over `session`. `trusted_hosts`: the Host header names served (None: any, for a server
    bound to a non-loopback address on purpose)."""
    app = Flask(__name__)
    app.jinja_loader = DictLoader(TEMPLATES)
    app.config["TRUSTED_HOSTS"] = list(trusted_hosts) if trusted_hosts is not None else None
    app.config["MAX_CONTENT_LENGTH"] = 1 << 20  # a chain is a few hundred bytes
    app.config["REVIEW_CSRF"] = csrf = secrets.token_urlsafe(24)
    app.extensions["occvla_review"] = session

    def frame_or_404(token: str):
        if not session.known(token):
            abort(404, description=f"no annotated frame {token!r}")
        return session.annotations[token]

    def filter_arg() -> str:
        value = request.values.get("filter", "all")
        if value not in FILTERS:
            abort(400, description=f"filter must be one of {', '.join(FILTERS)}, got {value!r}")
        return value

    @app.get("/")
    def home():
        return redirect(url_for("frame_list"))

    @app.get("/frames")
    def frame_list():
        filter_name = filter_arg()
        decided = session.decided_tokens()
        matching = session.matching(filter_name, decided)
        pages = max(1, -(-len(matching) // LIST_PAGE_SIZE))
        page = request.args.get("page", 1, type=int)
        if not 1 <= page <= pages:
            abort(404, description=f"page {page} of {pages}")
        start = (page - 1) * LIST_PAGE_SIZE
        rows = []
        for offset, token in enumerate(matching[start:start + LIST_PAGE_SIZE]):
            entry = session.annotations[token]
            decision = session.decision(token) if token in decided else None
            record = session.record(token)
            rows.append(FrameRow(start + offset + 1, token, record.scene_name, record.frame_index, entry.flags,
                                 f"{decision.decision} (rev {decision.revision})" if decision else "undecided"))
        return render_template("list.html", rows=rows, filter_name=filter_name, filters=FILTERS,
                               counts=session.counts(decided), page=page, pages=pages,
                               annotations_name=session.source.annotations.name,
                               decisions_folder=session.decisions_folder)

    def render_frame(token: str, filter_name: str, messages, status: int = 200, chain_text: str | None = None,
                     based_on_revision: int | None = None):
        annotation = session.annotations[token]
        record = session.record(token)
        decision = session.decision(token)
        matching = session.matching(filter_name)
        previous, following = session.neighbours(token, filter_name)
        if chain_text is None:
            chain_text = decision.chain if decision is not None and decision.decision == "edited" else annotation.chain
        if based_on_revision is None:
            based_on_revision = decision.revision if decision is not None else 0
        decided_at = (datetime.datetime.fromtimestamp(decision.decided_at).strftime("%Y-%m-%d %H:%M:%S")
                      if decision is not None else "")
        page = render_template(
            "frame.html", token=token, record=record, annotation=annotation, decision=decision,
            decided_at=decided_at, filter_name=filter_name, messages=messages,
            position=matching.index(token) + 1 if token in matching else None, total=len(matching),
            previous=previous, following=following, chain_text=chain_text, based_on_revision=based_on_revision,
            split_action=record.meta_action.to_text() if record.meta_action is not None else None,
            csrf=csrf)
        return page, status

    @app.get("/frames/<token>")
    def frame_page(token: str):
        frame_or_404(token)
        filter_name = filter_arg()
        messages = []
        saved = request.args.get("saved")
        if saved is not None and session.known(saved):
            decision = session.decision(saved)
            if decision is not None:
                messages.append(("ok", f"Saved frame {saved}: {decision.decision}, revision {decision.revision}."))
        return render_frame(token, filter_name, messages)

    @app.post("/frames/<token>/decision")
    def save(token: str):
        annotation = frame_or_404(token)
        filter_name = filter_arg()
        if not secrets.compare_digest(request.form.get("csrf", ""), csrf):
            abort(403, description="the form's token is not this server's; reload the page")
        decision = request.form.get("decision", "")
        if decision not in ("accepted", "edited", "rejected"):
            abort(400, description=f"decision must be accepted, edited or rejected, got {decision!r}")
        based_on = request.form.get("based_on_revision", "")
        if not (based_on.isascii() and based_on.isdecimal()):
            abort(400, description=f"based_on_revision must be a non-negative integer, got {based_on!r}")
        based_on_revision = int(based_on)
        posted_text = request.form.get("chain", "")
        chain = annotation.chain
        if decision == "edited":
            chain = _normalise_chain(posted_text)
            problem = _chain_problem(chain, annotation.meta_action)
            if problem is not None:
                return render_frame(token, filter_name, [("error", f"Not saved: {problem}.")], 422,
                                    chain_text=posted_text, based_on_revision=based_on_revision)
            if chain == annotation.chain:
                decision = "accepted"  # an "edit" that changes nothing is an acceptance
        try:
            saved = save_decision(session.decisions_folder, token, decision, chain, based_on_revision)
        except StaleDecisionError as err:
            message = (f"Not saved: another tab or reviewer saved this frame first (revision {err.current}; this "
                       f"page was loaded at revision {err.based_on}). Nothing was overwritten. Your text is kept "
                       "below: copy it if you need it, then reload the page to see the saved decision.")
            return render_frame(token, filter_name, [("error", message)], 409, chain_text=posted_text,
                                based_on_revision=based_on_revision)
        _, following = session.neighbours(token, filter_name)
        return redirect(url_for("frame_page", token=following or token, filter=filter_name, saved=saved.sample_token),
                        code=303)

    @app.get("/frames/<token>/camera/<camera>")
    def camera_image(token: str, camera: str):
        frame_or_404(token)
        record = session.record(token)
        matches = [c for c in record.cameras if c.name == camera]
        if not matches:
            abort(404, description=f"frame {token} has no camera {camera!r}")
        try:
            # Checked again here, not resolved: a dataroot whose samples/ is a symlink (common) stays usable.
            relative = check_relative_path(matches[0].path, f"frame {token} camera {camera}")
        except DataFormatError as err:
            abort(404, description=str(err))
        path = session.dataroot / relative
        if not path.is_file():
            abort(404, description=f"{path}: no such image")
        return send_file(path, mimetype=mimetypes.guess_type(path.name)[0] or "application/octet-stream",
                         max_age=3600)

    @functools.lru_cache(maxsize=BEV_CACHE_FRAMES)
    def bev_png(token: str) -> bytes:  # a frame's ground truth does not change while the server runs
        return render_bev_png(session.index, session.record(token))

    @app.get("/frames/<token>/bev.png")
    def bev_image(token: str):
        frame_or_404(token)
        png = bev_png(token)
        return png, 200, {"Content-Type": "image/png", "Cache-Control": "max-age=3600"}

    return app
