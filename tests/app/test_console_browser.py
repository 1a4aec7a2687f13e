"""The console page in Debian's chromium (headless, software WebGL), driven by Playwright.

Opens the console, changes a Table I cell and a membership-function slider, and
checks that the server's rule base changed and that the live spreads are the new
rule base's output (recomputed here from the snapshot's own distances and speeds);
a refused edit shows a message and changes nothing. The screenshot is kept in
``artifacts/console.png``.
"""

from __future__ import annotations

import shutil
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import httpx
import numpy as np
import pytest
from conftest import chromium_path
from live import ServerThread, free_port, poll_until

from app.console.settings import Settings
from core.fuzzy import RuleBase, SpreadModel

CHROMIUM = chromium_path()
ARTIFACTS = Path(__file__).resolve().parents[2] / "artifacts"
CHROMIUM_ARGS = [
    "--headless=new",
    "--no-sandbox",
    "--disable-gpu",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]

pytestmark = [
    pytest.mark.browser,
    pytest.mark.server,
    pytest.mark.skipif(shutil.which(CHROMIUM) is None, reason="needs Debian's chromium"),
]
playwright_sync = pytest.importorskip("playwright.sync_api")


# Every API client a test opens, closed after the test even when it fails (an
# unclosed client's socket would otherwise surface as a ResourceWarning in a later test).
_clients: list[httpx.Client] = []


def _api(base_url: str) -> httpx.Client:
    client = httpx.Client(base_url=base_url, timeout=10.0)
    _clients.append(client)
    return client


@pytest.fixture(autouse=True)
def _close_clients() -> Iterator[None]:
    yield
    while _clients:
        _clients.pop().close()


@pytest.fixture(scope="module")
def console() -> Iterator[ServerThread]:
    """One console with the 3D view on the corridor scene, shared by the tests here."""
    settings = Settings(port=free_port(), viser_port=free_port(), scene="corridor")
    with ServerThread(settings) as srv:
        yield srv


@pytest.fixture(scope="module")
def base_url(console: ServerThread) -> str:
    return console.url


def launch(p: Any) -> Any:
    return p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS, headless=True)


@pytest.fixture(scope="module")
def _shared_chromium() -> Iterator[Any]:
    """One chromium for the tests here (launching it is seconds on a loaded machine)."""
    with playwright_sync.sync_playwright() as p:
        browser = launch(p)
        yield browser
        browser.close()


class Pages:
    """A test's pages in the shared chromium, each in its own fresh context (no cookies,
    storage or cache from another page or test, as ``Browser.new_page`` gives), all
    closed when the test's ``with`` block ends or the test does."""

    def __init__(self, browser: Any) -> None:
        self._browser = browser
        self._pages: list[Any] = []

    def new_page(self, **kwargs: Any) -> Any:
        page = self._browser.new_page(**kwargs)
        self._pages.append(page)
        return page

    def close(self) -> None:
        while self._pages:
            page = self._pages.pop()
            if not page.is_closed():
                page.close()

    def __enter__(self) -> Pages:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@pytest.fixture
def chromium(_shared_chromium: Any) -> Iterator[Pages]:
    pages = Pages(_shared_chromium)
    try:
        yield pages
    finally:
        pages.close()


def loopback_only(page: Any) -> list[str]:
    """Abort every request that leaves 127.0.0.1 (a lab without internet); returns them."""
    blocked: list[str] = []

    def route(r: Any) -> None:
        host = urlsplit(r.request.url).hostname
        if r.request.url.startswith(("data:", "blob:")) or host == "127.0.0.1":
            r.continue_()
        else:
            blocked.append(r.request.url)
            r.abort()

    page.route("**/*", route)
    return blocked


def spreads_match(snapshot: dict[str, Any], rules: dict[str, Any]) -> bool:
    """True when the snapshot's spreads are ``rules``' output at its distances and speeds."""
    model = SpreadModel(RuleBase.from_dict(rules), backend="numpy")
    comps = snapshot["components"]
    d = np.array([c["distance"] for c in comps])
    v = np.abs(np.array([c["velocity"] for c in comps]))
    got = np.array([c["spread"] for c in comps])
    return bool(np.allclose(model.spread(d, v), got, rtol=0.0, atol=1e-9))


def wait_for(pred: Any, timeout_s: float = 30.0) -> Any:
    return poll_until(pred, timeout_s)


