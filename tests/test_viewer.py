"""``d3dfacs view``: the server's confinement, and the page in headless Chromium.

The browser tests drive Debian's ``chromium`` with ``chromium-driver``
(selenium) and check screenshots' pixels against the store's arrays: the
texture canvas shows the stored texture exactly, the landmark overlay puts
each method's colour at the stored landmark positions, the 3D canvases are
drawn (and change when dragged), and the AU query filters the table to the
rows ``Store.sequences`` gives. They skip only where Chromium is absent and
``D3DFACS_CI`` is unset (``.ci/run`` sets it, so CI fails loudly instead).
Set ``D3DFACS_WRITE_SCREENSHOT=1`` to refresh ``docs/view.png``.
"""
from __future__ import annotations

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
               "/api/model?name=../../etc", "/api/catalogue?aus=1%2B%2B2", "/api/nothing"]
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

    # The dense-error heat map, where ground truth exists: coloured where the error is defined.
    wait_for(driver, f"return document.getElementById('heatmap').dataset.frame === '{index}'")
    heat = shot(driver.find_element(By.ID, "heatmap"))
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
    wait_for(driver, f"return document.getElementById('heatmap').dataset.frame === '{index}'"
             f" && document.getElementById('mesh3d').dataset.frame === '{index}'")

    if os.environ.get("D3DFACS_WRITE_SCREENSHOT"):
        target = Path(__file__).resolve().parents[1] / "docs" / "view.png"
        driver.find_element(By.TAG_NAME, "main").screenshot(str(target))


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
        driver.find_element(By.CSS_SELECTOR, "#catalogue tbody tr[data-id='Eva/12']").click()
        wait_for(driver, "return document.getElementById('texture').dataset.frame === '0'")
        wait_for(driver, "return document.getElementById('mesh-stage').options.length === 2")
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
