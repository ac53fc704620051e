"""The review app's routes through Flask's test client (the browser tests drive the same app over real
HTTP): the list and its filter, the frame page's content, token validation, saves and the 409 refusal."""

from __future__ import annotations

import io
import json
import re
import subprocess
import sys
import urllib.request
from pathlib import Path

import pytest
from PIL import Image

from occvla.data.annotated_cot import decisions_dir, read_decision, read_decisions
from occvla.data.errors import DataFormatError
from occvla.data.records import read_index
from occvla.review.app import create_app
from occvla.review.session import ReviewSession, ReviewSource

pytestmark = pytest.mark.xdist_group("review")


@pytest.fixture
def client(review_data):
    app = create_app(ReviewSession(ReviewSource(review_data.annotations, review_data.split)))
    return app.test_client(), app.config["REVIEW_CSRF"], review_data


def _post(client, csrf, token, decision, based_on, chain="", filter_name="all"):
    return client.post(f"/frames/{token}/decision", data={"decision": decision, "based_on_revision": str(based_on),
                                                          "chain": chain, "csrf": csrf, "filter": filter_name})


def test_list_counts_and_filters(client):
    client, csrf, data = client
    page = client.get("/frames").get_data(as_text=True)
    assert "all (4)" in page and "flagged (2)" in page and "undecided (4)" in page and "decided (0)" in page
    assert all(t in page for t in data.tokens)
    flagged = client.get("/frames?filter=flagged").get_data(as_text=True)
    assert set(re.findall(r'data-token="(\w+)"', flagged)) == set(data.flagged())
    assert _post(client, csrf, data.tokens[0], "accepted", 0).status_code == 303
    decided = client.get("/frames?filter=decided").get_data(as_text=True)
    assert re.findall(r'data-token="(\w+)"', decided) == [data.tokens[0]]
    assert "accepted (rev 1)" in decided and "decided (1)" in decided and "undecided (3)" in decided
    undecided = client.get("/frames?filter=undecided").get_data(as_text=True)
    assert re.findall(r'data-token="(\w+)"', undecided) == list(data.tokens[1:])
    assert client.get("/frames?filter=nonsense").status_code == 400
    assert client.get("/").status_code == 302


def test_frame_page_shows_views_bev_actions_description_chain_and_flags(client):
    client, _, data = client
    token = data.tokens[3]
    record = data.records[token]
    response = client.get(f"/frames/{token}")
    page = response.get_data(as_text=True)
    assert response.status_code == 200
    assert record.meta_action.to_text() in page
    assert "Frame 3: cars around, a pedestrian." in page
    assert "the car 5 m ahead (in the annotations) is left out" in page  # a flag
    assert record.cot.target.split("\n")[0] in page  # the chain, HTML-escaped text equal here
    assert "undecided" in page and 'name="based_on_revision" value="0"' in page
    cameras = re.findall(rf'src="/frames/{token}/camera/(\w+)"', page)
    assert cameras == [c.name for c in record.cameras] and len(cameras) == 6
    dataroot = Path(read_index(data.split).nuscenes_dataroot)
    for camera in record.cameras:
        image = client.get(f"/frames/{token}/camera/{camera.name}")
        assert image.status_code == 200 and image.mimetype == "image/jpeg"
        assert image.get_data() == (dataroot / camera.path).read_bytes()
    bev = client.get(f"/frames/{token}/bev.png")
    assert bev.mimetype == "image/png"
    assert Image.open(io.BytesIO(bev.get_data())).size == (560, 500)
    for key in ("a", "r", "e", "j", "k", "?"):  # the shortcuts are listed on the page
        assert f"<kbd>{key}</kbd>" in page


@pytest.mark.parametrize("bad", ["..", "%2e%2e", "..%2F..%2Findex.json", "%2E%2E%2Fsummary", "frames%2F..",
                                 ".hidden", "0" * 129, "deadbeef", "a.json", "%00", "..%5C..%5Cindex"])
def test_tokens_from_urls_are_checked(client, bad):
    client, csrf, data = client
    camera = data.records[data.tokens[0]].cameras[0].name
    for url in (f"/frames/{bad}", f"/frames/{bad}/bev.png", f"/frames/{bad}/camera/{camera}"):
        assert client.get(url).status_code == 404, url
    assert _post(client, csrf, bad, "accepted", 0).status_code == 404
    # A camera name is looked up in the frame's record, never joined into a path.
    assert client.get(f"/frames/{data.tokens[0]}/camera/{bad}").status_code == 404
    assert not decisions_dir(data.annotations).exists()


