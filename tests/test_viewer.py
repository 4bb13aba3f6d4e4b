"""``d3dfacs view``: the server's confinement, and the page in headless Chromium.

The browser tests drive Debian's ``chromium`` with ``chromium-driver``
(selenium) and check screenshots' pixels against the store's arrays: the
texture canvas shows the stored texture exactly, the landmark overlay puts
each method's colour at the stored landmark positions, the 3D canvases are
drawn (and change when dragged), and the AU query filters the table to the
rows ``Store.sequences`` gives; the methods compare (issue 25 item 7): ground
truth drawn under the methods' landmarks, heat maps of the evaluation's dense
error through the documented colour map on one scale with its legend, every
frame cached after the prefetch, the ``default`` model textured, and the page
fits at 900-1920 px. They skip only where Chromium is absent and
``D3DFACS_CI`` is unset (``.ci/run`` sets it, so CI fails loudly instead).
Set ``D3DFACS_SCREENSHOTS=docs/viewer`` to write the page's screenshots there
(the default run writes nothing into the repository).
"""
from __future__ import annotations

import base64
import http.client
import io
import os
import shutil
import tempfile
import threading
from pathlib import Path

import numpy as np
import pytest

from d3dfacs.viewer import make_server

CHROMIUM, DRIVER = shutil.which("chromium"), shutil.which("chromedriver")
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         # WebGL on the CPU (SwiftShader), pixels 1:1 in sRGB for exact comparisons.
         "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
         "--force-device-scale-factor=1", "--force-color-profile=srgb", "--window-size=1500,1800"]
MAGENTA = (255, 0, 255)  # the page's colour for lk landmarks


@pytest.fixture(scope="module")
def server(pipeline_store):
    server = make_server(pipeline_store, 0)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    yield server
    server.shutdown()
    server.server_close()


def get(server, path: str, host: str | None = None) -> tuple[int, bytes]:
    connection = http.client.HTTPConnection(*server.server_address, timeout=30)
    connection.putrequest("GET", path, skip_host=True)
    connection.putheader("Host", host or f"127.0.0.1:{server.server_address[1]}")
    connection.endheaders()
    response = connection.getresponse()
    return response.status, response.read()


def test_server_binds_loopback_and_serves_nothing_outside_the_store(server, pipeline_store):
    assert server.server_address[0] == "127.0.0.1"
    sequence = pipeline_store.table("sequences")["sequence_id"].iloc[0].replace("+", "%2B")
    assert get(server, "/")[0] == 200
    assert get(server, f"/api/texture?id={sequence}&frame=0")[0] == 200
    hostile = ["/../../../../etc/passwd", "/%2e%2e/%2e%2e/%2e%2e/etc/passwd", "//etc/passwd",
               "/app.js/../../server.py", "/static/../server.py", "/server.py", "/__init__.py",
               "/index.html/..%2f..%2f..%2fetc%2fpasswd", "/api/../../etc/passwd",
               "/api/texture?id=../../../etc/passwd&frame=0",
               f"/api/mesh?id={sequence}&stage=../../../../etc&frame=0",
               f"/api/landmarks?id={sequence}&stage=/etc/passwd",
               f"/api/texture?id={sequence}&frame=-1", f"/api/texture?id={sequence}&frame=999",
               "/api/model?name=../../etc", "/api/model_texture?name=../../etc",
               f"/api/heatmap?id={sequence}&stage=../raw&frame=0",
               "/api/catalogue?aus=1%2B%2B2", "/api/nothing"]
    for path in hostile:
        status, body = get(server, path)
        assert status in (400, 404), (path, status)
        assert b"root:" not in body and b"import" not in body, path
    # Another site's page reaching the port through DNS rebinding names its own host.
    assert get(server, "/api/catalogue", host="attacker.example:80")[0] == 403


# -- the page in Chromium -----------------------------------------------------------------

