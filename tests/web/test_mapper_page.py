"""The mapper's page at ``/map/`` in a real Chromium, against the real server over HTTP.

Truth: the service's own answers (the details of its 401, 409 and 422, fetched again with httpx and
compared word for word), the tests' own images (seeded textures: a photo of a place we
uploaded localizes back to it), and axe-core's audit of each state the page reaches.
Screenshots go to ``$WAYFINDER_SCREENSHOTS`` (``docs/screenshots``) when it is set.
"""

from __future__ import annotations

import base64
import io
import json
import os
from pathlib import Path
from typing import Any

import cv2
import httpx
import numpy as np
import pytest

from tests.conftest import ADMIN_TOKEN
from tests.utils import scenes
from tests.web.conftest import CAMERA_PLACE_SEED, axe_violations, focus_control, focused_name

#: The seeds of the new building's places in the mapper flow: the lobby is the texture the
#: fake camera shows (a view of it), so the phone page's camera finds the lobby.
NEW_PLACE_SEEDS = {"lobby": CAMERA_PLACE_SEED, "desk": 701}
TIMEOUT_MS = 60_000


@pytest.fixture
def shots(tmp_path: Path):
    """``shot(page or locator, name)``: a PNG of the viewport (or of one element) as it is, into
    ``$WAYFINDER_SCREENSHOTS`` or tmp."""
    directory = Path(os.environ.get("WAYFINDER_SCREENSHOTS") or tmp_path)
    directory.mkdir(parents=True, exist_ok=True)

    def shot(target: Any, name: str) -> Path:
        from PIL import Image  # matplotlib's own dependency

        # Kept small for the repository: CSS pixels (a phone's 2x halved) and 64 colours.
        ratio = getattr(target, "page", target).evaluate("() => window.devicePixelRatio")
        image = Image.open(io.BytesIO(target.screenshot())).convert("RGB")
        if ratio > 1:
            image = image.resize((round(image.width / ratio), round(image.height / ratio)), Image.LANCZOS)
        path = directory / f"map-{name}.png"
        image.quantize(colors=64).save(path, optimize=True)
        return path

    return shot


def write_photos(directory: Path, prefix: str, seed: int, n: int, first_view: int = 0) -> list[str]:
    """``n`` JPEG views of the place textured by ``seed``, written as files; their paths."""
    directory.mkdir(parents=True, exist_ok=True)
    texture = scenes.place_texture(seed)
    paths = []
    for i, image in enumerate(scenes.sequence(texture, seed * 10 + first_view, n)):
        path = directory / f"{prefix}-{first_view + i}.jpg"
        path.write_bytes(scenes.encode_jpeg(image))
        paths.append(str(path))
    return paths


def assert_clean(page: Any, state: str) -> None:
    violations = axe_violations(page)
    assert violations == [], f"axe-core, {state}: {violations}"


#: Uncaught errors of the pages a test opened (an unhandled rejection too): each test ends with none.
PAGE_ERRORS: list[str] = []


@pytest.fixture(autouse=True)
def no_page_errors():
    PAGE_ERRORS.clear()
    yield
    assert PAGE_ERRORS == [], f"the page raised: {PAGE_ERRORS}"


def open_page(new_page, served, size: str = "desktop", camera: bool = True) -> Any:
    page = new_page(size, camera=camera)
    page.set_default_timeout(TIMEOUT_MS)
    page.on("pageerror", lambda error: PAGE_ERRORS.append(str(error)))
    page.goto(served.url + "/map/")
    return page


def sign_in(page: Any, token: str = ADMIN_TOKEN) -> None:
    page.get_by_label("Admin token").fill(token)
    page.get_by_role("button", name="Sign in").click()


def open_building(page: Any, name: str) -> None:
    page.get_by_role("button", name=f"Open {name}").click()
    page.wait_for_selector("#building:not([hidden])")
    page.wait_for_function("() => document.querySelectorAll('#coverage-rows tr').length > 0")


def stored_tokens(page: Any) -> dict[str, Any]:
    return page.evaluate(
        "() => ({session: sessionStorage.getItem('wayfinder-admin-token'), local: localStorage.length, url: location.href})"
    )