def test_accept_edit_reject_are_written_as_made(client):
    client, csrf, data = client
    first, second, third = data.tokens[:3]
    folder = decisions_dir(data.annotations)
    response = _post(client, csrf, first, "accepted", 0, chain="ignored by accept")
    assert response.status_code == 303 and f"/frames/{second}" in response.location and f"saved={first}" in response.location
    assert read_decision(folder, first).chain == data.records[first].cot.target
    assert "Saved frame" in client.get(response.location).get_data(as_text=True)

    original = data.records[second].cot.target
    lines = original.split("\n")
    edited = "\r\n".join([lines[0] + " ", *lines[1:]]) + "\r\n"  # what a browser's textarea posts
    assert _post(client, csrf, second, "edited", 0, chain=edited.replace(lines[0], "Scene: car 9 m ahead (moving).")
                 ).status_code == 303
    saved = read_decision(folder, second)
    assert saved.decision == "edited" and saved.revision == 1
    assert saved.chain == "\n".join(["Scene: car 9 m ahead (moving).", *lines[1:]])
    page = client.get(f"/frames/{second}").get_data(as_text=True)
    assert "edited, revision 1" in page and "Scene: car 9 m ahead (moving)." in page
    assert 'name="based_on_revision" value="1"' in page
    # An "edit" that changes nothing is an acceptance.
    assert _post(client, csrf, second, "edited", 1, chain=original + "\n").status_code == 303
    assert read_decision(folder, second).decision == "accepted"

    assert _post(client, csrf, third, "rejected", 0, chain="whatever").status_code == 303
    assert read_decision(folder, third).decision == "rejected" and read_decision(folder, third).chain == ""
    assert sorted(read_decisions(folder)) == sorted([first, second, third])


def test_an_edit_that_cannot_be_trained_on_is_refused(client):
    client, csrf, data = client
    token = data.tokens[0]
    response = _post(client, csrf, token, "edited", 0, chain="just some words")
    assert response.status_code == 422 and "does not parse" in response.get_data(as_text=True)
    assert "just some words" in response.get_data(as_text=True)  # the text is kept, not lost
    lines = data.records[token].cot.target.split("\n")
    wrong = "\n".join([*lines[:2], lines[2].replace("decelerate", "accelerate"), "Meta action: accelerate, go straight."])
    response = _post(client, csrf, token, "edited", 0, chain=wrong)
    assert response.status_code == 422 and "ground-truth meta action" in response.get_data(as_text=True)
    assert read_decision(decisions_dir(data.annotations), token) is None


def test_a_stale_save_is_refused_and_overwrites_nothing(client):
    client, csrf, data = client
    token = data.tokens[1]
    folder = decisions_dir(data.annotations)
    assert _post(client, csrf, token, "rejected", 0).status_code == 303  # tab 1, loaded at revision 0
    before = (folder / f"{token}.json").read_bytes()
    response = _post(client, csrf, token, "accepted", 0)  # tab 2, also loaded at revision 0
    page = response.get_data(as_text=True)
    assert response.status_code == 409
    assert "another tab or reviewer saved this frame first" in page and "Nothing was overwritten" in page
    assert (folder / f"{token}.json").read_bytes() == before
    assert _post(client, csrf, token, "accepted", 1).status_code == 303  # from the current revision: saved
    assert read_decision(folder, token).revision == 2


def test_forms_from_elsewhere_and_foreign_hosts_are_refused(client):
    client, _, data = client
    token = data.tokens[0]
    assert _post(client, "not-the-token", token, "accepted", 0).status_code == 403
    assert _post(client, "", token, "accepted", 0).status_code == 403
    assert client.get("/frames", headers={"Host": "attacker.example"}).status_code == 400
    assert client.get("/frames", headers={"Host": "127.0.0.1:8765"}).status_code == 200
    assert not decisions_dir(data.annotations).exists()


def test_annotations_of_another_split_are_refused_by_name(review_data, tmp_path):
    lines = review_data.annotations.read_text().splitlines()
    record = json.loads(lines[0])
    record["sample_token"] = "f" * 32
    other = tmp_path / "other.jsonl"
    other.write_text(json.dumps(record) + "\n")
    with pytest.raises(DataFormatError, match=r"1 of 1 annotated frames are not in the split .*f{32}"):
        ReviewSession(ReviewSource(other, review_data.split))
    with pytest.raises(DataFormatError, match="no annotations file"):
        ReviewSource(tmp_path / "missing.jsonl", review_data.split)


def _cli(*args: str, **kwargs) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, **kwargs)


def test_the_command_serves_on_a_free_loopback_port_and_prints_the_url(review_data):
    process = _cli("from occvla.cli import main; main()", "review", str(review_data.annotations),
                   "--split", str(review_data.split), "--port", "0")
    try:
        summary = process.stdout.readline()
        url = process.stdout.readline().strip()
        assert "4 frames (2 flagged, 4 undecided)" in summary, process.stderr.read() if process.poll() else summary
        assert re.fullmatch(r"http://127\.0\.0\.1:\d+/", url)
        with urllib.request.urlopen(url + "frames?filter=flagged", timeout=20) as response:
            page = response.read().decode()
        assert set(re.findall(r'data-token="(\w+)"', page)) == set(review_data.flagged())
    finally:
        process.terminate()
        process.wait(timeout=20)


def test_without_flask_the_command_names_the_extra(review_data):
    block_flask = ("import sys, importlib.abc\n"
                   "class NoFlask(importlib.abc.MetaPathFinder):\n"
                   "    def find_spec(self, name, path=None, target=None):\n"
                   "        if name == 'flask' or name.startswith('flask.'): raise ModuleNotFoundError(name)\n"
                   "sys.meta_path.insert(0, NoFlask())\n"
                   "from occvla.cli import main; sys.exit(main())")
    process = _cli(block_flask, "review", str(review_data.annotations), "--split", str(review_data.split))
    out, err = process.communicate(timeout=60)
    assert process.returncode == 2
    assert err.strip().splitlines() == ["occvla review: error: the review page needs Flask, not installed: "
                                        "pip install 'occvla[review]'"]
