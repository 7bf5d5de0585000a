"""The browser viewer in a real headless Chromium: the splats are drawn, one frustum per
captured view (viser's server-side scene), and the step slider changes the scene."""

from __future__ import annotations

import os
import shutil

import numpy as np
import pytest

pytestmark = pytest.mark.browser
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
ARGS = ["--no-sandbox", "--use-gl=angle", "--use-angle=swiftshader", "--enable-unsafe-swiftshader"]


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    from air_embodied.episode import EpisodeConfig, run_episode

    out = tmp_path_factory.mktemp("run") / "air"
    run_episode(
        EpisodeConfig(object="tall_box", planner="air", views=8, profile="smoke"),
        out,
        progress=False,
        log=lambda *a: None,
    )
    return out


def _shot(page, path) -> np.ndarray:
    from PIL import Image

    page.screenshot(path=str(path))
    return np.asarray(Image.open(path).convert("RGB")).astype(float)


@pytest.mark.slow
def test_the_viewer_draws_the_episode_in_a_real_browser(run_dir, tmp_path):
    pytest.importorskip("viser", reason="the viewer is an extra: pip install -e '.[viewer]'")
    sync = pytest.importorskip(
        "playwright.sync_api", reason="the browser tests drive Chromium with playwright: pip install -e '.[viewer]'"
    )
    if CHROMIUM is None:
        pytest.skip("the browser tests need Chromium (Debian: apt-get install chromium)")
    import json

    from air_embodied.viewer import Viewer

    v = Viewer(run_dir, port=0)
    try:
        n = len(json.loads((run_dir / "capture/transforms.json").read_text())["frames"])
        # one frustum per captured view, read through viser's scene
        assert all(v.server.scene.get_handle_by_name(f"/views/{i:03d}") is not None for i in range(n))
        assert v.server.scene.get_handle_by_name(f"/views/{n:03d}") is None
        # the last decision's target regions: one ray each
        log = [json.loads(x) for x in (run_dir / "agent/log.jsonl").read_text().splitlines()]
        targets = [r for r in log if r.get("event") == "decision"][-1]["understanding"]["targets"]
        rays = v.server.scene.get_handle_by_name("/agent/targets")
        assert (rays is None) == (not targets) and (rays is None or len(rays.points) == len(targets))
        with sync.sync_playwright() as p:
            b = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
            page = b.new_page(viewport={"width": 800, "height": 600})
            page.goto(f"http://127.0.0.1:{v.port}")
            page.wait_for_selector("canvas", timeout=60_000)
            page.wait_for_timeout(6000)
            full = _shot(page, tmp_path / "viewer.png")
            if os.environ.get("AIR_VIEWER_DOCS"):  # the image in docs/viewer.md is made here
                shutil.copy(tmp_path / "viewer.png", os.environ["AIR_VIEWER_DOCS"])
            # the splats are drawn: hiding them changes the object's region (the view's centre)
            model = v.server.scene.get_handle_by_name("/model")
            model.visible = False
            page.wait_for_timeout(3000)
            bare = _shot(page, tmp_path / "no_splats.png")
            model.visible = True
            c = (slice(200, 400), slice(150, 450))  # around the object, left of the panel
            # pixels that change: how large the object is on screen depends on where the
            # episode left it (a mean over the region was 0.7 levels for a lying box seen
            # past the frustums' images, 2+ for a standing one); 424 pixels changed there
            changed = int((np.abs(full[c] - bare[c]).max(-1) > 20).sum())
            assert changed > 150, changed
            # the slider scrubs: step 0 shows the 4 initial views only, and the picture changes
            page.wait_for_timeout(2000)
            before = _shot(page, tmp_path / "last_step.png")
            v.follow.value = False
            v.slider.value = 0
            v.show(0)
            page.wait_for_timeout(3000)
            first = _shot(page, tmp_path / "first_step.png")
            assert sum(h.visible for h in v.frustums.values()) == 4
            assert np.abs(first - before).mean() > 0.5
            b.close()
    finally:
        v.close()
