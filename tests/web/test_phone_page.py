"""The phone page (``/app/``) in a real Chromium against the real server: "Where am I?" with
the fake camera (a view of ``place-0``), a journey followed by dispatched ``DeviceMotionEvent``
readings that the page's own step counter turns into steps, leaving the route, the arrival,
keyboard-only use, axe-core on every state, and the bad paths (an access code the server
refuses, a real 503 with ``Retry-After``, a denied camera, an unknown building).

Screenshots of the main states go to ``$WAYFINDER_SCREENSHOTS`` (``docs/screenshots`` to
regenerate the committed ones), else to the test's temporary directory.
"""

from __future__ import annotations

import os
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from app.config import Settings
from tests.utils import scenes
from tests.utils.live import live_server
from tests.web.conftest import CAMERA_PLACE_SEED, axe_violations, focus_control, spoken, vibrations

#: The page's vibration patterns (app/web/phone/voice.js), by kind of answer.
LOCALIZED, OFF_ROUTE, ARRIVED = [200], [100, 60, 100, 60, 100, 60, 100], [200, 100, 200, 100, 600]

#: Readings of a phone carried by a walker: a sine of ``steps`` periods on the vertical
#: acceleration (2 steps a second, 50 readings a second), then a second of standing still.
WALK = """([steps, amplitude]) => {
  const hz = 50, perStep = 25;
  const send = (z) => window.dispatchEvent(new DeviceMotionEvent('devicemotion',
      {accelerationIncludingGravity: {x: 0.3, y: 0.2, z}, interval: 1000 / hz}));
  for (let i = 0; i < steps * perStep; i++) send(9.81 + amplitude * Math.sin(2 * Math.PI * i / perStep));
  for (let i = 0; i < hz; i++) send(9.81);
}"""


def walk(page: Any, steps: int, amplitude: float = 3.0) -> None:
    page.evaluate(WALK, [steps, amplitude])


def wait_spoken(page: Any, text: str, anywhere: bool = False, timeout_ms: int = 20_000) -> None:
    """Until the page has spoken a sentence that starts with ``text`` (or holds it, ``anywhere``)."""
    test = "s.includes(t)" if anywhere else "s.startsWith(t)"
    try:
        page.wait_for_function(f"(t) => window.__spoken.some((s) => {test})", arg=text, timeout=timeout_ms)
    except Exception as exc:  # Playwright's TimeoutError: say what was spoken instead
        raise AssertionError(f"never spoke {text!r}; spoke {spoken(page)}; alert: {problem(page)!r}") from exc


def problem(page: Any) -> str:
    return page.locator("#problem").text_content() or ""


def assert_accessible(page: Any) -> None:
    assert axe_violations(page) == []


@pytest.fixture
def shots(tmp_path: Path) -> Any:
    folder = Path(os.environ.get("WAYFINDER_SCREENSHOTS") or tmp_path)
    folder.mkdir(parents=True, exist_ok=True)

    def take(page: Any, name: str) -> Path:
        size = "phone" if page.viewport_size["width"] < 600 else "desktop"
        path = folder / f"phone-{name}-{size}.png"
        page.screenshot(path=str(path), scale="css", full_page=False, animations="disabled")
        try:  # a palette of 32 colours keeps the committed pictures small (the page has few colours)
            from PIL import Image
        except ImportError:
            return path
        Image.open(path).convert("RGB").quantize(colors=32).save(path, optimize=True)
        return path

    return take


def open_building(new_page: Any, served: Any, size: str = "phone", camera: bool = True, motion: bool = True) -> Any:
    page = new_page(size, camera=camera)
    if motion:  # Chromium, like iOS, asks before a page may read the accelerometer
        page.context.grant_permissions(["accelerometer", "gyroscope"])
    page.goto(f"{served.url}/app/?building={served.building_id}")
    page.locator("#home").wait_for(state="visible")
    assert page.locator("#building-name").text_content() == served.building_name
    return page