@pytest.fixture(scope="module")
def browser():
    if not (CHROMIUM and DRIVER):
        if os.environ.get("D3DFACS_CI"):
            pytest.fail("chromium/chromedriver missing in CI (.ci/run installs them)")
        pytest.skip("Debian's chromium and chromium-driver are not installed")
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service
    profile = tempfile.mkdtemp(prefix="d3dfacs-chromium-")
    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for flag in FLAGS + [f"--user-data-dir={profile}"]:
        options.add_argument(flag)
    driver = webdriver.Chrome(service=Service(DRIVER), options=options)
    driver.set_script_timeout(60)
    yield driver
    driver.quit()
    shutil.rmtree(profile, ignore_errors=True)


def wait_for(driver, script: str, timeout: float = 60):
    from selenium.webdriver.support.ui import WebDriverWait
    return WebDriverWait(driver, timeout, poll_frequency=0.1).until(
        lambda d: d.execute_script(script))


def shot(element) -> np.ndarray:
    from PIL import Image
    element.parent.execute_script("arguments[0].scrollIntoView({block: 'center'})", element)
    return np.asarray(Image.open(io.BytesIO(element.screenshot_as_png)).convert("RGB"))


def attr(driver, element_id: str, name: str):
    return driver.execute_script(f"return document.getElementById('{element_id}').dataset.{name}")


def set_frame(driver, index: int) -> None:
    driver.execute_script("const s = document.getElementById('frame'); s.value = arguments[0];"
                          "s.dispatchEvent(new Event('input'));", index)
    wait_for(driver, f"return document.getElementById('texture').dataset.frame === '{index}'")