def test_a_wrong_token_shows_the_services_401_and_nothing_is_kept(served, new_page, shots):
    page = open_page(new_page, served, "phone")
    assert_clean(page, "signed out")
    # The audit can fail: an unlabelled input is found, under this page's CSP.
    page.evaluate("() => document.body.append(Object.assign(document.createElement('input'), {id: 'unlabelled'}))")
    assert "label" in {v["id"] for v in axe_violations(page)}
    page.evaluate("() => document.getElementById('unlabelled').remove()")
    shots(page, "sign-in-phone")
    sign_in(page, "not-the-token")
    expected = httpx.get(served.url + "/v1/buildings", headers={"Authorization": "Bearer not-the-token"})
    assert expected.status_code == 401
    alert = page.locator("#sign-in-error")
    page.wait_for_function("() => document.getElementById('sign-in-error').textContent !== ''")
    assert alert.text_content() == expected.json()["detail"]
    assert page.locator("#buildings").is_hidden()
    kept = stored_tokens(page)
    assert kept["session"] is None and kept["local"] == 0 and "not-the-token" not in kept["url"]
    assert_clean(page, "a wrong token")


def test_sign_in_keeps_the_token_in_the_session_only_and_sign_out_forgets_it(served, new_page, shots):
    page = open_page(new_page, served, "phone")
    sign_in(page)
    page.get_by_role("button", name=f"Open {served.building_name}").wait_for()
    kept = stored_tokens(page)
    assert kept["session"] == ADMIN_TOKEN and kept["local"] == 0 and ADMIN_TOKEN not in kept["url"]
    # A taken name: the service's 409, as it is.
    page.get_by_label("Building's name").fill(served.building_name)
    page.get_by_role("button", name="Create building").click()
    page.wait_for_function("() => document.getElementById('create-error').textContent !== ''")
    taken = httpx.post(served.url + "/v1/buildings", json={"name": served.building_name}, headers=served.admin_headers)
    assert taken.status_code == 409
    assert page.locator("#create-error").text_content() == taken.json()["detail"]
    assert_clean(page, "signed in: the building list, a name taken")
    shots(page, "buildings-phone")
    # A reload keeps the session (sessionStorage), and reopens the building named in the hash.
    open_building(page, served.building_name)
    assert f"#building={served.building_id}" in page.url
    page.reload()
    page.wait_for_selector("#building:not([hidden])")
    assert page.locator("#building-title").text_content() == served.building_name
    page.get_by_role("button", name="Sign out").click()
    page.locator("#sign-in").wait_for()
    kept = stored_tokens(page)
    assert kept["session"] is None and kept["local"] == 0 and "#building" not in kept["url"]
    assert page.locator("#building").is_hidden() and page.locator("#buildings").is_hidden()
    assert page.evaluate("() => document.activeElement.id") == "token"


def test_keyboard_only_sign_in_open_and_train(served, new_page, shots):
    page = open_page(new_page, served, "desktop")
    shots(page, "sign-in-desktop")
    focus_control(page, "Admin token")
    page.keyboard.type(ADMIN_TOKEN)
    page.keyboard.press("Enter")
    page.get_by_role("button", name=f"Open {served.building_name}").wait_for()
    focus_control(page, f"Open {served.building_name}")
    page.keyboard.press("Enter")
    page.wait_for_selector("#building:not([hidden])")
    assert focused_name(page) == served.building_name  # the building's heading takes the focus
    # The section links take the keyboard to the training, then Tab to its button.
    focus_control(page, "Train")
    assert page.evaluate("() => document.activeElement.tagName") == "A"
    page.keyboard.press("Enter")
    focus_control(page, "Train the map")
    version_before = httpx.get(f"{served.url}/v1/buildings/{served.building_id}", headers=served.admin_headers).json()[
        "index"
    ]["version"]
    page.keyboard.press("Space")
    page.wait_for_function("() => document.getElementById('train-message').textContent.startsWith('Training done')")
    assert page.locator("#train-progress").evaluate("bar => bar.value === bar.max")
    assert f"version {version_before + 1}" in page.locator("#train-message").text_content()
    assert focused_name(page) == "Train the map"  # the button kept the focus through the training
    assert page.locator("#train-error").text_content() == ""


def focus_back(page: Any, name: str, max_tabs: int = 60) -> None:
    """Press Shift+Tab until the focused element's accessible name contains ``name``."""
    for _ in range(max_tabs):
        page.keyboard.press("Shift+Tab")
        if name.casefold() in focused_name(page).casefold():
            return
    raise AssertionError(f"no control named {name!r} within {max_tabs} Shift+Tabs")


