"""The browser tests' set-up: Debian's Chromium driven by Playwright, against the real
server over HTTP.

- ``browser``: one headless Chromium for the session, from ``CHROMIUM`` (the system binary:
  there is no browser download), with the fake camera fed by ``camera_photo``. The tests
  skip, saying why, only when no Chromium can be found.
- ``served``: a real uvicorn server (``tests.utils.live``) on a free port, on its own SQLite
  file (skipped on the PostgreSQL run), with a building trained from the tests' own images (``served.building_id``; its
  places ``place-0`` .. ``place-2`` on a line, 10 and 11 steps apart). The camera shows a
  view of ``place-0``.
- ``new_page(size="phone"|"desktop", camera=True)``: a fresh context and page. Every page
  records what it was told to speak (``spoken(page)``: ``speechSynthesis.speak`` is
  wrapped, since headless Chromium has no voice), its vibrations (``vibrations(page)``)
  and any Content-Security-Policy violation, which fails the test at teardown.
- ``axe_violations(page)``: axe-core's audit of the page as it is now (axe-core comes
  from the ``axe-playwright-python`` package, injected by the test, never by the page).
- ``focus_control(page, name)``: Tab until the focused element's accessible name
  contains ``name``; keyboard-only flows use it and then press Enter or Space.
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import httpx
import numpy as np
import pytest

from app.config import Settings
from app.db import migrate_to_head
from tests.conftest import ADMIN_TOKEN, ON_POSTGRES, build_trained
from tests.utils import scenes
from tests.utils.live import live_server

ON_PHONE = {"viewport": {"width": 390, "height": 844}, "device_scale_factor": 2, "is_mobile": True, "has_touch": True}
ON_DESKTOP = {"viewport": {"width": 1280, "height": 800}}

#: The texture seed of the trained building's first place (``build_trained``: 100 + index).
CAMERA_PLACE_SEED = 100


def _find_chromium() -> str | None:
    for candidate in (os.environ.get("WAYFINDER_TEST_CHROMIUM"), shutil.which("chromium"), "/usr/bin/chromium"):
        if candidate and Path(candidate).is_file():
            return candidate
    return None


CHROMIUM = _find_chromium()

#: Run in every page before its own scripts (an init script is not subject to the page's CSP).
RECORDER = """
(() => {
  window.__spoken = [];
  window.__vibrations = [];
  window.__cspViolations = [];
  document.addEventListener('securitypolicyviolation', (e) => {
    window.__cspViolations.push(e.violatedDirective + ' ' + e.blockedURI);
  });
  if (window.speechSynthesis) {
    const speak = window.speechSynthesis.speak.bind(window.speechSynthesis);
    window.speechSynthesis.speak = (utterance) => {
      window.__spoken.push(utterance.text);
      try { speak(utterance); } catch (e) { /* no voice in headless Chromium */ }
      // Headless Chromium never ends an utterance: end it, as a voice would.
      setTimeout(() => { if (utterance.onend) utterance.onend(new Event('end')); }, 10);
    };
  }
  navigator.vibrate = (pattern) => { window.__vibrations.push(pattern); return true; };
})();
"""


def write_y4m(path: Path, image_bgr: np.ndarray, frames: int = 2) -> Path:
    """A YUV4MPEG2 file of ``image_bgr`` ((H, W, 3) uint8, even H and W) repeated
    ``frames`` times: what Chromium's fake camera plays (``--use-file-for-fake-video-capture``)."""
    height, width = image_bgr.shape[:2]
    if height % 2 or width % 2:
        raise ValueError(f"a y4m frame needs an even size, not {width}x{height}")
    planes = cv2.cvtColor(image_bgr, cv2.COLOR_BGR2YUV_I420).tobytes()
    with path.open("wb") as out:
        out.write(f"YUV4MPEG2 W{width} H{height} F10:1 Ip A1:1 C420jpeg\n".encode())
        for _ in range(frames):
            out.write(b"FRAME\n")
            out.write(planes)
    return path