def place0_jpeg(seed: int = 77) -> bytes:
    """A photo of the trained building's ``place-0`` (another view than the camera's)."""
    return scenes.encode_jpeg(scenes.view(scenes.place_texture(CAMERA_PLACE_SEED, (640, 480)), seed)[0])


def test_the_step_counter_counts_steps_and_not_a_trembling_hand(served, new_page):
    page = new_page("phone")
    page.goto(f"{served.url}/app/?building={served.building_id}")
    counted = page.evaluate(
        """async () => {
          const { StepCounter } = await import('./steps.js');
          const walk = WALK;
          const count = (steps, amplitude) => {
            const counter = new StepCounter(() => {});
            counter.start();
            walk([steps, amplitude]);
            counter.stop();
            return counter.steps;
          };
          return [count(12, 3.0), count(30, 0.4), count(7, 2.0)];
        }""".replace("WALK", WALK)
    )
    assert counted == [12, 0, 7]


def test_where_am_i_then_a_journey_off_the_route_and_to_arrival(served, new_page, shots):
    page = open_building(new_page, served)
    assert_accessible(page)
    shots(page, "building")

    # Where am I: the camera's frame goes to the server, which names the place it shows.
    with page.expect_response(lambda r: r.url.endswith("/localize")) as answer:
        page.get_by_role("button", name="Where am I?").click()
    assert answer.value.status == 200 and answer.value.json()["evidence"]["views"] == 1
    wait_spoken(page, "You are at Place 0.")
    assert page.locator("#answer").text_content() == "You are at Place 0."
    assert LOCALIZED in vibrations(page)
    assert_accessible(page)
    shots(page, "answer")

    # A second tap within a few seconds sends this photo and the last one as a sequence, a third three.
    for views in (2, 3):
        with page.expect_response(lambda r: r.url.endswith("/localize")) as answer:
            page.get_by_role("button", name="Where am I?").click()
        assert answer.value.json()["evidence"]["views"] == views
    page.wait_for_function("() => window.__spoken.length >= 3")

    # Take me to...: the search lists the matching places.
    page.get_by_role("button", name="Take me to…").click()
    page.get_by_label("Place name").fill("plac")
    assert page.locator("#match-count").text_content() == "3 places match."
    page.get_by_label("Place name").fill("place 1")
    assert page.locator("#match-count").text_content() == "1 place matches."
    assert_accessible(page)
    shots(page, "search")

    with page.expect_response(lambda r: r.url.endswith("/journeys")) as created:
        page.locator("#matches button", has_text="Place 1").click()
    journey = created.value.json()
    assert created.value.status == 201 and journey["tag"] == "place-0"  # started where the photo placed us
    wait_spoken(page, "You are at Place 0. Walk about 10 steps to Place 1.")
    assert page.locator("#journey-heading").text_content() == "Going to Place 1"
    assert_accessible(page)
    shots(page, "journey")

    # Walking on past Place 1, 21 steps, then pausing: the steps go out. Steps alone leave the
    # service unsure (a pedometer is off by 10-30 %), so it offers its candidates; the user
    # confirms one (a tactile sign), and the server says off the route.
    walk(page, 21)
    wait_spoken(page, "Perhaps Place 2.")
    page.get_by_role("button", name="I am at Place 2").click()
    wait_spoken(page, "You have left the route. Walk about 11 steps to Place 1.")
    assert OFF_ROUTE in vibrations(page)
    assert_accessible(page)
    shots(page, "off-route")

    # Back the 11 steps, confirmed again: arrived.
    walk(page, 11)
    wait_spoken(page, "Perhaps Place 1.")
    page.get_by_role("button", name="I am at Place 1").click()
    wait_spoken(page, "You have arrived at Place 1.")
    assert page.locator("#arrived").is_visible()
    assert ARRIVED in vibrations(page)
    assert_accessible(page)
    shots(page, "arrived")
    with served.client() as client:
        state = client.get(f"/v1/buildings/{served.building_id}/journeys/{journey['id']}").json()
    assert state["steps"] == 32 and state["state"] == "arrived"

    page.get_by_role("button", name="Done").click()
    page.locator("#home").wait_for(state="visible")
    with served.client() as client:
        assert client.get(f"/v1/buildings/{served.building_id}/journeys/{journey['id']}").status_code == 404