def choose_files_by_keyboard(page: Any, paths: list[str]) -> None:
    """Space on the focused file input opens the file chooser, which gets ``paths``."""
    with page.expect_file_chooser() as chooser:
        page.keyboard.press("Space")
    chooser.value.set_files(paths)


def test_keyboard_only_mapping_a_new_building(served, new_page, tmp_path):
    """Create a building, type its graph, upload photos of two places and train, with the
    keyboard alone (the file chooser opened with Space)."""
    page = open_page(new_page, served, "desktop")
    # A listener from the start turns Playwright's file-chooser interception on before any key
    # opens one (set up only by expect_file_chooser, it sometimes came after the dialog).
    page.on("filechooser", lambda chooser: None)
    focus_control(page, "Admin token")
    page.keyboard.type(ADMIN_TOKEN)
    page.keyboard.press("Enter")
    page.get_by_role("button", name="Create building").wait_for()
    focus_control(page, "Building's name")
    page.keyboard.type("Keyboard Hall")
    page.keyboard.press("Enter")
    page.wait_for_selector("#building:not([hidden])")
    assert focused_name(page) == "Keyboard Hall"
    for i, (tag, name) in enumerate([("hall", "Hall"), ("lift", "Lift")]):
        focus_control(page, "Add a place")
        page.keyboard.press("Enter")
        assert focused_name(page) == f"Place {i + 1} tag"  # the new row takes the focus
        page.keyboard.type(tag)
        page.keyboard.press("Tab")
        page.keyboard.type(name)
    focus_control(page, "Add an edge")
    page.keyboard.press("Space")
    for value in ("hall", "lift", "9"):
        page.keyboard.type(value)
        page.keyboard.press("Tab")
    focus_control(page, "Save the graph")
    page.keyboard.press("Enter")
    page.wait_for_function("() => document.getElementById('graph-message').textContent.startsWith('Graph saved')")
    for tag, seed in (("hall", 720), ("lift", 721)):
        if tag == "hall":
            focus_control(page, "Place the photos show")
        else:  # back from the upload button to the place, and on to the next one
            focus_back(page, "Place the photos show")
            page.keyboard.press("ArrowDown")
        assert page.locator("#photo-place").input_value() == tag
        focus_control(page, "Or choose photo files")
        choose_files_by_keyboard(page, write_photos(tmp_path / tag, tag, seed, 3))
        focus_control(page, "Upload the photos")
        page.keyboard.press("Enter")
        page.wait_for_function(
            "tag => document.getElementById('upload-message').textContent.startsWith('3 photos stored at ' + tag)",
            arg=tag,
        )
    focus_control(page, "Train the map")
    page.keyboard.press("Enter")
    page.wait_for_function("() => document.getElementById('train-message').textContent.startsWith('Training done')")
    assert "ready, version 1, with 6 photos" in page.locator("#train-message").text_content()