def test_console_edits_reach_the_loop(base_url: str, chromium: Pages) -> None:
    api = _api(base_url)
    table1 = api.get("/api/rules").json()
    assert table1 == RuleBase.default().to_dict()
    ARTIFACTS.mkdir(exist_ok=True)
    with chromium as browser:
        page = browser.new_page(viewport={"width": 1280, "height": 800})
        errors: list[str] = []
        page.on("pageerror", lambda e: errors.append(str(e)))
        # The edits first, without the 3D view (as the other page tests): its software
        # renderer takes the two cores, and each edit then waits tens of seconds for one.
        page.route("**/viser/**", lambda route: route.abort())
        page.goto(base_url + "/")
        page.wait_for_function(
            "document.getElementById('status').dataset.status === 'running'", timeout=20_000
        )
        page.wait_for_selector("#rule-table select", timeout=20_000)

        # 1. A Table I cell: (distance very_low, velocity low) to the largest output term.
        terms = table1["spread"]["terms"]
        biggest = max(terms, key=lambda t: terms[t]["mean"])
        assert table1["rules"]["very_low"]["low"] != biggest
        page.select_option('select[data-d="very_low"][data-v="low"]', biggest)
        rules = wait_for(
            lambda: (r := api.get("/api/rules").json())["rules"]["very_low"]["low"] == biggest and r
        )
        assert rules, "the cell edit did not reach the server"
        expected = dict(
            table1,
            rules={**table1["rules"], "very_low": dict(table1["rules"]["very_low"], low=biggest)},
        )
        assert rules == expected  # exactly one cell changed

        # 2. A membership slider: the mean of the output term most cells use.
        used = [t for row in rules["rules"].values() for t in row.values()]
        term = max(set(used), key=used.count)
        old_mean = rules["spread"]["terms"][term]["mean"]
        slider = page.locator(f'input[data-var="spread"][data-term="{term}"][data-key="mean"]')
        new_mean = round(old_mean + 0.006, 6)
        slider.fill(str(new_mean))
        rules2 = wait_for(
            lambda: (
                (r := api.get("/api/rules").json())["spread"]["terms"][term]["mean"] != old_mean
                and r
            )
        )
        assert rules2, "the slider edit did not reach the server"
        assert abs(rules2["spread"]["terms"][term]["mean"] - new_mean) < 2e-4

        # The live spreads are the new system's output, not Table I's.
        snap = wait_for(
            lambda: (s := api.get("/api/state").json()) and spreads_match(s, rules2) and s
        )
        assert snap, "live spreads do not follow the edited rule base"
        assert not spreads_match(snap, table1)

        # 3. A refused edit (range min above max): a visible message, nothing changed.
        version = api.get("/api/state").json()["rules_version"]
        page.locator('input[data-var="distance"][data-key="min"]').fill("0.15")
        # The message box may still show the previous action's text: wait for the refusal.
        page.wait_for_function(
            "document.getElementById('message').textContent.includes('Refused')",
            timeout=30_000,
        )
        assert "Refused" in page.inner_text("#message")
        assert api.get("/api/rules").json() == rules2
        assert api.get("/api/state").json()["rules_version"] == version

        # The 3D view is live through the same origin: viser's client drew a canvas. The
        # page reloaded with it shows the edited rule base (the server's).
        page.unroute("**/viser/**")
        page.reload()
        page.wait_for_function(
            "document.getElementById('status').dataset.status === 'running'", timeout=60_000
        )
        page.wait_for_function(
            '(v) => document.querySelector(\'select[data-d="very_low"][data-v="low"]\')'
            "?.value === v",
            arg=biggest,
            timeout=30_000,
        )
        frame = page.frame_locator("#viser")
        frame.locator("canvas").first.wait_for(timeout=60_000)
        time.sleep(2.0)  # let the software renderer draw a few frames for the picture
        page.screenshot(path=str(ARTIFACTS / "console.png"))
        browser.close()
    assert errors == []
    api.post("/api/rules/reset")
    api.close()


def _start(port: int) -> ServerThread:
    return ServerThread(Settings(port=port, viser=False, scene="demo")).start()


def test_pages_share_one_state_and_reconnect_after_a_restart(chromium: Pages) -> None:
    port = free_port()
    srv = _start(port)
    url = f"http://127.0.0.1:{port}/"
    cell = 'select[data-d="high"][data-v="high"]'
    try:
        with chromium as browser:
            pages = [browser.new_page(viewport={"width": 1000, "height": 700}) for _ in range(2)]
            for page in pages:
                page.route("**/viser/**", lambda route: route.abort())  # no 3D view needed
                page.goto(url)
                page.wait_for_selector(cell, timeout=30_000)
            a, b = pages
            # An edit in one page shows in the other (and in the API).
            a.select_option(cell, "low")
            b.wait_for_function(f"document.querySelector('{cell}').value === 'low'", timeout=30_000)
            assert httpx.get(url + "api/rules").json()["rules"]["high"]["high"] == "low"
            # An edit through the API shows in both pages.
            httpx.put(url + "api/method", json={"method": "static"})
            for page in pages:
                page.wait_for_function(
                    "document.getElementById('method-static').checked", timeout=30_000
                )
            # The server goes away: the pages say so, then reconnect by themselves.
            srv.stop()
            for page in pages:
                page.wait_for_function(
                    "document.getElementById('status').dataset.status === 'offline'",
                    timeout=30_000,
                )
            srv = _start(port)
            for page in pages:
                page.wait_for_function(
                    "document.getElementById('status').dataset.status === 'running'",
                    timeout=30_000,
                )
                # A fresh server runs Table I again, and the page shows the server's table.
                page.wait_for_function(
                    f"document.querySelector('{cell}').value === 'high'", timeout=30_000
                )
            browser.close()
    finally:
        srv.stop()


