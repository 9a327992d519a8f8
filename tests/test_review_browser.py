"""The review browser: a real headless Chromium (Debian's, driven by Playwright) reviews a clip by
keyboard, and the server refuses traversal, oversized bodies and bad decisions.

The browser is /usr/bin/chromium from Debian's `chromium` package (`make system-libs` installs it);
Playwright drives it as is, so no browser is downloaded. The test fails, not skips, without it.
"""

from __future__ import annotations

import contextlib
import http.client
import json
import os
import threading
import time
from pathlib import Path

import pytest

from vtfset.packs import load_pack
from vtfset.qa import RenderConfig, RenderModel, clip_entry, load_decisions, make_server, render_clip
from vtfset.bench.clip import KnownClip, write_known_clip
from vtfset.qa.server import MAX_BODY

pytestmark = pytest.mark.slow

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run",
                 "--autoplay-policy=no-user-gesture-required"]  # play() from the test, as a click would
CLIPS = ("vid-a-000", "vid-b-000", "vid-c-000")


@pytest.fixture(scope="module")
def workspace(tmp_path_factory):
    """A workspace with one rendered fixture clip; the other index entries show its sheet too."""
    root = tmp_path_factory.mktemp("ws")
    files = write_known_clip(root / "fixture", KnownClip(frames=8, size=96), clip_id=CLIPS[0], subject="s1")
    config = RenderConfig(sample_frames=2, worst_frames=1, worst_min_gap_s=0.05, detail_subdivisions=1,
                          sheet_panel_px=96, full_video=True)
    record = render_clip(files, RenderModel.from_pack(load_pack("standin")), config, root / "render" / CLIPS[0])
    index = [{**clip_entry(CLIPS[0], record, f"render/{CLIPS[0]}"), "suspicion": 3.0}]
    for k, clip in enumerate(CLIPS[1:], 1):
        index.append({**index[0], "clip": clip, "subject": f"s{k + 1}", "suspicion": 2.0 - k,
                      "flags": ["landmark_error"] if k == 1 else []})
    # A clip rendered without the overlay video: the page plays its crop with its sound instead.
    index[1] = {k: v for k, v in index[1].items() if k != "video"}
    index[1].update(crop_video="fixture/crop.mp4", audio="fixture/audio.wav")
    outside = tmp_path_factory.mktemp("outside") / "secret.png"
    outside.write_bytes(b"not for the reviewer")
    (root / "render" / "escape.png").symlink_to(outside)
    index[2] = {**index[2], "plot": "render/escape.png"}  # named by the index, but it leaves the workspace
    (root / "secret.txt").write_text("workspace file outside the QA outputs")
    return root, index


@pytest.fixture()
def server(workspace, tmp_path):
    root, index = workspace
    log = root / "qa" / "decisions.jsonl"
    if log.exists():
        log.unlink()
    srv = make_server(root, index, port=0, reviewer="tester")
    thread = threading.Thread(target=srv.serve_forever, daemon=True)
    thread.start()
    yield srv, root
    srv.shutdown()
    srv.server_close()


def request(srv, method: str, path: str, body: bytes | None = None, headers: dict | None = None):
    host, port = srv.server_address[:2]
    conn = http.client.HTTPConnection(host, port, timeout=10)
    try:
        conn.request(method, path, body=body, headers=headers or {})
        response = conn.getresponse()
        return response.status, response.read()
    finally:
        conn.close()


def post(srv, obj, **headers) -> tuple[int, bytes]:
    body = json.dumps(obj).encode()
    return request(srv, "POST", "/api/decisions", body, {"Content-Type": "application/json", **headers})


@pytest.mark.parametrize("path", [
    "/files/../secret.txt",
    "/files/render/../secret.txt",
    "/files/%2e%2e/secret.txt",
    "/files/render/%2e%2e%2fsecret.txt",
    "/files/%252e%252e/secret.txt",
    "/files/render%252f..%252fsecret.txt",
    "/files//etc/passwd",
    "/files/%2fetc%2fpasswd",
    "/files/secret.txt",
    "/files/qa/decisions.jsonl",
    "/files/render/escape.png",
    "/files/render/%ff.png",
    "/../../etc/passwd",
])
def test_traversal_absolute_encoded_and_symlinked_paths_are_404(server, path):
    srv, _ = server
    status, body = request(srv, "GET", path)
    assert status == 404, (path, body)
    assert b"not for the reviewer" not in body and b"root:" not in body