def test_page_draws_texture_landmarks_meshes_and_filters(server, browser, pipeline_store):
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.common.by import By

    driver, store = browser, pipeline_store
    driver.get(f"http://127.0.0.1:{server.server_address[1]}/")
    everything = sorted(store.sequences()["sequence_id"])
    wait_for(driver, f"return document.getElementById('catalogue').dataset.count === '{len(everything)}'")
    table = driver.find_element(By.ID, "catalogue")
    before = shot(table)

    # The AU query filters the table to Store.sequences' rows.
    expected = sorted(store.sequences(all_of="12")["sequence_id"])
    assert 0 < len(expected) < len(everything)
    driver.find_element(By.ID, "aus").send_keys("12")
    wait_for(driver, f"return document.getElementById('catalogue').dataset.count === '{len(expected)}'")
    rows = driver.execute_script("return [...document.querySelectorAll('#catalogue tbody tr')]"
                                 ".map(r => r.dataset.id)")
    assert sorted(rows) == expected
    after = shot(table)
    row_px = (before.shape[0] - after.shape[0]) / (len(everything) - len(expected))
    assert row_px > 10  # the table lost exactly those rows' height
    assert abs(after.shape[0] - (before.shape[0] - row_px * (len(everything) - len(expected)))) < 1

    # The texture canvas shows the stored texture, pixel for pixel.
    sequence = store.sequence(expected[0])
    driver.find_element(By.CSS_SELECTOR, f"#catalogue tbody tr[data-id='{sequence.id}']").click()
    wait_for(driver, "return document.getElementById('texture').dataset.frame === '0'")
    index = 5
    set_frame(driver, index)
    texture = np.asarray(store.open_array(f"{sequence.prefixes['raw']}/texture")[index])
    canvas = driver.find_element(By.ID, "texture")
    plain = shot(canvas)
    assert plain.shape == texture.shape
    np.testing.assert_array_equal(plain, texture)

    # The lk landmarks overlay: magenta at every stored landmark position, off again on toggle.
    toggle = driver.find_element(By.CSS_SELECTOR, "input.lm[data-stage='lk']")
    toggle.click()
    wait_for(driver, "return document.getElementById('overlay').dataset.shown === 'lk'")
    points = np.rint(np.asarray(store.open_array(f"{sequence.prefixes['lk']}/landmarks")[index]))
    inside = ((points >= 2) & (points < np.array(texture.shape[1::-1]) - 2)).all(axis=1)
    assert inside.sum() >= 40
    overlaid = shot(canvas)
    x, y = points[inside, 0].astype(int), points[inside, 1].astype(int)
    assert (overlaid[y, x] == MAGENTA).all()
    assert not (plain[y, x] == MAGENTA).all(axis=1).any()
    far = np.ones(texture.shape[:2], bool)
    for px, py in zip(x, y):
        far[py - 3:py + 4, px - 3:px + 4] = False
    np.testing.assert_array_equal(overlaid[far], texture[far])  # nothing drawn elsewhere

    # The registered mesh of this frame in WebGL: drawn, and turned by a drag.
    wait_for(driver, f"return document.getElementById('mesh3d').dataset.frame === '{index}'")
    mesh_canvas = driver.find_element(By.ID, "mesh3d")
    front = shot(mesh_canvas)
    background = front[0, 0]
    covered = (np.abs(front.astype(int) - background).sum(axis=2) > 30).mean()
    assert covered > 0.05, covered
    ActionChains(driver).move_to_element(mesh_canvas).click_and_hold().move_by_offset(80, 0) \
        .release().perform()
    turned = shot(mesh_canvas)
    assert (np.abs(turned.astype(int) - front).sum(axis=2) > 30).mean() > 0.02, \
        attr(driver, "mesh3d", "drawn")

    # The dense-error heat maps, where ground truth exists: coloured where the error is defined.
    wait_for(driver, f"return [...document.querySelectorAll('canvas.heatmap')].length === 2 &&"
             f" [...document.querySelectorAll('canvas.heatmap')].every(c => c.dataset.frame === '{index}')")
    heat = shot(driver.find_element(By.CSS_SELECTOR, "canvas.heatmap"))
    assert (heat != (40, 40, 40)).any(axis=2).mean() > 0.05

    # The model explorer: an AU combination changes the synthesised face.
    wait_for(driver, "return Number(document.getElementById('model3d').dataset.drawn) > 0")
    model_canvas = driver.find_element(By.ID, "model3d")
    neutral = shot(model_canvas)
    driver.find_element(By.ID, "au-synth").send_keys("12+25")
    driver.find_element(By.ID, "synth").click()
    wait_for(driver, "return document.getElementById('model3d').dataset.query === '12+25'")
    smiling = shot(model_canvas)
    assert (np.abs(neutral.astype(int) - background).sum(axis=2) > 30).mean() > 0.05
    assert (np.abs(smiling.astype(int) - neutral).sum(axis=2) > 30).any()

    # Play advances the frames (at 60 FPS, wall-clock paced); pause stops them.
    driver.find_element(By.ID, "play").click()
    wait_for(driver, f"return document.getElementById('texture').dataset.frame !== '{index}'", 30)
    driver.find_element(By.ID, "play").click()
    assert driver.find_element(By.ID, "play").text == "play"
    set_frame(driver, index)
    wait_for(driver, f"return document.querySelector('canvas.heatmap').dataset.frame === '{index}'"
             f" && document.getElementById('mesh3d').dataset.frame === '{index}'")


# -- comparing methods (issue 25 item 7) ------------------------------------------------

MISSING = (40, 40, 40)  # the page's grey where the dense error is undefined
GREEN = (0, 255, 0)     # ground truth's landmark colour
#: The page's landmark colours of the Step-2 methods.
METHOD_COLOURS = {"lk": (255, 0, 255), "lk_tps": (0, 255, 255), "aam_tps": (255, 255, 0),
                  "aam_flow": (255, 128, 0), "aam_dense": (160, 64, 255)}