def test_the_mapper_flow_from_a_new_building_to_a_localized_photo(served, new_page, shots, tmp_path):
    page = open_page(new_page, served, "desktop")
    sign_in(page)
    assert_clean(page, "signed in")
    page.get_by_label("Building's name").fill("Annex")
    page.get_by_role("button", name="Create building").click()
    page.wait_for_selector("#building:not([hidden])")
    assert page.locator("#building-title").text_content() == "Annex"
    building_id = int(page.url.rsplit("=", 1)[1])
    assert_clean(page, "a new building open")

    # The graph: two places and an edge, typed into the tables.
    for i, (tag, name, x, y) in enumerate([("lobby", "Main lobby", "0", "0"), ("desk", "Front desk", "6", "8")]):
        page.get_by_role("button", name="Add a place").click()
        page.get_by_label(f"Place {i + 1} tag").fill(tag)
        page.get_by_label(f"Place {i + 1} name").fill(name)
        page.get_by_label(f"Place {i + 1} floor").fill("0")
        page.get_by_label(f"Place {i + 1} x in metres").fill(x)
        page.get_by_label(f"Place {i + 1} y in metres").fill(y)
    page.get_by_role("button", name="Add an edge").click()
    page.get_by_label("Edge 1 from (a tag)").fill("lobby")
    page.get_by_label("Edge 1 to (a tag)").fill("desk")
    page.get_by_label("Edge 1 steps").fill("14")
    page.get_by_role("button", name="Save the graph").click()
    page.wait_for_function("() => document.getElementById('graph-message').textContent.startsWith('Graph saved')")
    graph = httpx.get(f"{served.url}/v1/buildings/{building_id}/graph", headers=served.admin_headers).json()
    assert [(n["tag"], n["name"], n["floor"], n["x"], n["y"]) for n in graph["nodes"]] == [
        ("lobby", "Main lobby", 0, 0.0, 0.0),
        ("desk", "Front desk", 0, 6.0, 8.0),
    ]
    assert [(e["from"], e["to"], e["steps"], e["via"]) for e in graph["edges"]] == [("lobby", "desk", 14, "walk")]
    assert page.locator("#drawing-places circle").count() == 2 and page.locator("#drawing-edges line").count() == 1
    assert_clean(page, "the graph table")
    shots(page.locator("#graph-section"), "graph-desktop")

    # Photos of both places, chosen as files; each place's count in the table.
    for tag, seed in NEW_PLACE_SEEDS.items():
        page.get_by_label("Place the photos show").select_option(tag)
        page.get_by_label("Or choose photo files").set_input_files(write_photos(tmp_path / tag, tag, seed, 4))
        page.get_by_role("button", name="Upload the photos").click()
        page.wait_for_function(
            "tag => document.getElementById('upload-message').textContent.startsWith('4 photos stored at ' + tag)",
            arg=tag,
        )
        assert page.locator("#upload-progress").evaluate("bar => bar.value === bar.max")
    page.wait_for_function(
        "() => Array.from(document.querySelectorAll('#coverage-rows tr td:first-of-type')).map(td => td.textContent).join() === '4,4'"
    )

    # Train: the progress bar reaches its end, the index is ready, and the coverage report advises.
    page.get_by_role("button", name="Train the map").click()
    page.wait_for_function("() => document.getElementById('train-message').textContent.startsWith('Training done')")
    assert page.locator("#train-progress").evaluate("bar => bar.value === bar.max")
    assert "ready, version 1, with 8 photos" in page.locator("#train-message").text_content()
    assert "ready, version 1" in page.locator("#building-facts").text_content()
    page.wait_for_function(
        "() => document.getElementById('coverage-note').textContent.startsWith('Coverage of index version 1')"
    )
    report = httpx.get(f"{served.url}/v1/buildings/{building_id}/coverage", headers=served.admin_headers).json()
    advice = page.locator("#coverage-rows td[data-label='Advice']").all_text_contents()
    by_tag = {p["tag"]: " ".join(p["flags"]) or "No advice: its photos are enough." for p in report["places"]}
    assert advice == [by_tag["lobby"], by_tag["desk"]]
    assert any("add at least" in a for a in advice), advice  # 4 photos a place: the report asks for more
    link = page.get_by_role("link", name=f"/app/?building={building_id}")
    assert link.get_attribute("href") == f"{served.url}/app/?building={building_id}"
    # The QR code beside it holds the same link (read back by OpenCV's QR decoder).
    qr = page.get_by_role("img", name=f"QR code of {served.url}/app/?building={building_id}")
    decoded, _, _ = cv2.QRCodeDetector().detectAndDecode(
        cv2.imdecode(np.frombuffer(qr.screenshot(), np.uint8), cv2.IMREAD_GRAYSCALE)
    )
    assert decoded == f"{served.url}/app/?building={building_id}"
    assert_clean(page, "training done")
    shots(page, "trained-desktop")
    page.evaluate("() => window.scrollTo(0, 0)")
    shots(page, "building-desktop")
    shots(page.locator("#places-section"), "coverage-desktop")

    # From the phone's side: a new photo of the desk, sent from the page's origin without a token.
    photo = scenes.encode_jpeg(scenes.view(scenes.place_texture(NEW_PLACE_SEEDS["desk"]), 31337)[0])
    answer = page.evaluate(
        """async ([id, data]) => {
            const bytes = Uint8Array.from(atob(data), (c) => c.charCodeAt(0));
            const form = new FormData();
            form.append('image', new Blob([bytes], {type: 'image/jpeg'}), 'desk.jpg');
            const response = await fetch(`/v1/buildings/${id}/localize`, {method: 'POST', body: form});
            return {status: response.status, body: await response.json()};
        }""",
        [building_id, base64.b64encode(photo).decode()],
    )
    assert answer["status"] == 200, answer
    assert answer["body"]["status"] == "localized" and answer["body"]["tag"] == "desk", answer["body"]

    # The printed link opens the phone page on the building: its camera's view is the lobby.
    visitor = new_page("phone")
    visitor.on("pageerror", lambda error: PAGE_ERRORS.append(str(error)))
    visitor.goto(link.get_attribute("href"))
    visitor.locator("#home").wait_for(state="visible")
    with visitor.expect_response(lambda r: r.url.endswith(f"/v1/buildings/{building_id}/localize")) as sent:
        visitor.get_by_role("button", name="Where am I?").click()
    assert sent.value.status == 200 and sent.value.json()["tag"] == "lobby", sent.value.json()
    visitor.wait_for_function("() => window.__spoken.some((s) => s.startsWith('You are at Main lobby.'))")

    # The same building on a phone's screen.
    phone = open_page(new_page, served, "phone")
    sign_in(phone)
    open_building(phone, "Annex")
    shots(phone, "building-phone")
    phone.locator("#graph-section").scroll_into_view_if_needed()
    shots(phone, "graph-phone")
    phone.locator("#link-section").scroll_into_view_if_needed()
    shots(phone, "link-phone")
    assert_clean(phone, "a building on a phone")