def test_every_flow_by_keyboard_alone(served, new_page, shots):
    page = new_page("desktop")
    page.context.grant_permissions(["accelerometer", "gyroscope"])
    page.goto(f"{served.url}/app/")
    page.locator("#picker").wait_for(state="visible")
    page.locator("#buildings button").first.wait_for()
    assert_accessible(page)
    shots(page, "start")

    focus_control(page, served.building_name)
    page.keyboard.press("Enter")
    page.locator("#home").wait_for(state="visible")
    assert page.evaluate("() => localStorage.getItem('wayfinder.building')") == str(served.building_id)
    shots(page, "building")

    focus_control(page, "Where am I?")
    page.keyboard.press("Enter")
    wait_spoken(page, "You are at Place 0.")
    shots(page, "answer")

    focus_control(page, "Take me to")
    page.keyboard.press("Space")
    page.locator("#search").wait_for(state="visible")
    focus_control(page, "Place name")
    page.keyboard.type("place 2")
    assert page.locator("#match-count").text_content() == "1 place matches."
    shots(page, "search")
    focus_control(page, "Place 2")
    page.keyboard.press("Enter")
    wait_spoken(page, "You are at Place 0. Walk about 10 steps to Place 1.")
    assert_accessible(page)
    shots(page, "journey")

    # The elevator: the floor picker opens on the floor list; the floor chosen goes to the server.
    focus_control(page, "I left the elevator")
    page.keyboard.press("Enter")
    assert page.evaluate("() => document.activeElement.id") == "floor"
    assert page.locator("#elevator").get_attribute("aria-expanded") == "true"
    assert_accessible(page)
    before = len(spoken(page))
    focus_control(page, "Confirm the floor")
    with page.expect_response(lambda r: r.url.endswith("/observations")) as observed:
        page.keyboard.press("Space")
    assert observed.value.status == 200
    page.wait_for_function("(n) => window.__spoken.length > n", arg=before)

    focus_control(page, "Repeat the instruction")
    page.keyboard.press("Enter")
    page.wait_for_function("(n) => window.__spoken.length > n + 1", arg=before)
    assert spoken(page)[-1] == spoken(page)[-2]

    # Steps alone leave the place uncertain (a pedometer is off by 10-30 %): the service's
    # candidates become buttons, and confirming one by keyboard places the user.
    walk(page, 10)
    wait_spoken(page, "Perhaps Place 1.")
    focus_control(page, "I am at Place 1")
    page.keyboard.press("Enter")
    wait_spoken(page, "You are at Place 1. Walk about 11 steps to Place 2.")
    walk(page, 11)
    wait_spoken(page, "Perhaps Place 2.")
    focus_control(page, "I am at Place 2")
    page.keyboard.press("Enter")
    wait_spoken(page, "You have arrived at Place 2.")
    assert_accessible(page)
    shots(page, "arrived")
    focus_control(page, "Done")
    page.keyboard.press("Enter")
    page.locator("#home").wait_for(state="visible")

    focus_control(page, "Choose another building")
    page.keyboard.press("Enter")
    page.locator("#picker").wait_for(state="visible")