def test_api_docs_render_without_the_internet(base_url: str, chromium: Pages) -> None:
    with chromium as browser:
        page = browser.new_page()
        blocked = loopback_only(page)
        errors: list[str] = []
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.goto(base_url + "/docs")
        # Swagger UI drew the API's title and its operations from /openapi.json.
        page.wait_for_selector(".swagger-ui .info .title", timeout=30_000)
        assert "fuzzyforce console" in page.inner_text(".swagger-ui .info .title")
        page.wait_for_selector(".opblock-summary-path", timeout=30_000)
        assert "/api/rules" in page.inner_text(".swagger-ui")
        page.goto(base_url + "/redoc")
        page.wait_for_selector("h1", timeout=30_000)
        assert "fuzzyforce console" in page.inner_text("h1")
        page.get_by_text("/api/rules", exact=False).first.wait_for(timeout=30_000)
        browser.close()
    # ReDoc's side menu always tries its maker's logo from their CDN and hides the
    # image when it fails; that is the only request allowed to leave the machine.
    assert [u for u in blocked if not u.endswith("/redoc/logo-mini.svg")] == []
    assert errors == []


def test_area_labels_sit_at_their_markers(console: ServerThread) -> None:
    """Each area label is its marker's child, a couple of centimetres above it."""
    from app.console.scene3d import LABEL_OFFSET_M

    app = console.server.config.app if console.server is not None else None
    scene3d = app.state.scene3d
    handles = scene3d.server.scene._handle_from_node_name
    areas = scene3d.scene.task["areas"]
    assert set(areas) >= {"A", "B", "C", "D", "E"}
    for name, p in areas.items():
        marker = handles[f"/task/areas/{name}"]
        label = handles[f"/task/areas/{name}/label"]
        assert np.allclose(marker.position, p)
        # World position of the label = marker's + label's (no rotation on the marker).
        assert np.allclose(marker.wxyz, (1.0, 0.0, 0.0, 0.0))
        world = np.asarray(marker.position) + np.asarray(label.position)
        assert np.linalg.norm(world - np.asarray(p)) <= 0.03
        assert np.allclose(label.position, LABEL_OFFSET_M)


def _scene_nodes(scene3d: Any) -> set[str]:
    """The scene-dependent nodes of the 3D view (viser's registry of live nodes)."""
    names = set(scene3d.server.scene._handle_from_node_name)
    return {n for n in names if n.startswith(("/obstacles/", "/task/", "/gizmos/"))}


def _expected_nodes(scene: dict[str, Any], gizmos: bool) -> set[str]:
    """The nodes a view of ``scene`` draws: per obstacle its frame, mesh and field shell
    (and gizmo while obstacles can be moved); the task's centre line and area markers."""
    names: set[str] = set()
    for o in scene.get("obstacles", []):
        names |= {f"/obstacles/{o['name']}", f"/obstacles/{o['name']}/mesh"}
        names.add(f"/obstacles/{o['name']}/field")
        if gizmos:
            names.add(f"/gizmos/{o['name']}")
    task = scene.get("task") or {}
    if task.get("centerline") is not None and len(task["centerline"]) >= 2:
        names.add("/task/centerline")
    if task.get("areas"):
        names.add("/task/areas")
        for a in task["areas"]:
            names |= {f"/task/areas/{a}", f"/task/areas/{a}/label"}
    return names


def test_a_scene_swap_redraws_every_part_of_the_view(console: ServerThread) -> None:
    """After a scene is swapped in (the API here), the view holds the new scene's
    obstacles, field shells, gizmos and task markers and nothing of the old one; swapped
    back, it holds the first scene's parts again, each once, the labels at their markers."""
    from app.console.scene3d import LABEL_OFFSET_M

    api = _api(console.url)
    app = console.server.config.app if console.server is not None else None
    scene3d = app.state.scene3d
    handles = scene3d.server.scene._handle_from_node_name

    def differs(scene: dict[str, Any], gizmos: bool = False) -> set[str]:
        """The nodes drawn but not wanted and wanted but not drawn, once the view followed."""
        want = _expected_nodes(scene, gizmos)
        wait_for(lambda: _scene_nodes(scene3d) == want)
        return _scene_nodes(scene3d) ^ want

    corridor = api.get("/api/scene").json()
    assert corridor["name"] == "corridor" and corridor["task"]["areas"]
    assert not (diff := differs(corridor)), f"the corridor's view: {sorted(diff)}"
    first = {n: h for n, h in handles.items() if n in _scene_nodes(scene3d)}
    scene3d.set_editing(True)
    try:
        for name in ("demo", "empty"):
            assert api.put(f"/api/scene/builtin/{name}").status_code == 200
            scene = api.get("/api/scene").json()
            assert not (diff := differs(scene, gizmos=True)), f"the {name} view: {sorted(diff)}"
            assert len(scene3d._shells) == len(scene["obstacles"])
            assert not any(h._impl.removed for h in scene3d._shells)
    finally:
        scene3d.set_editing(False)
        assert api.put("/api/scene/builtin/corridor").status_code == 200
    assert not (diff := differs(corridor)), f"the corridor's view again: {sorted(diff)}"
    again = {n: h for n, h in handles.items() if n in _scene_nodes(scene3d)}
    assert set(again) == set(first)
    # Drawn anew (the first scene's handles went with it), not left over.
    assert all(again[n] is not first[n] for n in first)
    assert len(scene3d._shells) == len(corridor["obstacles"])
    for name, p in corridor["task"]["areas"].items():
        assert np.allclose(handles[f"/task/areas/{name}"].position, p)
        assert np.allclose(handles[f"/task/areas/{name}/label"].position, LABEL_OFFSET_M)


