"""The status page driven in headless Chromium (Playwright with the system Chromium) against a real `primitex serve`.

A 4-frame 320x180 synthetic shot is uploaded through the REST API, a solve at levels 64,128 is started with
the session's page open, and the browser must show the curves gaining points as frames arrive, the
preview images, and the session row's progress. The server runs with a token, so the page is opened as
`/?token=...` (bearer header on fetch, the query parameter on the event stream).
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

TOKEN = "s3cret-token"
LEVELS = [64, 128]
CHROMIUM_NAMES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")


def find_chromium() -> str | None:
    """The system Chromium ($PRIMITEX_CHROMIUM, else the first of the usual names on PATH)."""
    env = os.environ.get("PRIMITEX_CHROMIUM")
    if env:
        return env if Path(env).is_file() else None
    for name in CHROMIUM_NAMES:
        found = shutil.which(name)
        if found:
            return found
    return None


CHROMIUM = find_chromium()
pytestmark = pytest.mark.skipif(CHROMIUM is None, reason="no system Chromium (apt-get install chromium) for the "
                                "status-page test; set PRIMITEX_CHROMIUM to its path if it is elsewhere")


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def serve_data(tmp_path_factory) -> Path:
    """The data folder of the module's server."""
    return tmp_path_factory.mktemp("serve_data")


@pytest.fixture(scope="module")
def server(serve_data):
    """A real `primitex serve` on a free loopback port with a token; killed at teardown."""
    data = serve_data
    port = free_port()
    log = (data / "server.log").open("w")
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    env.pop("PRIMITEX_TOKEN", None)
    proc = subprocess.Popen([sys.executable, "-m", "primitex", "serve", "--host", "127.0.0.1", "--port", str(port),
                             "--data-dir", str(data), "--workers", "1", "--token", TOKEN, "--log-level", "warning"],
                            stdout=log, stderr=subprocess.STDOUT, env=env)
    base = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 60
        while True:
            if proc.poll() is not None:
                pytest.fail(f"primitex serve exited with {proc.returncode}:\n{(data / 'server.log').read_text()}")
            try:
                if httpx.get(f"{base}/health", timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if time.monotonic() > deadline:
                pytest.fail(f"primitex serve not ready in 60 s:\n{(data / 'server.log').read_text()}")
            time.sleep(0.2)
        yield base
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)
        log.close()


@pytest.fixture(scope="module")
def api(server):
    with httpx.Client(base_url=server, headers={"Authorization": f"Bearer {TOKEN}"}, timeout=30) as c:
        yield c


@pytest.fixture(scope="module")
def session(api, tmp_path_factory):
    """A session of a small synthetic shot, uploaded (rig JSON + mesh, camera, plates, key); no solve yet."""
    from primitex.synth.shot import make_shot

    shot = make_shot(tmp_path_factory.mktemp("page_shot"), n_frames=4, resolution=(320, 180), albedo_size=256)
    mesh = json.loads(shot.rig_path.read_text())["mesh"] if shot.rig_path.suffix == ".json" else None
    files = [("rig", (shot.rig_path.name, shot.rig_path.read_bytes())),
             ("camera", (shot.camera_path.name, shot.camera_path.read_bytes()))]
    if mesh:
        files.append(("rig_files", (Path(mesh).name, (shot.rig_path.parent / mesh).read_bytes())))
    r = api.post("/v1/sessions", data={"name": "shot010"}, files=files)
    assert r.status_code == 201, r.text
    sid = r.json()["id"]
    for f in shot.frames:
        r = api.put(f"/v1/sessions/{sid}/plates/{f}", params={"ext": "exr"}, content=shot.plates[f].read_bytes(),
                    headers={"Content-Type": "application/octet-stream"})
        assert r.status_code == 200, r.text
    r = api.put(f"/v1/sessions/{sid}/keys/{shot.first_frame}", json=json.loads(shot.key_path.read_text()))
    assert r.status_code == 200, r.text
    return sid, shot


@pytest.fixture(scope="module")
def browser():
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=["--no-sandbox", "--disable-gpu"])
        try:
            yield b
        finally:
            b.close()


def points(page, selector: str) -> list[int]:
    return page.eval_on_selector_all(selector, "els => els.map(e => Number(e.dataset.points || 0))")