def test_the_index_files_are_served(server, workspace):
    srv, _ = server
    _, index = workspace
    status, body = request(srv, "GET", "/files/" + index[0]["sheet"])
    assert status == 200 and body.startswith(b"\x89PNG")
    status, body = request(srv, "GET", "/api/clips")
    clips = json.loads(body)
    assert status == 200 and [c["clip"] for c in clips["clips"]] == list(CLIPS)  # by suspicion, highest first
    assert clips["progress"] == {"reviewed": 0, "total": 3}


def test_bad_decisions_and_big_bodies_are_refused(server):
    srv, root = server
    assert post(srv, {"clip": "no-such-clip", "verdict": "reject", "note": ""})[0] == 400
    assert post(srv, {"clip": CLIPS[0], "verdict": "maybe", "note": ""})[0] == 400
    assert post(srv, {"clip": CLIPS[0], "verdict": "accept", "note": "", "reviewer": "someone else"})[0] == 400
    assert post(srv, {"clip": CLIPS[0], "verdict": "accept", "note": "x" * (MAX_BODY + 1)})[0] == 413
    assert request(srv, "POST", "/api/decisions", b"clip=a", {"Content-Type": "text/plain"})[0] == 415
    assert request(srv, "POST", "/api/decisions", b"{", {"Content-Type": "application/json"})[0] == 400
    assert post(srv, {"clip": CLIPS[0], "verdict": "accept", "note": ""}, Host="evil.example:80")[0] == 403
    assert load_decisions(root / "qa" / "decisions.jsonl") == {}
    status, body = post(srv, {"clip": CLIPS[0], "verdict": "accept", "note": "fine"})
    assert status == 200 and json.loads(body)["progress"] == {"reviewed": 1, "total": 3}
    assert load_decisions(root / "qa" / "decisions.jsonl")[CLIPS[0]].reviewer == "tester"


@pytest.mark.parametrize("body,headers", [
    ('{"clip": "vid-a-000", "verdict": "reject", "note": "\\ud800"}', {}),  # a lone surrogate
    ('{"clip": "vid-a-000", "verdict": "reject", "note": ' + "9" * 5000 + "}", {}),  # a 5000-digit integer
    ("[" * 8000 + "]" * 8000, {}),  # nested deeper than the parser's recursion
    ('{"clip": "vid-a-000", "verdict": "accept"}', {"Content-Length": "\u0661\u0662"}),  # Arabic-Indic digits
])
def test_hostile_requests_get_an_answer_and_the_server_keeps_serving(server, body, headers):
    srv, _ = server
    host, port = srv.server_address[:2]
    conn = http.client.HTTPConnection(host, port, timeout=10)
    try:
        data = body.encode("utf-8")
        conn.putrequest("POST", "/api/decisions")
        conn.putheader("Content-Type", "application/json")
        length = headers.get("Content-Length", str(len(data)))
        conn.putheader("Content-Length", length.encode("utf-8").decode("latin-1"))
        conn.endheaders(data)
        response = conn.getresponse()
        assert 400 <= response.status < 500, (response.status, response.read())
    finally:
        conn.close()
    assert request(srv, "GET", "/api/clips")[0] == 200
    assert request(srv, "GET", "/api/decisions") == (200, b"{}")  # nothing was saved