def _open(browser: Pages, base_url: str, viser: bool = False) -> tuple[Any, Any, list[str]]:
    """A page on the console, its status running and its rule table drawn."""
    page = browser.new_page(viewport={"width": 1280, "height": 900})
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    if not viser:
        page.route("**/viser/**", lambda route: route.abort())
    page.goto(base_url + "/")
    page.wait_for_function(
        "document.getElementById('status').dataset.status === 'running'", timeout=30_000
    )
    page.wait_for_selector("#rule-table select", timeout=30_000)
    return browser, page, errors


def _points(page: Any) -> list[dict[str, Any]]:
    raw = page.get_attribute("#surface", "data-points")
    return [] if not raw else list(__import__("json").loads(raw))


def test_operating_points_follow_the_simulated_hand(base_url: str, chromium: Pages) -> None:
    """The Fig. 9 surface marks each component axis's (distance, speed) from the loop's
    snapshot; as the scripted hand moves the arm, the marks move; the viewer shows the
    firing strengths behind the same inputs."""
    api = _api(base_url)
    with chromium as browser:
        _, page, errors = _open(browser, base_url)
        page.wait_for_function(
            "(document.getElementById('surface').dataset.points || '').length > 2",
            timeout=30_000,
        )
        first = _points(page)
        names = [c["name"] for c in api.get("/api/state").json()["components"]]
        assert {(q["name"], q["axis"]) for q in first} == {
            (n, a) for n in names for a in ("x", "y", "z")
        }
        hand0 = api.get("/api/state").json()["device_position"]
        # The hand moves (a scripted Lissajous): the marks follow within a couple of seconds.
        moved = wait_for(
            lambda: (
                (now := _points(page))
                and any(
                    abs(a["distance_m"] - b["distance_m"]) > 1e-4
                    or abs(a["speed_mps"] - b["speed_mps"]) > 1e-4
                    for a, b in zip(first, now, strict=True)
                )
                and now
            ),
            timeout_s=20.0,
        )
        assert moved, "the operating points did not move"
        assert api.get("/api/state").json()["device_position"] != hand0
        # The viewer: one firing cell per rule, strengths in [0, 1], Table I cells shaded.
        rules = api.get("/api/rules").json()
        n_rules = len(rules["distance"]["terms"]) * len(rules["velocity"]["terms"])
        cells = page.locator("#fire-table td[data-firing]")
        assert cells.count() == n_rules
        strengths = [float(cells.nth(i).get_attribute("data-firing")) for i in range(n_rules)]
        assert all(0.0 <= f <= 1.0 for f in strengths) and max(strengths) > 0.0
        shaded = page.locator("#rule-table td[data-firing]")
        assert shaded.count() == n_rules
        centroid = float(page.get_attribute("#agg", "data-centroid"))
        assert rules["spread"]["min"] <= centroid <= rules["spread"]["max"]
        browser.close()
    assert errors == []
    api.close()


def test_an_override_edited_in_the_page_changes_only_its_axis(
    base_url: str, chromium: Pages
) -> None:
    api = _api(base_url)
    api.post("/api/rules/reset")
    table1 = api.get("/api/rules").json()
    key, comp, axis = "forearm.y", "forearm", 1
    with chromium as browser:
        _, page, errors = _open(browser, base_url)
        page.select_option("#system-select", key)
        page.click("#copy-override")
        rules = wait_for(lambda: (r := api.get("/api/rules").json()).get("overrides") and r)
        assert rules == {**table1, "overrides": {key: table1}}
        page.wait_for_selector("#remove-override:not([hidden])", timeout=10_000)
        # Move the output term that weighs most at forearm.y now, so its spread must change.
        ex = api.get("/api/state").json()["explain"]
        cuts = next(c for c in ex["components"] if c["name"] == comp)["axes"][axis]["cuts"]
        term = list(table1["spread"]["terms"])[int(np.argmax(cuts))]
        old_mean = table1["spread"]["terms"][term]["mean"]
        new_mean = round(min(old_mean + 0.01, table1["spread"]["max"]), 6)
        slider = page.locator(f'input[data-var="spread"][data-term="{term}"][data-key="mean"]')
        slider.fill(str(new_mean))
        edited = wait_for(
            lambda: (
                (r := api.get("/api/rules").json())["overrides"][key]["spread"]["terms"][term][
                    "mean"
                ]
                != old_mean
                and r
            )
        )
        assert edited, "the override edit did not reach the server"
        shared = {k: v for k, v in edited.items() if k != "overrides"}
        assert shared == table1  # the shared system is untouched
        new_model = SpreadModel(RuleBase.from_dict(edited["overrides"][key]), backend="numpy")
        old_model = SpreadModel(RuleBase.from_dict(table1), backend="numpy")

        def split(s: dict[str, Any]) -> bool:
            comps = s["components"]
            d = np.array([c["distance"] for c in comps])
            v = np.abs(np.array([c["velocity"] for c in comps]))
            got = np.array([c["spread"] for c in comps])
            ci = [c["name"] for c in comps].index(comp)
            want = old_model.spread(d, v)
            want[ci, axis] = new_model.spread(d[ci : ci + 1, axis], v[ci : ci + 1, axis])[0]
            differs = abs(want[ci, axis] - old_model.spread(d[ci, axis], v[ci, axis])) > 1e-7
            return bool(np.allclose(got, want, rtol=0.0, atol=1e-9)) and differs

        assert wait_for(lambda: split(api.get("/api/state").json())), (
            "only forearm.y should follow the edited override"
        )
        # A refused override edit (min above max) shows a message and changes nothing.
        page.locator('input[data-var="distance"][data-key="min"]').fill("0.15")
        # The message box may still show the previous action's text: wait for the refusal.
        page.wait_for_function(
            "document.getElementById('message').textContent.includes('Refused')",
            timeout=30_000,
        )
        assert "Refused" in page.inner_text("#message")
        assert api.get("/api/rules").json() == edited
        # Removing it puts the shared system back on that axis.
        page.click("#remove-override")
        assert wait_for(lambda: "overrides" not in api.get("/api/rules").json())
        browser.close()
    assert errors == []
    api.post("/api/rules/reset")
    api.close()