def test_the_qr_code_reads_back_at_every_size_it_draws(served, new_page):
    """Texts of 1 to 200 bytes take QR versions 1 to 10 (7 and up carry version bits):
    OpenCV's decoder reads each drawing back to its text; a longer text draws nothing."""
    page = open_page(new_page, served, "desktop")
    texts = [f"{served.url}/app/?building={served.building_id}", "a", "x" * 60, "y" * 150, "z" * 200]
    for text in texts:
        page.evaluate(
            """async (text) => {
                const { drawQr } = await import('/map/qr.js');
                const box = document.createElement('div');
                box.className = 'qr';
                box.id = 'qr-under-test';
                document.body.prepend(box);
                drawQr(box, text);
            }""",
            text,
        )
        image = page.locator("#qr-under-test svg").screenshot()
        decoded, _, _ = cv2.QRCodeDetector().detectAndDecode(cv2.imdecode(np.frombuffer(image, np.uint8), 0))
        assert decoded == text, (len(text), decoded)
        page.evaluate("() => document.getElementById('qr-under-test').remove()")
    drawn = page.evaluate(
        """async () => {
            const { drawQr } = await import('/map/qr.js');
            const box = document.createElement('div');
            drawQr(box, 'w'.repeat(300));
            return box.childElementCount;
        }"""
    )
    assert drawn == 0


@pytest.mark.parametrize("size", ["phone", "desktop"])
def test_every_control_is_a_target_of_44_pixels_or_more(served, new_page, size):
    page = open_page(new_page, served, size)
    sign_in(page)
    open_building(page, served.building_name)
    small = page.evaluate(
        """() => Array.from(document.querySelectorAll('button, input, select, a[href]'))
            .filter((el) => el.getClientRects().length > 0)
            .map((el) => ({el, box: el.getBoundingClientRect()}))
            .filter(({box}) => box.width < 44 || box.height < 44)
            .map(({el, box}) => `${el.tagName} ${el.id || el.getAttribute('aria-label') || el.textContent}: `
                + `${Math.round(box.width)}x${Math.round(box.height)}`)"""
    )
    assert small == []