@pytest.mark.parametrize("kind", ["link", "folder"])
def test_a_decision_log_that_became_a_link_or_a_folder_is_a_500_and_nothing_is_written_through_it(
        server, tmp_path, kind):
    from vtfset.qa.decisions import DecisionLogError

    srv, root = server
    log = root / "qa" / "decisions.jsonl"
    log.parent.mkdir(exist_ok=True)
    outside = tmp_path / "elsewhere.jsonl"
    outside.write_bytes(b"")
    try:
        if kind == "link":
            log.symlink_to(outside)  # while serving: the server opens it afresh for each decision
        else:
            log.mkdir()
        status, body = post(srv, {"clip": CLIPS[0], "verdict": "reject", "note": ""})
        assert status == 500 and "not saved" in json.loads(body)["error"], (status, body)
        assert outside.read_bytes() == b"", "nothing was appended through the link"
        assert request(srv, "GET", "/")[0] == 200  # the server keeps serving
        with pytest.raises(DecisionLogError):  # and `qa serve` refuses to start on such a log
            make_server(root, [], port=0, reviewer="tester")
    finally:
        log.rmdir() if kind == "folder" else log.unlink()


def test_an_idle_connection_is_closed_after_its_timeout(server, monkeypatch):
    import socket

    from vtfset.qa import server as review

    srv, _ = server
    monkeypatch.setattr(srv.RequestHandlerClass, "timeout", 0.5)
    idle = socket.create_connection(srv.server_address[:2], timeout=10)  # says nothing
    idle.settimeout(5)
    assert idle.recv(1) == b"", "the server closes a connection idle past its timeout"
    idle.close()
    assert review.IDLE_TIMEOUT_S <= 60 and review.MAX_CONNECTIONS >= 16  # the shipped bounds


def _wait_for(condition, seconds: float = 10.0) -> None:
    deadline = time.monotonic() + seconds
    while not condition():
        assert time.monotonic() < deadline, "timed out waiting"
        time.sleep(0.02)


def test_past_the_connection_cap_a_new_connection_is_turned_away(workspace, monkeypatch):
    import socket

    from vtfset.qa import server as review

    root, index = workspace
    monkeypatch.setattr(review, "MAX_CONNECTIONS", 3)
    srv = make_server(root, index, port=0, reviewer="tester")
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    held = []
    try:
        held = [socket.create_connection(srv.server_address[:2], timeout=10) for _ in range(3)]
        _wait_for(lambda: srv._slots._value == 0)  # all three accepted, each waiting for its request
        extra = socket.create_connection(srv.server_address[:2], timeout=10)
        assert extra.recv(64).startswith(b"HTTP/1.1 503"), "past the cap: turned away at once"
        extra.close()
        for sock in held:
            sock.close()
        _wait_for(lambda: srv._slots._value == 3)  # their slots come back as they close
        assert request(srv, "GET", "/api/clips")[0] == 200
    finally:
        for sock in held:
            sock.close()
        srv.shutdown()
        srv.server_close()


def test_a_reviewer_rejects_by_keyboard_notes_and_sees_both_after_reload(server, tmp_path):
    from playwright import sync_api  # the dev extra; a missing install fails here rather than skipping
    assert CHROMIUM.is_file(), f"{CHROMIUM} is missing: `make system-libs` installs Debian's chromium package"
    srv, root = server
    expect = sync_api.expect
    url = f"http://127.0.0.1:{srv.server_address[1]}/"
    note = 'jaw lags the audio <img src=x onerror="document.title=1">'
    with sync_api.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        try:
            page = browser.new_page(viewport={"width": 1280, "height": 900})
            page.goto(url)
            page.wait_for_selector(f'#clip-list li[data-clip="{CLIPS[0]}"].current')
            assert page.locator("#progress-text").inner_text() == "0 / 3 reviewed"
            page.keyboard.press("j")  # the second clip by suspicion
            page.wait_for_selector(f'#clip-list li[data-clip="{CLIPS[1]}"].current')
            page.keyboard.press("r")
            expect(page.locator("#verdict")).to_have_attribute("data-verdict", "reject")
            page.keyboard.press("n")
            page.keyboard.type(note)
            page.keyboard.press("Enter")
            expect(page.locator("#saved-note")).to_have_text(note)

            page.reload()
            page.wait_for_selector(f'#clip-list li[data-clip="{CLIPS[1]}"].current')
            page.select_option("#filter-flag", "landmark_error")
            expect(page.locator("#clip-list li")).to_have_count(1)
            page.select_option("#filter-flag", "")
            page.select_option("#filter-subject", "s3")
            expect(page.locator("#clip-list li")).to_have_count(1)
            page.select_option("#filter-subject", "")
            page.select_option("#filter-status", "unreviewed")
            expect(page.locator("#clip-list li")).to_have_count(2)
            page.select_option("#filter-status", "")
            page.locator("#main").click(position={"x": 5, "y": 5})  # keys go to the page, not the select
            assert page.locator("#verdict").get_attribute("data-verdict") == "reject"
            assert page.locator("#verdict").inner_text() == "rejected by tester"
            assert page.locator("#note").input_value() == note
            assert page.locator("#saved-note").inner_text() == note  # shown as text ...
            assert page.locator("#saved-note img").count() == 0 and page.title() != "1"  # ... not as markup
            assert page.locator("#progress-text").inner_text() == "1 / 3 reviewed"
            assert page.locator(f'#clip-list li[data-clip="{CLIPS[1]}"] .badge.reject').count() == 1
            expect(page.locator("#sheet")).to_have_js_property("complete", True)
            assert page.locator("#sheet").evaluate("img => img.naturalWidth") > 0
            shot = Path(os.environ.get("VTFSET_REVIEW_SCREENSHOT", tmp_path / "review.png"))
            page.screenshot(path=str(shot), full_page=False)
            assert shot.stat().st_size > 10_000
        finally:
            browser.close()
    decisions = load_decisions(root / "qa" / "decisions.jsonl")
    assert decisions[CLIPS[1]].verdict == "reject" and decisions[CLIPS[1]].note == note
    assert CLIPS[0] not in decisions