def test_undo_redo_diff_and_the_cost_limit(base_url: str, chromium: Pages) -> None:
    api = _api(base_url)
    api.post("/api/rules/reset")
    table1 = api.get("/api/rules").json()
    cell = 'select[data-d="high"][data-v="high"]'
    with chromium as browser:
        _, page, errors = _open(browser, base_url)
        page.wait_for_function("document.getElementById('diff').dataset.count === '0'")
        other = next(t for t in table1["spread"]["terms"] if t != table1["rules"]["high"]["high"])
        page.select_option(cell, other)
        assert wait_for(lambda: api.get("/api/rules").json()["rules"]["high"]["high"] == other)
        page.wait_for_function("document.getElementById('diff').dataset.count === '1'")
        assert "rule high × high" in page.inner_text("#diff")
        page.click("#undo")
        assert wait_for(lambda: api.get("/api/rules").json() == table1)
        page.wait_for_function("document.getElementById('diff').dataset.count === '0'")
        page.click("#redo")
        assert wait_for(lambda: api.get("/api/rules").json()["rules"]["high"]["high"] == other)
        # The page has finished its redo (it says so last) before the next edit: an
        # edit sent earlier would be built on the rule base from before the redo.
        page.wait_for_function(
            "document.getElementById('message').textContent.startsWith('Redone')",
            timeout=30_000,
        )
        page.wait_for_function("document.getElementById('diff').dataset.count === '1'")
        # The cost limit is shown before it is hit, and the points past it are refused.
        limit = int(page.get_attribute("#eval-cost", "data-max-spread-points"))
        assert str(api.get("/api/info").json()["limits"]["max_eval_cost"]) in page.inner_text(
            "#eval-cost"
        )
        before = api.get("/api/rules").json()
        puts: list[str] = []
        page.on("request", lambda r: r.method == "PUT" and puts.append(r.url))
        box = page.locator('input[data-var="spread"][data-key="points"]')
        box.fill(str(limit + 1))
        box.dispatch_event("change")
        # The message box may still show the previous action's text: wait for the refusal.
        page.wait_for_function(
            "document.getElementById('message').textContent.includes('Refused')",
            timeout=30_000,
        )
        assert "Refused" in page.inner_text("#message")
        assert api.get("/api/rules").json() == before
        # After a refusal the page reloads the server's rule base and redraws its
        # inputs; edit only once the redrawn box shows the old value again and the
        # page has nothing in flight.
        page.wait_for_function(
            "(v) => document.querySelector("
            '\'input[data-var="spread"][data-key="points"]\').value === v'
            " && state.pending === 0",
            arg=str(before["spread"]["points"]),
            timeout=30_000,
        )
        # The redraw sent nothing (the browser commits the focused box as it is removed).
        assert len(puts) == 1, puts
        box = page.locator('input[data-var="spread"][data-key="points"]')
        box.fill(str(limit))
        box.dispatch_event("change")
        assert wait_for(lambda: api.get("/api/rules").json()["spread"]["points"] == limit)
        browser.close()
    assert errors == []
    api.post("/api/rules/reset")
    api.close()


#: The page's state stream, held back while the test says so (as a loaded machine
#: delays it) and handed on in order once released.
HELD_STREAM = """
const Native = window.WebSocket;
const held = [];
window.testStream = {
  held: false,
  release() { this.held = false; held.splice(0).forEach((f) => f()); },
};
window.WebSocket = class extends Native {
  set onmessage(handler) {
    super.onmessage = (ev) => {
      if (window.testStream.held) held.push(() => handler(ev)); else handler(ev);
    };
  }
};
"""