def colour_map(error_mm: np.ndarray, scale_mm: float) -> np.ndarray:
    """The viewer's documented colour map (d3dfacs/viewer/__init__.py), (..., 3) float."""
    t = np.clip(error_mm / scale_mm, 0, 1)
    rgb = 255 * np.stack([np.minimum(1, 2 * t), 1 - np.abs(2 * t - 1), np.maximum(0, 1 - 2 * t)], -1)
    rgb[~np.isfinite(error_mm)] = MISSING
    return rgb


def pixels(driver, selector: str) -> np.ndarray:
    """A canvas's own pixels (rows, cols, 4) uint8, whatever size CSS shows it at."""
    from PIL import Image
    url = driver.execute_script(f"return document.querySelector(\"{selector}\").toDataURL('image/png')")
    data = base64.b64decode(url.split(",", 1)[1])
    return np.asarray(Image.open(io.BytesIO(data)).convert("RGBA"))


def save_screenshot(element, name: str) -> None:
    """Write ``name``.png under $D3DFACS_SCREENSHOTS (relative to the repository), if set."""
    folder = os.environ.get("D3DFACS_SCREENSHOTS")
    if not folder:
        return
    target = Path(__file__).resolve().parents[1] / folder
    target.mkdir(parents=True, exist_ok=True)
    element.parent.execute_script("arguments[0].scrollIntoView({block: 'start'})", element)
    element.screenshot(str(target / f"{name}.png"))


def open_sequence(driver, server, sequence_id: str, width: int = 1500) -> None:
    from selenium.webdriver.common.by import By
    driver.set_window_size(width, 1800)
    driver.get(f"http://127.0.0.1:{server.server_address[1]}/")
    wait_for(driver, "return Number(document.getElementById('catalogue').dataset.count) > 0")
    driver.find_element(By.CSS_SELECTOR, f"#catalogue tbody tr[data-id='{sequence_id}']").click()
    wait_for(driver, "return document.getElementById('texture').dataset.frame === '0'")


def dense_sequence(store) -> tuple:
    """A sequence with ground truth, and its first two dense-error methods as the page lists them."""
    from d3dfacs.viewer.server import ViewerData
    data = ViewerData(store)
    for sequence_id in sorted(store.sequences()["sequence_id"]):
        described = data.describe(sequence_id)
        if len(described["dense"]) >= 2:
            return sequence_id, described["dense"][:2]
    raise AssertionError("no sequence with two dense-error methods")


def evaluated_error(store, sequence_id: str, stage: str, index: int) -> np.ndarray:
    """The evaluation's dense error of one frame (mm), computed for that frame alone."""
    from d3dfacs.evaluation.dense import sequence_dense_errors
    sequence = store.sequence(sequence_id)
    n = len(sequence.frames())
    return np.asarray(sequence_dense_errors(store, sequence.row, {stage: sequence.prefixes[stage]},
                                            keep_frames=[index], frame_step=n + 1)
                      .maps[(stage, index)], np.float64)


def test_server_offers_procrustes_meshes_and_the_model_texture(server, pipeline_store):
    import json
    from d3dfacs.model.api import open_model
    from d3dfacs.model import model_texture_image
    store = pipeline_store
    sequence_id = sorted(store.sequences()["sequence_id"])[0]
    stages = store.sequence(sequence_id).stages
    pose_removed = [s for s in stages if s.startswith("procrustes:")]
    assert pose_removed, stages
    status, body = get(server, f"/api/sequence?id={sequence_id.replace('+', '%2B')}")
    described = json.loads(body)
    assert status == 200 and set(pose_removed) <= set(described["meshes"])
    assert set(described["meshes"]) == {s for s in stages if s.startswith(("meshes:", "procrustes:"))}
    # The pose-removed mesh of a frame is the stored one.
    stage = pose_removed[0]
    status, body = get(server, f"/api/mesh?id={sequence_id.replace('+', '%2B')}&stage={stage}&frame=3")
    stored = np.asarray(store.open_array(f"{store.sequence(sequence_id).prefixes[stage]}/vertices_mm")[3])
    np.testing.assert_allclose(np.reshape(json.loads(body)["vertices"], (-1, 3)), stored, atol=6e-4)
    # The default model's texture: its mean UV image, byte for byte.
    image = model_texture_image(open_model(store, "default"))
    assert image is not None and image.std() > 1
    status, body = get(server, "/api/model_texture?name=default")
    assert status == 200 and body == image.tobytes()
    info = json.loads(get(server, "/api/model?name=default")[1])
    assert info["texture"] == list(image.shape[:2])
    assert len(info["uv"]) == 2 * open_model(store, "default").n_vertices