def test_files_are_served_by_byte_range_for_the_video_player(server, workspace):
    srv, root = server
    _, index = workspace
    video = index[0]["video"]
    size = (root / video).stat().st_size
    status, body = request(srv, "GET", f"/files/{video}", headers={"Range": "bytes=0-9"})
    assert status == 206 and body == (root / video).read_bytes()[:10]
    status, body = request(srv, "GET", f"/files/{video}", headers={"Range": f"bytes=-{size + 5}"})
    assert status == 206 and len(body) == size
    assert request(srv, "GET", f"/files/{video}", headers={"Range": f"bytes={size}-"})[0] == 416
    assert request(srv, "GET", f"/files/{video}", headers={"Range": "bytes=0-1,4-5"}) == (200, (root / video).read_bytes())
    # Malformed or absurd headers are ignored (RFC 9110) or unsatisfiable, never a server error (issue 44).
    whole = (200, (root / video).read_bytes())
    for header in ("bytes=5-1", "bytes=\u0663-5", "bytes=0-" + "9" * 5000, "bytes=x-y"):
        assert request(srv, "GET", f"/files/{video}", headers={"Range": header.encode("utf-8").decode("latin-1")}) \
            in (whole, (206, (root / video).read_bytes()))
    assert request(srv, "GET", f"/files/{video}", headers={"Range": "bytes=" + "9" * 5000 + "-"})[0] == 416


def test_a_post_from_another_origin_or_with_two_hosts_is_refused(server):
    srv, root = server
    host = "%s:%d" % srv.server_address[:2]
    decision = {"clip": CLIPS[0], "verdict": "accept", "note": ""}
    assert post(srv, decision, Origin="http://evil.example")[0] == 403
    body = json.dumps(decision).encode()
    conn = http.client.HTTPConnection(*srv.server_address[:2], timeout=10)
    try:  # http.client sends one Host; a second is added by hand
        conn.putrequest("POST", "/api/decisions", skip_host=True)
        for name, value in (("Host", host), ("Host", "evil.example"), ("Content-Type", "application/json"),
                            ("Content-Length", str(len(body)))):
            conn.putheader(name, value)
        conn.endheaders(body)
        assert conn.getresponse().status == 403
    finally:
        conn.close()
    assert load_decisions(root / "qa" / "decisions.jsonl") == {}
    assert post(srv, decision, Origin=f"http://{host}")[0] == 200  # the page itself