def test_an_input_being_typed_in_survives_the_reload_after_the_pages_own_edit(
    base_url: str, chromium: Pages
) -> None:
    """The state stream announces the page's own edit (a new rules version) after the
    edit's answer, later on a loaded machine; the rule base the page then re-reads is
    the one it shows already, so the editor is not redrawn under the operator's hands
    (a redrawn input loses what is being typed, or sends it unasked)."""
    api = _api(base_url)
    api.post("/api/rules/reset")
    table1 = api.get("/api/rules").json()
    cell = 'select[data-d="high"][data-v="high"]'
    points = 'input[data-var="spread"][data-key="points"]'
    with chromium as browser:
        page = browser.new_page(viewport={"width": 1280, "height": 900})
        errors: list[str] = []
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.route("**/viser/**", lambda route: route.abort())
        page.add_init_script(HELD_STREAM)
        page.goto(base_url + "/")
        page.wait_for_function(
            "document.getElementById('status').dataset.status === 'running'", timeout=60_000
        )
        version = api.get("/api/state").json()["rules_version"]
        page.wait_for_function(  # the page has caught up with the server's rule base
            "(v) => state.rulesVersion === v && state.rules && state.pending === 0",
            arg=version,
            timeout=60_000,
        )
        page.evaluate("window.testStream.held = true")
        other = next(t for t in table1["spread"]["terms"] if t != table1["rules"]["high"]["high"])
        page.select_option(cell, other)
        page.wait_for_function("document.getElementById('diff').dataset.count === '1'")
        new_version = wait_for(
            lambda: (v := api.get("/api/state").json()["rules_version"]) != version and v
        )
        assert new_version, "the edit never reached the loop"
        typed = str(int(table1["spread"]["points"]) + 1)
        # The input as drawn now, marked to tell it from a redrawn one.
        page.eval_on_selector(points, "(el) => { el.dataset.testMark = 'typed-in'; }")
        page.fill(points, typed)  # typed, not yet committed
        page.evaluate("window.testStream.release()")  # the edit is announced now
        page.wait_for_function(  # the announcement came, and its reload is answered
            "(v) => state.rulesVersion >= v && state.pending === 0",
            arg=new_version,
            timeout=60_000,
        )
        assert page.get_attribute(points, "data-test-mark") == "typed-in", "the editor was redrawn"
        assert page.input_value(points) == typed
        # Nothing was sent meanwhile (a redrawn input can send what was being typed).
        assert api.get("/api/rules").json()["spread"]["points"] == table1["spread"]["points"]
        assert page.input_value(cell) == other
        browser.close()
    assert errors == []
    api.post("/api/rules/reset")


def test_space_bar_is_the_emergency_stop(base_url: str, chromium: Pages) -> None:
    api = _api(base_url)
    with chromium as browser:
        _, page, errors = _open(browser, base_url)
        assert "space" in page.inner_text("#estop")
        assert page.locator("#banner").is_hidden()
        page.locator("#rule-table select").first.focus()  # focus on a control, not the body
        page.keyboard.press("Space")
        assert wait_for(lambda: api.get("/api/state").json()["status"] == "estopped")
        page.wait_for_selector("#banner:not([hidden])", timeout=10_000)
        assert "Reset" in page.inner_text("#banner")
        page.click("#reset")
        assert wait_for(lambda: api.get("/api/state").json()["status"] == "running")
        page.wait_for_selector("#banner", state="hidden", timeout=10_000)
        browser.close()
    assert errors == []
    api.close()


def test_sign_in_form_when_no_token_cookie_is_set(chromium: Pages) -> None:
    from pydantic import SecretStr

    token = "browser-sign-in-token-0123456789"
    settings = Settings(
        port=free_port(), viser=False, scene="demo", auth="on", token=SecretStr(token)
    )
    with ServerThread(settings) as srv, chromium as browser:
        page = browser.new_page()
        page.goto(srv.url + "/")
        page.wait_for_selector("#login", timeout=10_000)
        page.fill("#token", "not-the-token-at-all")
        page.click("#login button")
        page.wait_for_selector("#login-error", timeout=10_000)
        page.fill("#token", token)
        page.click("#login button")
        page.wait_for_function(
            "document.getElementById('status') && "
            "document.getElementById('status').dataset.status === 'running'",
            timeout=60_000,
        )
        assert "token=" not in page.url  # the token left the address bar
        browser.close()


def test_a_gizmo_drag_moves_the_obstacle_for_the_loop(console: ServerThread) -> None:
    """What a drag of an obstacle's gizmo does, from the gizmo's update on: the obstacle's
    frame moves in the view, the loop's scene and its distances follow, the loop runs on.

    The update is the one viser delivers for a client's drag (the handle's new pose,
    then its ``on_update`` callbacks); the mouse itself is not driven here.
    """
    from types import SimpleNamespace

    api = _api(console.url)
    app = console.server.config.app if console.server is not None else None
    scene3d = app.state.scene3d
    grip = api.get("/api/state").json()["components"][-1]["position"]
    ball = {
        "name": "ball",
        "sigma_default_m": 0.01,
        "obstacles": [
            {"name": "ball", "shape": {"type": "sphere", "radius": 0.03}, "position": grip}
        ],
    }
    assert api.put("/api/scene", json=ball).status_code == 200
    d_max = api.get("/api/state").json()["d_max_m"]
    near = wait_for(
        lambda: (
            min(min(c["distance"]) for c in api.get("/api/state").json()["components"])
            < d_max - 1e-6
        )
    )
    assert near, "the ball on the gripper should be within reach"
    # The view follows the API: the ball's frame is drawn.
    assert wait_for(lambda: set(getattr(scene3d, "_frames", {})) == {"ball"})
    scene3d.set_editing(True)
    try:
        gizmo = scene3d._gizmos["ball"]
        ticks = api.get("/api/state").json()["loop"]["ticks"]
        lifted = (grip[0], grip[1], grip[2] + 1.0)
        for k in range(1, 11):  # a drag: a stream of poses, the last one wins
            gizmo.position = (grip[0], grip[1], grip[2] + k / 10)
            for cb in gizmo._impl_aux.update_cb:
                cb(SimpleNamespace(client=None, client_id=None, target=gizmo))
            time.sleep(0.01)
        assert np.allclose(scene3d._frames["ball"][0].position, lifted)  # the mesh moved
        pos = wait_for(
            lambda: (
                (q := api.get("/api/scene").json()["obstacles"][0]["position"])
                and np.allclose(q, lifted)
                and q
            )
        )
        assert pos, "the loop's scene did not follow the gizmo"
        far = wait_for(
            lambda: (
                (s := api.get("/api/state").json())
                and all(d >= d_max - 1e-9 for c in s["components"] for d in c["distance"])
                and s
            )
        )
        assert far, "lifted out of reach, every distance should be the clip"
        assert far["status"] == "running" and far["loop"]["ticks"] > ticks
        assert scene3d.last_edit_error == "" and scene3d.edits_sent >= 1
    finally:
        scene3d.set_editing(False)
        api.put("/api/scene/builtin/corridor")
        api.close()