def test_landmarks_draw_ground_truth_first_and_smaller(server, browser, pipeline_store):
    from selenium.webdriver.common.by import By
    driver, store = browser, pipeline_store
    sequence_id, _ = dense_sequence(store)
    open_sequence(driver, server, sequence_id)
    index = 6
    set_frame(driver, index)
    sequence = store.sequence(sequence_id)
    truth = np.asarray(store.open_array(f"{sequence.prefixes['raw']}/groundtruth/landmarks_px")[index])
    g = np.floor(np.round(truth, 2) + 0.5).astype(int)    # JS Math.round of the served points
    rows, cols = np.asarray(store.open_array(f"{sequence.prefixes['raw']}/texture")).shape[1:3]
    inside = ((g >= 3) & (g < np.array([cols, rows]) - 3)).all(axis=1)

    def rounded(method):
        tracked = np.asarray(store.open_array(f"{sequence.prefixes[method]}/landmarks")[index])
        m = np.floor(np.round(tracked, 2) + 0.5).astype(int)
        return m, np.array([(np.abs(m - p).max(axis=1) <= 2).any() for p in g])  # under a 5 px square
    def ring(m):
        """Pixels 2 px from a ground-truth landmark that no square but a 5 px one there covers."""
        return [(x, y) for p in g[inside] for x in (p[0] - 2, p[0] + 2) for y in (p[1] - 2, p[1], p[1] + 2)
                if (np.abs(m - (x, y)).max(axis=1) > 2).all() and (np.abs(g - (x, y)).max(axis=1) > 1).all()]
    # The method farthest off the ground truth: most of its pixels to check.
    method = max(METHOD_COLOURS, key=lambda k: len(ring(rounded(k)[0])))
    colour = METHOD_COLOURS[method]
    m, covered = rounded(method)
    under, bare = inside & covered, inside & ~covered
    assert under.sum() >= 5 and len(ring(m)) >= 5, (method, under.sum(), len(ring(m)))
    # The method first, ground truth last: the order of clicks must not matter.
    driver.find_element(By.CSS_SELECTOR, f"input.lm[data-stage='{method}']").click()
    driver.find_element(By.CSS_SELECTOR, "input.lm[data-stage='groundtruth']").click()
    wait_for(driver, "return document.getElementById('overlay').dataset.shown === "
             f"'{','.join(sorted([method, 'groundtruth']))}'")
    overlay = pixels(driver, "#overlay")
    assert overlay.shape[:2] == (rows, cols)
    # Where a method's square overlaps the ground truth, the method shows (drawn after it) ...
    assert (overlay[g[under, 1], g[under, 0], :3] == colour).all()
    # ... uncovered ground truth shows green, as a 3 px square: nothing 2 px out.
    assert (overlay[g[bare, 1], g[bare, 0], :3] == GREEN).all()
    for x, y in ring(m):
        assert overlay[y, x, 3] == 0, (x, y, overlay[y, x])
    # Every method's landmarks at once, for the screenshot.
    driver.find_element(By.ID, "lm-all").click()
    expected = ",".join(sorted(driver.execute_script(
        "return [...document.querySelectorAll('input.lm')].map(b => b.dataset.stage)")))
    wait_for(driver, f"return document.getElementById('overlay').dataset.shown === '{expected}'")
    assert attr(driver, "overlay", "order").split(",")[0] == "groundtruth"
    save_screenshot(driver.find_element(By.ID, "texture-figure"), "sequence_landmarks")