def test_a_graph_file_fills_the_tables_and_the_services_422_is_shown_as_it_is(served, new_page, tmp_path):
    page = open_page(new_page, served, "desktop")
    sign_in(page)
    open_building(page, served.building_name)
    not_json = tmp_path / "graph.json"
    not_json.write_text("nodes: place-0")
    page.get_by_label("Load a graph file (JSON)").set_input_files(str(not_json))
    page.wait_for_function(
        "() => document.getElementById('graph-error').textContent.startsWith('graph.json is not JSON')"
    )
    # The stored graph plus an edge to a place it does not have, loaded from a file.
    graph = httpx.get(f"{served.url}/v1/buildings/{served.building_id}/graph", headers=served.admin_headers).json()
    body = {"nodes": graph["nodes"], "edges": [*graph["edges"], {"from": "place-0", "to": "attic", "steps": 3}]}
    graph_file = tmp_path / "tower.json"
    graph_file.write_text(json.dumps(body))
    page.get_by_label("Load a graph file (JSON)").set_input_files(str(graph_file))
    page.wait_for_function("() => document.getElementById('graph-message').textContent.startsWith('tower.json loaded')")
    rows = page.locator("#edge-rows tr").count()
    assert rows == len(body["edges"])
    assert page.get_by_label(f"Edge {rows} to (a tag)").input_value() == "attic"
    page.get_by_role("button", name="Save the graph").click()
    error = page.locator("#graph-error")
    page.wait_for_function("() => document.getElementById('graph-error').textContent !== ''")
    expected = httpx.put(
        f"{served.url}/v1/buildings/{served.building_id}/graph", json=body, headers=served.admin_headers
    )
    assert expected.status_code == 422
    assert error.text_content() == expected.json()["detail"]
    assert "attic" in error.text_content()
    assert_clean(page, "a refused graph")
    # Removing the row and saving again stores the graph as it was.
    page.get_by_role("button", name=f"Remove edge {rows}").click()
    page.get_by_role("button", name="Save the graph").click()
    page.wait_for_function("() => document.getElementById('graph-message').textContent.startsWith('Graph saved')")


def test_refused_files_are_named_with_the_services_reasons_and_duplicates_are_listed(served, new_page, shots, tmp_path):
    page = open_page(new_page, served, "phone")
    sign_in(page)
    open_building(page, served.building_name)
    good = write_photos(tmp_path, "place-1-new", 101, 1, first_view=40)[0]
    text = tmp_path / "notes.jpg"
    text.write_text("these are notes, not a photo")
    truncated = tmp_path / "cut.jpg"
    truncated.write_bytes(Path(good).read_bytes()[:2000])
    page.get_by_label("Place the photos show").select_option("place-1")
    page.get_by_label("Or choose photo files").set_input_files([good, str(text), str(truncated)])
    page.get_by_role("button", name="Upload the photos").click()
    page.wait_for_function("() => document.getElementById('upload-message').textContent.startsWith('1 photo stored')")
    # The same good file again: a duplicate, named.
    page.get_by_label("Or choose photo files").set_input_files([good])
    page.get_by_role("button", name="Upload the photos").click()
    page.wait_for_function("() => document.getElementById('upload-message').textContent.includes('1 duplicate')")
    duplicates = page.locator("#duplicate-list li").all_text_contents()
    assert len(duplicates) == 1 and duplicates[0].startswith("place-1-new-40.jpg: the same bytes are already stored")

    # The service's reasons, word for word: each refused file sent alone by httpx.
    page.get_by_label("Or choose photo files").set_input_files([str(text), str(truncated)])
    page.get_by_role("button", name="Upload the photos").click()
    page.wait_for_function("() => document.getElementById('upload-message').textContent.includes('2 refused')")
    expected = []
    for path in (text, truncated):
        response = httpx.post(
            f"{served.url}/v1/buildings/{served.building_id}/images",
            files=[("files", (path.name, path.read_bytes(), "image/jpeg"))],
            data={"tag": "place-1"},
            headers=served.admin_headers,
        )
        assert response.status_code == 422, response.text
        expected.append(response.json()["detail"])
    assert page.locator("#rejected-list li").all_text_contents() == expected
    assert expected[0].startswith("notes.jpg: ") and expected[1].startswith("cut.jpg: ")
    assert_clean(page, "upload results with refused files")
    page.locator("#upload-results").scroll_into_view_if_needed()
    shots(page, "upload-refused-phone")