def test_page_follows_a_solve(server, api, session, browser, tmp_path):
    sid, shot = session
    n_solve = len(shot.frames) - 1
    errors: list[str] = []
    page = browser.new_page(viewport={"width": 1280, "height": 900})
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(f"{server}/?token={TOKEN}#/sessions/shot010", timeout=20_000)
    # the session's page is up before any frame is solved: every control has a chart, none has points
    page.wait_for_selector(".control[data-control]", timeout=15_000)
    n_controls = len(api.get(f"/v1/sessions/{sid}").json()["rig"]["params"])
    assert page.locator(".control[data-control]").count() == n_controls
    assert max(points(page, ".control")) == 0
    page.wait_for_selector(".live.on", timeout=15_000)  # the event stream is open (token as a query parameter)

    r = api.post(f"/v1/sessions/{sid}/solves", json={"levels": LEVELS})
    assert r.status_code == 202, r.text

    # the curves gain points as frames arrive: first some, then every solved frame
    seen: list[int] = []
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        n = min(points(page, ".control"))
        if not seen or n != seen[-1]:
            seen.append(n)
        if n >= n_solve:
            break
        if page.locator(".session-head .badge[data-state='failed']").count():
            pytest.fail(f"the solve failed: {api.get(f'/v1/sessions/{sid}').json()['error']}")
        time.sleep(0.05)
    assert seen[-1] == n_solve, f"curves reached {seen[-1]} of {n_solve} frames (server log in the data dir)"
    assert len(set(seen)) >= 3, f"no intermediate state seen: {seen}"  # 0, ..., n_solve: points arrived live
    page.wait_for_function(f"Number(document.querySelector('#cost .chart').dataset.points) >= {n_solve * len(LEVELS)}",
                           timeout=15_000)
    # progress and state in the header
    page.wait_for_selector(f".session-head .progress[data-solved='{n_solve}'][data-total='{n_solve}']", timeout=15_000)
    page.wait_for_selector(".session-head .badge[data-state='done']", timeout=15_000)
    # the previews load (written by the worker after solved frames)
    for kind in ("overlay", "pyramid"):
        page.wait_for_selector(f"#preview-{kind}[data-loaded='true'] img:not([hidden])", timeout=20_000)
        w = page.eval_on_selector(f"#preview-{kind} img", "img => img.naturalWidth")
        assert w > 100, f"{kind} preview did not decode"
    assert page.locator(".alert.error").count() == 0
    page.screenshot(path=str(tmp_path / "session.png"), full_page=True)

    # the session list: the row with its state and a full progress bar
    page.goto(f"{server}/?token={TOKEN}#/", timeout=20_000)
    row = page.wait_for_selector("tr.row[data-session='shot010']", timeout=15_000)
    assert row.get_attribute("data-state") == "done"
    prog = row.query_selector(".progress")
    assert prog.get_attribute("data-solved") == str(n_solve) and prog.get_attribute("data-total") == str(n_solve)
    assert "Done" in row.inner_text()
    assert not errors, errors
    page.close()