def test_heatmaps_share_one_scale_with_a_legend(server, browser, pipeline_store):
    from selenium.webdriver.common.by import By
    driver, store = browser, pipeline_store
    sequence_id, (first, second) = dense_sequence(store)
    open_sequence(driver, server, sequence_id)
    index = 8
    set_frame(driver, index)
    for scale in (5.0, 1.5):
        if scale != 5.0:  # the user's scale: typed into the box
            box = driver.find_element(By.ID, "heat-scale")
            box.clear()
            box.send_keys(str(scale))
            driver.execute_script("document.getElementById('heat-scale')"
                                  ".dispatchEvent(new Event('change'))")
        wait_for(driver, "return [...document.querySelectorAll('canvas.heatmap')].length === 2 && "
                 "[...document.querySelectorAll('canvas.heatmap')].every(c => c.dataset.frame === "
                 f"'{index}' && c.dataset.scale === '{scale:g}')")
        # The legend: its numbers are the scale's quarters, its colours the map from 0 to the scale.
        ticks = driver.execute_script("return [...document.querySelectorAll('#legend-ticks span')]"
                                      ".map(s => s.textContent)")
        assert [float(t.replace("≥", "").replace("mm", "")) for t in ticks] == \
            pytest.approx([scale * k / 4 for k in range(5)], abs=1e-3)
        legend = pixels(driver, "#legend")[:, :, :3].astype(int)
        along = colour_map(scale * np.arange(legend.shape[1]) / (legend.shape[1] - 1), scale)
        assert np.abs(legend - along[None]).max() <= 1
        # Each method's map: the evaluation's error of this frame through the colour map.
        maxima = []
        for stage in (first, second):
            error = evaluated_error(store, sequence_id, stage, index)
            drawn = pixels(driver, f"canvas.heatmap[data-stage='{stage}']")[:, :, :3].astype(int)
            assert drawn.shape[:2] == error.shape
            assert np.abs(drawn - colour_map(error, scale)).max() <= 1, stage
            maxima.append(np.nanmax(error))
        assert maxima[0] != pytest.approx(maxima[1])  # so one scale is not a coincidence
    if os.environ.get("D3DFACS_SCREENSHOTS"):
        box = driver.find_element(By.ID, "heat-scale")
        box.clear()
        box.send_keys("5")
        driver.execute_script("document.getElementById('heat-scale').dispatchEvent(new Event('change'))")
        wait_for(driver, "return document.querySelector('canvas.heatmap').dataset.scale === '5'")
        save_screenshot(driver.find_element(By.ID, "dense-panel"), "heatmaps_one_scale")


#: Scrub every frame of the open sequence ``n`` times round; the number of
#: requests before and after, and the time in ms (performance.now).
SCRUB = """
const [n, done] = arguments;
(async () => {
  const before = performance.getEntriesByType('resource').length, t0 = performance.now();
  const frames = window.viewer.seq.frames.length;
  for (let k = 0; k < n; k++) await window.viewer.showFrame(k % frames);
  done([before, performance.getEntriesByType('resource').length, performance.now() - t0]);
})();
"""