@contextlib.contextmanager
def review_page(url: str, clip: str, width: int = 1280, height: int = 900):
    """Chromium on the review page at `url`, once it shows `clip`."""
    from playwright import sync_api

    with sync_api.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        try:
            page = browser.new_page(viewport={"width": width, "height": height})
            page.goto(url)
            page.wait_for_selector(f'#clip-list li[data-clip="{clip}"].current')
            yield page
        finally:
            browser.close()


def test_on_a_phone_every_control_fits_and_the_overlay_video_plays_with_sound(server, workspace, tmp_path):
    import av
    from playwright import sync_api

    srv, root = server
    _, index = workspace
    with av.open(str(root / index[0]["video"])) as c:
        assert c.streams.audio, "the overlay video carries the clip's sound"
    url = f"http://127.0.0.1:{srv.server_address[1]}/"
    with review_page(url, CLIPS[0], 360, 740) as page:
        assert page.evaluate("document.documentElement.scrollWidth") <= 360, "nothing runs off the screen"
        for button in ("#accept", "#reject", "#save-note"):
            box = page.locator(button).bounding_box()
            assert box is not None and box["x"] >= 0 and box["x"] + box["width"] <= 360, (button, box)
        sync_api.expect(page.locator("#player")).to_be_visible()
        page.wait_for_function("document.getElementById('player').readyState >= 1", timeout=20_000)
        assert page.evaluate("document.getElementById('player').duration") > 0
        page.evaluate("""() => new Promise((done) => { const v = document.getElementById('player');
                         v.addEventListener('seeked', done, { once: true }); v.currentTime = 0.1; })""")
        links = page.locator("#frames a")
        assert links.count() == len(index[0]["frames"]) > 0
        href = links.first.get_attribute("href")
        assert page.request.get(url.rstrip("/") + href).status == 200  # a frame at full size
        page.keyboard.press("Tab")  # keyboard focus is drawn
        assert page.evaluate("getComputedStyle(document.activeElement).outlineStyle") != "none"
        shot = Path(os.environ.get("VTFSET_REVIEW_PHONE_SCREENSHOT", tmp_path / "review-phone.png"))
        page.screenshot(path=str(shot), full_page=True)
        assert shot.stat().st_size > 10_000


def test_without_an_overlay_video_the_crop_plays_with_the_clips_sound_in_step(server):
    from playwright import sync_api

    srv, _ = server
    url = f"http://127.0.0.1:{srv.server_address[1]}/#clip={CLIPS[1]}"
    with review_page(url, CLIPS[1]) as page:
        sync_api.expect(page.locator("#player")).to_be_visible()
        assert page.evaluate("document.getElementById('player').src").endswith("/files/fixture/crop.mp4")
        assert page.evaluate("document.getElementById('sound').src").endswith("/files/fixture/audio.wav")
        assert "with the clip's sound" in page.locator("#player-caption").inner_text()
        page.wait_for_function("document.getElementById('player').readyState >= 1", timeout=20_000)
        page.evaluate("document.getElementById('player').play()")
        page.wait_for_function("!document.getElementById('sound').paused", timeout=20_000)
        page.evaluate("document.getElementById('player').pause()")
        page.wait_for_function("document.getElementById('sound').paused", timeout=5_000)
        page.evaluate("""() => new Promise((done) => { const v = document.getElementById('player');
                         v.addEventListener('seeked', done, { once: true }); v.currentTime = 0.1; })""")
        drift = page.evaluate("Math.abs(document.getElementById('sound').currentTime - 0.1)")
        assert drift < 0.06, drift  # a seek moves the sound too
        # The overlay clip plays its own (sound-carrying) video, with no second track beside it.
        page.locator(f'#clip-list li[data-clip="{CLIPS[0]}"]').click()
        page.wait_for_selector(f'#clip-list li[data-clip="{CLIPS[0]}"].current')
        assert page.evaluate("document.getElementById('sound').getAttribute('src')") is None


def test_qa_on_a_workspace_without_renders_says_what_to_run_first(tmp_path, capsys):
    from vtfset.cli import main
    from vtfset.workspace import Workspace

    Workspace(tmp_path / "w").save_snapshot({"config": {}}, [])
    assert main(["qa", "export", str(tmp_path / "w")]) == 2
    assert "--until render" in capsys.readouterr().err