def test_without_motion_the_page_says_so_and_photos_still_guide(served, new_page):
    page = open_building(new_page, served, motion=False)
    page.get_by_role("button", name="Take me to…").click()
    page.locator("#matches button", has_text="Place 2").click()
    page.locator("#motion-note").wait_for(state="visible")
    assert "Steps are not counted on this device" in page.locator("#motion-note").text_content()
    wait_spoken(page, "Take another photo", anywhere=True)  # no photo yet: the journey starts unsure
    walk(page, 10)
    page.wait_for_timeout(300)
    assert page.locator("#steps").text_content() == "Steps since the last update: 0"

    with page.expect_response(lambda r: r.url.endswith("/observations")) as observed:
        page.get_by_role("button", name="Where am I now?").click()
    assert observed.value.json()["photo"] is not None
    wait_spoken(page, "You are at Place 0. Walk about 10 steps to Place 1.")
    journey = observed.value.json()["id"]

    with page.expect_response(lambda r: r.request.method == "DELETE") as deleted:
        page.get_by_role("button", name="End the journey").click()
    assert deleted.value.status == 204
    wait_spoken(page, "The journey has ended.")
    with served.client() as client:
        assert client.get(f"/v1/buildings/{served.building_id}/journeys/{journey}").status_code == 404


def test_a_photo_every_20_steps_when_asked(served, new_page):
    page = open_building(new_page, served)
    page.get_by_role("button", name="Take me to…").click()
    page.locator("#matches button", has_text="Place 2").click()
    page.locator("#journey").wait_for(state="visible")
    page.get_by_label("Take a photo every 20 steps").check()
    with page.expect_response(lambda r: r.url.endswith("/observations")) as observed:
        walk(page, 20)
    assert observed.value.json()["photo"] is not None
    with served.client() as client:
        journey = client.get(f"/v1/buildings/{served.building_id}/journeys/{observed.value.json()['id']}").json()
    assert (journey["photos"], journey["steps"]) == (1, 20)


def test_the_text_scales_to_twice_its_size_without_sideways_scrolling(served, new_page):
    page = open_building(new_page, served)
    before = page.get_by_role("button", name="Take me to…").bounding_box()["height"]
    page.evaluate("() => { document.documentElement.style.fontSize = '200%'; }")
    assert page.get_by_role("button", name="Take me to…").bounding_box()["height"] >= 1.8 * before
    assert page.evaluate("() => document.documentElement.scrollWidth <= window.innerWidth")
    for name in ("Where am I?", "Take me to…", "Choose another building"):
        box = page.get_by_role("button", name=name).bounding_box()
        assert box["height"] >= 48 and box["width"] >= 48


def test_a_screen_reader_user_can_turn_the_speech_off(served, new_page):
    page = open_building(new_page, served)
    page.get_by_label("Speak the answers aloud").uncheck()
    page.get_by_role("button", name="Where am I?").click()
    page.locator("#answer", has_text="You are at Place 0.").wait_for()
    assert spoken(page) == []
    page.reload()
    assert not page.get_by_label("Speak the answers aloud").is_checked()


def test_the_page_can_be_installed_and_caches_only_its_own_files(served, new_page):
    page = open_building(new_page, served)
    manifest = httpx.get(f"{served.url}/app/manifest.webmanifest")
    assert manifest.headers["content-type"].startswith("application/manifest+json")
    for icon in manifest.json()["icons"]:
        assert httpx.get(f"{served.url}/app/{icon['src']}").status_code == 200
    page.get_by_role("button", name="Where am I?").click()
    wait_spoken(page, "You are at Place 0.")
    cached = page.evaluate(
        """async () => {
          await navigator.serviceWorker.ready;
          const cache = await caches.open((await caches.keys())[0]);
          return (await cache.keys()).map((r) => new URL(r.url).pathname);
        }"""
    )
    assert {"/app/", "/app/app.js", "/app/phone.css", "/web/common/api.js"} <= set(cached)
    assert not [path for path in cached if path.startswith("/v1/")]