@pytest.fixture(scope="session")
def camera_photo(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The fake camera's y4m: a view of the trained building's ``place-0``, 640x480."""
    texture = scenes.place_texture(CAMERA_PLACE_SEED, (640, 480))
    image, _ = scenes.view(texture, 4242)
    return write_y4m(tmp_path_factory.mktemp("camera") / "place-0.y4m", cv2.cvtColor(image, cv2.COLOR_GRAY2BGR))


@pytest.fixture(scope="session")
def browser(camera_photo: Path) -> Iterator[Any]:
    if CHROMIUM is None:
        pytest.skip("no Chromium found (install Debian's chromium, or set WAYFINDER_TEST_CHROMIUM to its binary)")
    sync_api = pytest.importorskip("playwright.sync_api", reason="playwright is a test extra: pip install -e '.[test]'")
    playwright = sync_api.sync_playwright().start()
    try:
        browser = playwright.chromium.launch(
            executable_path=CHROMIUM,
            args=[
                "--no-sandbox",
                "--disable-gpu",
                "--disable-quic",
                "--no-first-run",
                "--disable-background-networking",
                "--disable-component-update",
                "--disable-sync",
                # No --use-fake-ui-for-media-stream: it grants every camera request, so a context
                # without the camera permission (new_page(camera=False)) would not be denied.
                "--use-fake-device-for-media-stream",
                f"--use-file-for-fake-video-capture={camera_photo}",
            ],
        )
        yield browser
        browser.close()
    finally:
        playwright.stop()


@dataclass
class Served:
    url: str
    building_id: int
    building_name: str
    admin_headers: dict[str, str]
    app: Any

    def client(self) -> httpx.Client:
        return httpx.Client(base_url=self.url, timeout=60)


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Served]:
    if ON_POSTGRES:
        pytest.skip("the browser tests run once, on SQLite files: they test the pages, not the database")
    database = tmp_path_factory.mktemp("web-db") / "wayfinder.db"
    settings = Settings(database_url=f"sqlite:///{database}", admin_token=ADMIN_TOKEN)
    migrate_to_head(settings.database_url)
    headers = {"Authorization": f"Bearer {ADMIN_TOKEN}"}
    with live_server(settings) as (url, app), httpx.Client(base_url=url, timeout=60) as client:
        building_id, _ = build_trained(client, headers, name="Synthetic Tower")  # type: ignore[arg-type]
        yield Served(url=url, building_id=building_id, building_name="Synthetic Tower", admin_headers=headers, app=app)


@pytest.fixture
def new_page(browser: Any) -> Iterator[Callable[..., Any]]:
    contexts: list[Any] = []
    pages: list[Any] = []

    def make(size: str = "phone", camera: bool = True) -> Any:
        options = dict(ON_PHONE if size == "phone" else ON_DESKTOP)
        context = browser.new_context(**options, permissions=["camera"] if camera else [])
        context.add_init_script(RECORDER)
        contexts.append(context)
        page = context.new_page()
        pages.append(page)
        return page

    yield make
    violations = []
    for page in pages:
        if not page.is_closed():
            violations += page.evaluate("() => window.__cspViolations || []")
    for context in contexts:
        context.close()
    assert not violations, f"Content-Security-Policy violations: {violations}"


def spoken(page: Any) -> list[str]:
    """What the page gave ``speechSynthesis.speak``, in order."""
    return page.evaluate("() => window.__spoken")


def vibrations(page: Any) -> list[Any]:
    """The patterns the page gave ``navigator.vibrate``, in order."""
    return page.evaluate("() => window.__vibrations")


def _axe_source() -> str:
    import axe_playwright_python

    return (Path(axe_playwright_python.__file__).parent / "axe.min.js").read_text(encoding="utf-8")


def axe_violations(page: Any) -> list[dict[str, Any]]:
    """axe-core's WCAG 2.1 A and AA violations on the page as it is now: ``[{id, impact,
    help, targets}]`` (empty when it passes)."""
    if not page.evaluate("() => typeof window.axe !== 'undefined'"):
        page.evaluate(_axe_source())
    result = page.evaluate(
        """() => axe.run(document, {runOnly: {type: 'tag', values: ['wcag2a', 'wcag2aa', 'wcag21a', 'wcag21aa']}})"""
    )
    return [
        {
            "id": v["id"],
            "impact": v["impact"],
            "help": v["help"],
            "targets": [n["target"] for n in v["nodes"]],
        }
        for v in result["violations"]
    ]


FOCUSED_NAME = """() => {
  const el = document.activeElement;
  if (!el || el === document.body) return '';
  const labelled = el.getAttribute('aria-labelledby');
  if (labelled) return labelled.split(/\\s+/).map(id => (document.getElementById(id) || {}).textContent || '').join(' ');
  if (el.getAttribute('aria-label')) return el.getAttribute('aria-label');
  if (el.labels && el.labels.length) return Array.from(el.labels).map(l => l.textContent).join(' ');
  return el.textContent || el.value || '';
}"""


def focused_name(page: Any) -> str:
    """The accessible name (its aria-labelledby, aria-label, label or text) of the focused element."""
    return " ".join(page.evaluate(FOCUSED_NAME).split())


def focus_control(page: Any, name: str, max_tabs: int = 60) -> None:
    """Press Tab until the focused element's accessible name contains ``name`` (any case)."""
    seen = []
    for _ in range(max_tabs):
        page.keyboard.press("Tab")
        current = focused_name(page)
        if name.casefold() in current.casefold():
            return
        seen.append(current)
    raise AssertionError(f"no control named {name!r} within {max_tabs} Tabs; focused in turn: {seen}")