def _screen(cam: Any, canvas_px: tuple[float, float, float, float], p: Any) -> tuple[float, float]:
    """Page pixel of base-frame point ``p`` in a pinhole view of ``cam`` (viser's camera:
    position, look_at, up +z, vertical fov in rad, aspect); ``canvas_px`` is the canvas's
    (x, y, width, height) on the page."""
    c, at = np.asarray(cam.position), np.asarray(cam.look_at)
    fwd = (at - c) / np.linalg.norm(at - c)
    right = np.cross(fwd, (0.0, 0.0, 1.0))
    right /= np.linalg.norm(right)
    up = np.cross(right, fwd)
    d = np.asarray(p, dtype=np.float64) - c
    t = np.tan(cam.fov / 2.0)
    xn = float(d @ right) / (float(d @ fwd) * t * cam.aspect)
    yn = float(d @ up) / (float(d @ fwd) * t)
    x0, y0, w, h = canvas_px
    return x0 + (xn + 1.0) / 2.0 * w, y0 + (1.0 - yn) / 2.0 * h


@pytest.mark.slow
def test_a_mouse_drag_of_the_gizmo_changes_the_loops_distances(
    console: ServerThread, chromium: Pages
) -> None:
    """A real drag in Chromium: the pointer presses on the obstacle's gizmo in the 3D view
    and lifts it; viser's client sends the new pose and the loop's scene follows. The arm
    is held still meanwhile (emergency stop: braked, the distances held); after the
    reset the arm's nearest distance, within reach before, has grown with the lift.

    Waits on the events themselves, not on time: the camera counts as set once the page
    reports it (viser's handle holds a set camera before the page has it), the press is
    repeated until the server sees the drag start (the page may not have drawn the gizmo
    yet), and the drag's result is read once its end is in and the loop's scene holds the
    gizmo's last pose (not the first pose that differs, one from the middle of the drag)."""
    from app.console.scene3d import GIZMO_SCALE_M

    api = _api(console.url)
    app = console.server.config.app if console.server is not None else None
    scene3d = app.state.scene3d
    try:
        grip = api.get("/api/state").json()["components"][-1]["position"]
        ball_at = [grip[0], grip[1], grip[2] + 0.04]
        ball = {
            "name": "ball",
            "sigma_default_m": 0.01,
            "obstacles": [
                {"name": "ball", "shape": {"type": "sphere", "radius": 0.02}, "position": ball_at}
            ],
        }
        assert api.put("/api/scene", json=ball).status_code == 200
        d_max = api.get("/api/state").json()["d_max_m"]
        near = wait_for(
            lambda: (
                (s := api.get("/api/state").json())
                and min(d for c in s["components"] for d in c["distance"]) < d_max - 1e-3
            )
        )
        assert near, "the ball on the gripper should be within reach"
        # Held still from here: braked arm, distances as they were with the ball near.
        assert api.post("/api/estop").status_code == 200
        assert wait_for(lambda: api.get("/api/state").json()["status"] == "estopped")
        assert wait_for(lambda: set(getattr(scene3d, "_frames", {})) == {"ball"})
        with chromium as browser:
            page = browser.new_page(viewport={"width": 1280, "height": 900})
            # This page's viser client, not one a page of an earlier test left behind.
            earlier = set(scene3d.server.get_clients())
            page.goto(console.url + "/", wait_until="domcontentloaded", timeout=180_000)
            view = None
            deadline = time.monotonic() + 240.0
            while time.monotonic() < deadline and view is None:
                next_frame = next((f for f in page.frames if "/viser" in f.url), None)
                if next_frame is not None:
                    boxes = next_frame.evaluate(
                        "Array.from(document.querySelectorAll('canvas'))"
                        ".filter(c => c.getBoundingClientRect().width > 400).map(c => {"
                        "const r = c.getBoundingClientRect();"
                        " return [r.x, r.y, r.width, r.height]})"
                    )
                    view = boxes[0] if boxes else None
                time.sleep(0.5)
            assert view is not None, "the 3D view did not draw"
            ours = wait_for(lambda: set(scene3d.server.get_clients()) - earlier, 120.0)
            assert ours, "the page's viser client did not connect"
            client = scene3d.server.get_clients()[min(ours)]
            assert wait_for(lambda: client.camera._state.update_timestamp != 0.0, 60.0)
            scene3d.set_editing(True)
            gizmo = scene3d._gizmos["ball"]
            # The drag as the server sees it: start (the press grabbed the gizmo), poses,
            # end (every pose of the drag is in). In order: awaited on viser's event loop.
            phases: list[str] = []

            async def phase(event: Any) -> None:
                phases.append(event.phase)

            gizmo.on_update(phase)
            # The camera as the page reports it (viser's handle takes a set value at once,
            # before the page has it): in order, awaited on viser's event loop.
            reports: list[tuple[Any, ...]] = []

            async def reported(cam: Any) -> None:
                state = (cam.position, cam.look_at, cam.up_direction)
                reports.append((*(np.array(v) for v in state), float(cam.fov)))

            client.camera.on_update(reported)
            # Look at the ball from the front (-y), level, so its gizmo's z arrow is upright.
            at = np.asarray(ball_at)
            eye = at + np.array([0.0, -1.0, 0.0])

            def viewed() -> bool:
                """The page's last camera report is the camera sent."""
                if not reports:
                    return False
                pos, look, up, fov = reports[-1]
                return bool(
                    np.allclose(pos, eye, atol=1e-4)
                    and np.allclose(look, at, atol=1e-4)
                    and np.allclose(up, (0.0, 0.0, 1.0), atol=1e-4)
                    and abs(fov - 0.6) < 1e-4
                )

            def take_camera() -> None:
                """Sent until the page reports it, and again whenever it reports another:
                the page puts its start-up camera back when the scene's up direction
                reaches it (a React effect), which may come after this camera."""
                deadline = time.monotonic() + 120.0
                while not viewed() and time.monotonic() < deadline:
                    # viser sends only the parts that differ from the page's last report.
                    client.camera.up_direction = (0.0, 0.0, 1.0)
                    client.camera.position = tuple(eye)
                    client.camera.look_at = tuple(at)
                    client.camera.fov = 0.6
                    wait_for(viewed, 15.0)
                assert viewed(), f"the page did not take the camera: {reports[-1:]}"

            take_camera()
            frame_box = page.evaluate(
                "(() => { const r = document.getElementById('viser').getBoundingClientRect();"
                " return [r.x, r.y]; })()"
            )
            canvas = (frame_box[0] + view[0], frame_box[1] + view[1], view[2], view[3])
            before = api.get("/api/state").json()
            # Pressed until the gizmo is grabbed (the page may have the camera a frame
            # before it has drawn the gizmo from there; a press that misses it grabs
            # nothing, and without a move turns nothing).
            grabbed = False
            deadline = time.monotonic() + 120.0
            while not grabbed and time.monotonic() < deadline:
                take_camera()
                # On the z arrow, three quarters of the gizmo's size above its centre.
                tip = at + np.array([0.0, 0.0, 0.75 * GIZMO_SCALE_M])
                x, y = _screen(client.camera, canvas, tip)
                seen = phases.count("start")
                page.mouse.move(x, y)
                page.mouse.down()
                grabbed = bool(wait_for(lambda: phases.count("start") > seen, 10.0))  # noqa: B023
                if not grabbed:
                    page.mouse.up()
            assert grabbed, f"the press never grabbed the gizmo: {phases}"
            page.mouse.move(x, y - 5)
            page.mouse.move(x, y - 300, steps=3)  # about 0.2 m up at this distance
            page.mouse.up()
            # Settled: the drag's end is in, and the loop's scene holds its last pose.
            moved = wait_for(
                lambda: (
                    phases[-1:] == ["end"]
                    and (q := api.get("/api/scene").json()["obstacles"][0]["position"])
                    and np.allclose(q, gizmo.position, rtol=0.0, atol=1e-6)
                    and q
                ),
                60.0,
            )
            browser.close()
        assert moved, f"the loop's scene did not follow the drag: {gizmo.position}, {phases}"
        assert np.allclose(scene3d._frames["ball"][0].position, moved, atol=1e-6)
        assert min(d for c in before["components"] for d in c["distance"]) < d_max - 1e-3
        assert np.asarray(moved)[2] > at[2] + 0.12, f"lifted by the drag: {moved}"
        nearest = min(d for c in before["components"] for d in c["distance"])
        assert api.post("/api/reset").status_code == 200
        # The first states after the reset: the arm where it was held, the ball lifted away
        # from it (out of reach, or at least a centimetre farther than it was).
        after = wait_for(
            lambda: (
                (s := api.get("/api/state").json())
                and s["status"] == "running"
                and s["scene_version"] > before["scene_version"]
                and min(d for c in s["components"] for d in c["distance"]) > nearest + 0.01
                and s
            )
        )
        assert after, f"lifted by the drag, the arm's nearest distance should grow: {nearest}"
    finally:
        scene3d.set_editing(False)
        api.put("/api/scene/builtin/corridor")
        api.post("/api/reset")