def test_scrubbing_is_served_from_the_prefetched_cache(server, browser, pipeline_store,
                                                      record_property):
    driver, store = browser, pipeline_store
    sequence_id, _ = dense_sequence(store)
    open_sequence(driver, server, sequence_id)
    wait_for(driver, "return document.getElementById('player').dataset.prefetched === 'yes'", 120)
    frames = len(store.sequence(sequence_id).frames())
    # After the prefetch, every frame's texture, heat maps and mesh come from the cache.
    before, after, ms = driver.execute_async_script(SCRUB, 18)
    assert after == before, f"{after - before} requests while scrubbing cached frames"
    again = driver.execute_async_script(SCRUB, frames)
    assert again[1] == again[0]
    record_property("scrub_18_frames_ms", round(ms, 1))
    print(f"scrubbing 18 frames after the prefetch: {ms:.0f} ms")
    # Playback draws the heat maps of the frame it shows (they are cached too).
    driver.execute_script("document.getElementById('play').click()")
    seen = set()
    for _ in range(20):
        shown = driver.execute_script(
            "return [document.getElementById('texture').dataset.frame, document.getElementById("
            "'mesh3d').dataset.frame, ...[...document.querySelectorAll('canvas.heatmap')]"
            ".map(c => c.dataset.frame)]")
        assert len(set(shown)) == 1, shown
        seen.add(shown[0])
    driver.execute_script("document.getElementById('play').click()")
    assert len(seen) > 1


def test_model_explorer_opens_default_textured(server, browser, pipeline_store):
    from selenium.webdriver.common.by import By
    driver = browser
    driver.set_window_size(1500, 1800)
    driver.get(f"http://127.0.0.1:{server.server_address[1]}/")
    wait_for(driver, "return document.getElementById('model3d').dataset.textured === 'true'")
    assert driver.execute_script("return document.getElementById('model-name').value") == "default"
    assert attr(driver, "model3d", "model") == "default"
    face = pixels(driver, "#model3d")[:, :, :3].astype(int)
    background = face[0, 0]
    covered = np.abs(face - background).sum(axis=2) > 30
    assert covered.mean() > 0.05
    chroma = face.max(axis=2) - face.min(axis=2)   # an untextured face is grey: r = g = b
    assert (chroma[covered] > 12).mean() > 0.3, (chroma[covered] > 12).mean()
    save_screenshot(driver.find_element(By.ID, "model-panel"), "model_explorer_textured")


@pytest.mark.parametrize("width", [900, 1280, 1500, 1920])
def test_layout_fits_the_window(server, browser, pipeline_store, width):
    from selenium.webdriver.common.by import By
    driver, store = browser, pipeline_store
    sequence_id, _ = dense_sequence(store)
    open_sequence(driver, server, sequence_id, width)
    wait_for(driver, "return document.querySelectorAll('canvas.heatmap').length === 2"
             " && Number(document.getElementById('model3d').dataset.drawn) > 0")
    inner, scroll = driver.execute_script(
        "return [window.innerWidth, document.documentElement.scrollWidth]")
    assert abs(inner - width) <= 20  # the window is the size asked for
    assert scroll <= inner, (width, scroll, inner)
    # Every element, canvases included, inside the viewport; every column header in view.
    wide = driver.execute_script(
        "return [...document.querySelectorAll('main *')].filter(e => e.getBoundingClientRect()"
        ".right > window.innerWidth + 0.5).map(e => e.id || e.tagName)")
    assert not wide, (width, wide)
    headers = driver.execute_script("""
      const box = document.getElementById('catalogue-scroll').getBoundingClientRect();
      return [...document.querySelectorAll('#catalogue th')].map(th => {
        const r = th.getBoundingClientRect();
        return [th.textContent, r.left >= box.left - 0.5 && r.right <= box.right + 0.5 && r.width > 0];
      });""")
    from d3dfacs.viewer.server import CATALOGUE_COLUMNS
    assert [h[0] for h in headers] == CATALOGUE_COLUMNS
    assert all(h[1] for h in headers), (width, headers)
    if width == 1500:
        save_screenshot(driver.find_element(By.ID, "catalogue-panel"), "catalogue")
        save_screenshot(driver.find_element(By.TAG_NAME, "main"), "page")


# -- stored markup never runs (issue 26) --------------------------------------------------

#: Each payload marks the page if it ever runs as markup: a global and the title.
PAYLOAD = "<img src=x onerror=\"window.pwned=(window.pwned||0)+1;document.title='pwned'\">"