def test_a_burst_from_the_camera_is_uploaded_at_the_chosen_place(served, new_page):
    page = open_page(new_page, served, "phone")
    sign_in(page)
    open_building(page, served.building_name)
    count = len(
        httpx.get(
            f"{served.url}/v1/buildings/{served.building_id}/images?tag=place-0", headers=served.admin_headers
        ).json()["images"]
    )
    # The fake camera shows place-0.
    page.get_by_label("Place the photos show").select_option("place-0")
    page.get_by_role("button", name="Start the camera").click()
    # The preview shows the fake camera's frames, and the focus moves on to the burst button.
    page.wait_for_function(
        "() => document.getElementById('camera-view').videoWidth > 0 && document.activeElement.id === 'take-burst'"
    )
    page.get_by_role("button", name="Take a burst of 5 photos").click()
    page.wait_for_function("() => document.querySelectorAll('#pending-list img').length === 5")
    assert_clean(page, "a burst waiting for upload")
    page.get_by_role("button", name="Upload the photos").click()
    page.wait_for_function(
        "() => /^[1-5] photos? stored at place-0/.test(document.getElementById('upload-message').textContent)"
    )
    images = httpx.get(
        f"{served.url}/v1/buildings/{served.building_id}/images?tag=place-0", headers=served.admin_headers
    ).json()["images"]
    # The fake camera plays one still frame: the burst's five JPEGs may be byte-identical duplicates.
    assert len(images) > count
    assert (images[-1]["width"], images[-1]["height"]) == (640, 480)
    page.get_by_role("button", name="Stop the camera").click()
    assert page.locator("#camera-view").is_hidden()


def test_a_denied_camera_offers_choosing_files(served, new_page):
    page = open_page(new_page, served, "phone", camera=False)
    sign_in(page)
    open_building(page, served.building_name)
    page.get_by_role("button", name="Start the camera").click()
    page.wait_for_function("() => document.getElementById('camera-error').textContent !== ''")
    message = page.locator("#camera-error").text_content()
    assert message.startswith("The camera is not available") and message.endswith("Choose photo files instead."), (
        message
    )
    assert page.evaluate("() => document.activeElement.id") == "photo-files"
    assert page.locator("#take-burst").is_disabled()
    assert_clean(page, "the camera denied")


def test_a_walk_video_is_proposed_marked_and_confirmed(served, new_page, shots, tmp_path):
    from tests.api.test_walks import write_video

    # Views of place-0, then of place-1: two known places, so an edge between them is proposed.
    frames = [scenes.view(scenes.place_texture(100), 900 + i)[0] for i in range(4)]
    frames += [scenes.view(scenes.place_texture(101), 950 + i)[0] for i in range(4)]
    video = write_video(tmp_path / "walk.avi", frames, fps=2.0)
    page = open_page(new_page, served, "desktop")
    sign_in(page)
    open_building(page, served.building_name)
    page.get_by_label("Walk video (MP4").set_input_files(str(video))
    page.get_by_label("Steps counted on the walk (optional)").fill("12")
    page.get_by_role("button", name="Upload the walk").click()
    page.locator("#proposal").wait_for()
    assert page.locator("#walk-upload-progress").evaluate("bar => bar.value === bar.max")
    assert page.locator("#walk-job-progress").evaluate("bar => bar.value === bar.max")
    walks = httpx.get(f"{served.url}/v1/buildings/{served.building_id}/walks", headers=served.admin_headers).json()
    walk = [w for w in walks["walks"] if w["state"] == "proposed"][-1]
    segments = walk["proposal"]["segments"]
    assert page.locator("#segment-list > li").count() == len(segments)
    assert page.locator("#edge-list > li[data-edge]").count() == len(walk["proposed_edges"])
    unsure = [e for e in walk["proposed_edges"] if e["unsure"]]
    assert page.locator("#edge-list > li.unsure").count() == len(unsure)
    lost = walk["path"]["unsure"]
    doubtful = [s for s in segments if not s["matched"] or any(a < s["end_s"] and b > s["start_s"] for a, b in lost)]
    assert page.locator("#segment-list > li.unsure").count() == len(doubtful)
    assert_clean(page, "a walk's proposal")
    shots(page.locator("#walk-section"), "walk-proposal-desktop")
    # A proposal waits on the server: after a reload it is listed, to review again.
    page.reload()
    page.get_by_role("button", name=f"Review {walk['name']}").click()
    page.locator("#proposal").wait_for()
    assert page.locator("#segment-list > li").count() == len(segments)
    page.get_by_role("button", name="Confirm the walk").click()
    page.wait_for_function("() => document.getElementById('walk-message').textContent.startsWith('Confirmed')")
    assert page.locator("#confirm-error").text_content() == ""
    stored = httpx.get(
        f"{served.url}/v1/buildings/{served.building_id}/walks/{walk['id']}", headers=served.admin_headers
    )
    assert stored.json()["state"] == "stored"