def test_a_denied_camera_offers_the_camera_app_and_the_photo_is_used(served, new_page, shots):
    page = open_building(new_page, served, camera=False)
    page.get_by_role("button", name="Where am I?").click()
    page.locator("#fallback").wait_for(state="visible")
    assert "The camera is not allowed for this page." in problem(page)
    assert "Take a photo with the camera app" in problem(page)
    assert_accessible(page)
    shots(page, "camera-denied")

    # By keyboard: the file input is reached with Tab and opened with Space, as a button would be.
    focus_control(page, "Take a photo with the camera app")
    with page.expect_file_chooser() as chooser:
        page.keyboard.press("Space")
    with page.expect_response(lambda r: r.url.endswith("/localize")) as answer:
        chooser.value.set_files(files=[{"name": "photo.jpg", "mimeType": "image/jpeg", "buffer": place0_jpeg()}])
    assert answer.value.status == 200
    wait_spoken(page, "You are at Place 0.")
    assert page.locator("#problem").is_hidden()


def test_an_unknown_building_shows_the_services_message_and_the_list(served, new_page, shots):
    page = new_page("phone")
    page.goto(f"{served.url}/app/?building=999999")
    page.locator("#picker").wait_for(state="visible")
    page.locator("#problem").wait_for(state="visible")
    with served.client() as client:
        detail = client.get("/v1/buildings/999999/places").json()["detail"]
    assert problem(page) == detail
    wait_spoken(page, detail)
    page.locator("#buildings button").first.wait_for()
    assert_accessible(page)
    shots(page, "error")


@pytest.fixture(scope="module")
def guarded(served) -> Iterator[tuple[str, Any]]:
    """A second server on the served building's database: one compute slot and no queue (so a
    held slot makes the next photo a 503), and a client token ("the access code")."""
    settings = served.app.state.settings.model_copy(
        update={"cpu_workers": 1, "max_queue_depth": 0, "client_token": "open-sesame", "run_jobs": False}
    )
    with live_server(Settings(**settings.model_dump())) as (url, app):
        yield url, app


def test_a_wrong_access_code_shows_the_services_refusal_and_the_right_one_works(served, guarded, new_page, shots):
    url, _ = guarded
    page = new_page("phone")
    page.goto(f"{url}/app/?building={served.building_id}")
    page.locator("#access").wait_for(state="visible")
    refusal = httpx.get(f"{url}/v1/buildings/{served.building_id}/places").json()["detail"]
    assert problem(page) == refusal

    page.get_by_role("textbox", name="Access code").fill("open-sesam")
    page.get_by_role("button", name="Use this access code").click()
    page.wait_for_function("() => window.__spoken.length >= 2")
    assert page.locator("#access").is_visible() and problem(page) == refusal
    assert_accessible(page)
    shots(page, "access-code")

    focus_control(page, "Access code")  # and by keyboard alone
    page.keyboard.type("open-sesame")
    focus_control(page, "Use this access code")
    page.keyboard.press("Enter")
    page.locator("#home").wait_for(state="visible")
    assert page.locator("#access").is_hidden()
    assert page.evaluate("() => Object.values(localStorage).every((v) => !v.includes('open-sesame'))")
    assert "open-sesame" not in page.url


def test_a_busy_server_is_waited_for_and_the_page_says_so(served, guarded, new_page):
    url, app = guarded
    page = new_page("phone")
    page.goto(f"{url}/app/?building={served.building_id}")
    page.get_by_role("textbox", name="Access code").fill("open-sesame")
    page.get_by_role("button", name="Use this access code").click()
    page.locator("#home").wait_for(state="visible")

    refused = []
    page.on("response", lambda r: refused.append(r.headers.get("retry-after")) if r.status == 503 else None)
    held, release = threading.Event(), threading.Event()

    def hold_the_only_slot() -> None:
        with app.state.admission.admit():
            held.set()
            release.wait(30)

    holder = threading.Thread(target=hold_the_only_slot)
    holder.start()
    try:
        assert held.wait(10)
        page.get_by_role("button", name="Where am I?").click()
        wait_spoken(page, "The server is busy; trying again in")
    finally:
        release.set()
        holder.join(10)
    assert refused and int(refused[0]) >= 1  # the service's own 503, with its Retry-After
    unit = "second" if refused[0] == "1" else "seconds"
    assert f"The server is busy; trying again in {refused[0]} {unit}." in spoken(page)
    wait_spoken(page, "You are at Place 0.")