@pytest.fixture(scope="module")
def tampered(store_family, lk_model_store, tmp_path_factory):
    """A small store whose catalogue was edited behind d3dfacs' back: a model,
    a mesh stage and a landmark stage whose ``derived.step`` is markup."""
    from d3dfacs.store import Store
    url = store_family.copy(lk_model_store, tmp_path_factory.mktemp("tampered") / "store")
    store = Store.open(url, mode="r+")
    derived = store.table("derived")
    forged = []
    for step, like in ((f"model_{PAYLOAD}", "model_default"), (f"meshes_{PAYLOAD}", "meshes_lk"),
                       (PAYLOAD, "lk")):
        rows = derived[derived["step"] == like].copy()
        rows["step"] = step
        forged.append(rows)
    import pandas as pd
    store.commit({"derived": pd.concat([derived, *forged], ignore_index=True)})
    return url


def test_model_name_with_markup_is_refused_at_write(tampered, capsys):
    from d3dfacs.cli import main
    from d3dfacs.store import Store
    before = Store.open(tampered).catalog_version
    code = main(["run", str(tampered), "build_model", "--param", "method=lk", "--param",
                 "name=<img src=x onerror=alert(document.domain)>"])
    err = capsys.readouterr().err.strip()
    assert code != 0 and len(err.splitlines()) == 1, err
    assert "parameter 'name'" in err and "not a plain name" in err
    assert Store.open(tampered).catalog_version == before  # nothing written
    from d3dfacs.errors import ParameterError
    from d3dfacs.model import save_model
    from d3dfacs.transforms.build_model import open_model
    model = open_model(Store.open(tampered), "default")
    import dataclasses
    with pytest.raises(ParameterError, match="model name"):
        save_model(dataclasses.replace(model, name="a/../b"), tampered / "elsewhere.zarr")


def test_check_flags_a_tampered_step(tampered):
    from d3dfacs.store.check import check_store
    problems = check_store(tampered).problems
    assert {p.kind for p in problems} == {"bad_name"}, problems  # one per forged row
    assert {p.step for p in problems} == {f"model_{PAYLOAD}", f"meshes_{PAYLOAD}", PAYLOAD}


def test_tampered_steps_run_no_script_in_the_page(tampered, browser):
    """Main: the model list ran the payload on page load, the mesh list and the
    landmark toggles when a sequence opened."""
    from selenium.webdriver.common.by import By
    from d3dfacs.store import Store
    server = make_server(Store.open(tampered), 0)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        driver = browser
        driver.get(f"http://127.0.0.1:{server.server_address[1]}/")
        wait_for(driver, "return document.getElementById('catalogue').dataset.count === '4'")
        wait_for(driver, "return document.getElementById('model-name').options.length === 2")
        # The payload's name sorts before 'default'; the explorer opens 'default' all the same.
        wait_for(driver, "return document.getElementById('model3d').dataset.model === 'default'")
        driver.find_element(By.CSS_SELECTOR, "#catalogue tbody tr[data-id='Eva/12']").click()
        wait_for(driver, "return document.getElementById('texture').dataset.frame === '0'")
        # meshes:lk, procrustes:lk and the forged meshes_<payload>.
        wait_for(driver, "return document.getElementById('mesh-stage').options.length === 3")
        wait_for(driver, "return document.querySelectorAll('input.lm').length === 2")
        import time
        time.sleep(1.0)  # an <img src=x> fails to load within this
        assert driver.execute_script("return window.pwned") is None
        assert driver.title == "d3dfacs view"
        assert driver.execute_script("return document.querySelectorAll('main img').length") == 0
        # The names are shown as text, exactly.
        texts = driver.execute_script(
            "return [...document.querySelectorAll('#model-name option, #mesh-stage option,"
            " #landmark-toggles label')].map(e => e.textContent)")
        assert PAYLOAD in texts and f"meshes:{PAYLOAD}" in texts
        assert f"model_{PAYLOAD}"[len("model_"):] in texts
    finally:
        server.shutdown()
        server.server_close()