def test_page_shows_every_views_previews_labelled(server, serve_data, api, session, browser):
    """With previews of two views in the session's folder (as a two-view solve writes them), the page asks for
    each view's (?view=NAME, the views from X-Primitex-Views) and shows an overlay and a pyramid per view."""
    import numpy as np

    from primitex.plates import write_image

    _, shot = session
    files = [("rig", (shot.rig_path.name, shot.rig_path.read_bytes())),
             ("camera", (shot.camera_path.name, shot.camera_path.read_bytes()))]
    mesh = json.loads(shot.rig_path.read_text())["mesh"] if shot.rig_path.suffix == ".json" else None
    if mesh:
        files.append(("rig_files", (Path(mesh).name, (shot.rig_path.parent / mesh).read_bytes())))
    r = api.post("/v1/sessions", data={"name": "twoviews"}, files=files)
    assert r.status_code == 201, r.text
    folder = serve_data / "sessions" / r.json()["id"] / "previews"
    sizes = {("main", "overlay"): (320, 180), ("main", "pyramid"): (140, 70),
             ("view2", "overlay"): (200, 112), ("view2", "pyramid"): (150, 75)}
    for (view, kind), (w, h) in sizes.items():
        where = folder if view == "main" else folder / "views" / view
        where.mkdir(parents=True, exist_ok=True)
        write_image(where / f"{kind}.png", np.full((h, w, 3), 0.5, np.float32), dtype="uint8")
    time.sleep(0.05)  # preview.json is written after every view's PNGs, as the worker writes it
    (folder / "preview.json").write_text(json.dumps({"frame": 1002}))

    requested: list[str] = []
    page = browser.new_page(viewport={"width": 1280, "height": 900})
    page.on("request", lambda req: requested.append(req.url))
    page.goto(f"{server}/?token={TOKEN}#/sessions/twoviews", timeout=20_000)
    for (view, kind), (w, _) in sizes.items():
        fig = f"figure.preview.{kind}[data-view='{view}']"
        page.wait_for_selector(f"{fig}[data-loaded='true'] img:not([hidden])", timeout=20_000)
        assert page.eval_on_selector(f"{fig} img", "img => img.naturalWidth") == w, (view, kind)
        assert page.text_content(f"{fig} h2 .view-name") == view  # labelled with its view (main too: there are two)
        assert page.is_visible(f"{fig} h2 .view-name")
        assert "frame 1002" in page.inner_text(f"{fig} figcaption")
    assert page.locator("figure.preview").count() == 4
    assert [u for u in requested if "/preview/overlay.png" in u and "view=view2" in u]
    assert [u for u in requested if "/preview/pyramid.png" in u and "view=view2" in u]
    assert page.locator(".alert.error").count() == 0
    page.close()


def test_page_says_plainly_when_a_session_is_missing(server, browser):
    page = browser.new_page()
    page.goto(f"{server}/?token={TOKEN}#/sessions/no-such-shot", timeout=20_000)
    alert = page.wait_for_selector(".alert.error", timeout=15_000)
    assert "There is no session" in alert.inner_text()
    page.close()


def test_page_and_assets_are_served_without_outside_resources(server):
    r = httpx.get(f"{server}/", params={"token": TOKEN}, timeout=10)
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    html = r.text
    assert "http://" not in html.replace(server, "") and "https://" not in html and "//cdn" not in html
    for asset in ("app.js", "style.css", "favicon.svg"):
        a = httpx.get(f"{server}/static/{asset}", params={"token": TOKEN}, timeout=10)
        assert a.status_code == 200, asset
        assert "https://" not in a.text and "http://" not in a.text.replace("http://www.w3.org/2000/svg", ""), asset


def test_docs_link_carries_the_token(server, browser):
    """/docs stays protected; the page's link to it carries the token, and the docs fetch the schema with it."""
    import html as html_mod
    import re

    assert httpx.get(f"{server}/docs", timeout=10).status_code == 401
    page_html = httpx.get(f"{server}/", params={"token": TOKEN}, timeout=10).text
    links = [html_mod.unescape(h) for h in re.findall(r'<a href="([^"]*)" data-docs>', page_html)]
    assert links == [f"/docs?token={TOKEN}"]
    assert re.findall(r'<a href="([^"]*)" data-docs>', httpx.get(f"{server}/", timeout=10).text) == ["/docs"]
    docs = httpx.get(server + links[0], timeout=10)
    assert docs.status_code == 200 and "swagger" in docs.text.lower()
    schema_url = re.search(r"url: '([^']*)'", docs.text).group(1)
    assert schema_url == f"/openapi.json?token={TOKEN}"
    schema = httpx.get(server + schema_url, timeout=10)
    assert schema.status_code == 200 and "/v1/sessions" in schema.json()["paths"]
    # a token pasted into the page (opened without one) updates the link
    page = browser.new_page()
    page.goto(f"{server}/", timeout=20_000)
    page.wait_for_selector(".alert.error form input", timeout=15_000)
    assert page.get_attribute("footer a[data-docs]", "href") == "/docs"
    page.fill(".alert.error form input", TOKEN)
    page.click(".alert.error form button")
    page.wait_for_function(f"document.querySelector('footer a[data-docs]').getAttribute('href') === "
                           f"'/docs?token={TOKEN}'", timeout=15_000)
    page.close()
