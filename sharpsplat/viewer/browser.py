"""A headless Chromium that opens the viewer and takes screenshots (selenium + chromedriver):
what the browser test, the time-to-first-frame benchmark and the docs' screenshot use.

WebGL without a GPU runs on SwiftShader (Chromium's software renderer), switched on by the
flags below. The page is opened with ``?fixedDpr=1`` (viser otherwise lowers its resolution
when the frame rate drops, as it does on SwiftShader), the viewport is set exactly through the
DevTools protocol, and the browser's background network features are off (it talks to
127.0.0.1 only).

Needs ``selenium`` (the dev extra) and a Chromium with its chromedriver (Debian: the
``chromium`` and ``chromium-driver`` packages; ``scripts/setup`` installs them as root).
``SHARPSPLAT_CHROMIUM`` / ``SHARPSPLAT_CHROMEDRIVER`` name other binaries.
"""

from __future__ import annotations

import io
import os
import shutil
import time
from typing import Any

import numpy as np

__all__ = ["HeadlessBrowser", "find_chromium", "unavailable_reason"]

# WebGL without a GPU: ANGLE on Chromium's own SwiftShader (always there), or on Mesa's
# llvmpipe through EGL (where Mesa is installed; several times faster for big models here).
WEBGL_FLAGS = {
    "swiftshader": ("--use-angle=swiftshader", "--enable-unsafe-swiftshader"),
    "llvmpipe": ("--use-angle=gl-egl",),
    "gpu": (),  # Chromium's own choice: the GPU where there is one
}
_BROWSERS = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")
_FLAGS = (
    "--headless=new",
    "--no-sandbox",  # root in containers
    "--disable-dev-shm-usage",
    "--ignore-gpu-blocklist",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--disable-extensions",
    "--hide-scrollbars",
    "--mute-audio",
)

# Hides every element but the biggest canvas (the WebGL one): no GUI panel, no notices, no
# axes gizmo over the image, also for elements added later (a stylesheet rule; the canvas's own
# inline !important wins over it). A visible child of a hidden parent is shown.
_HIDE_OVERLAYS = """
const canvases = [...document.querySelectorAll('canvas')];
if (!canvases.length) return false;
const main = canvases.sort((a, b) => b.width * b.height - a.width * a.height)[0];
if (!document.getElementById('sharpsplat-hide')) {
  const style = document.createElement('style');
  style.id = 'sharpsplat-hide';
  style.textContent = 'body * { visibility: hidden !important; }';
  document.head.appendChild(style);
}
main.style.setProperty('visibility', 'visible', 'important');
return true;
"""


def find_chromium() -> tuple[str, str] | None:
    """(browser, chromedriver) paths, or None when either is missing."""
    browser = os.environ.get("SHARPSPLAT_CHROMIUM") or next(
        (p for p in map(shutil.which, _BROWSERS) if p), None
    )
    driver = os.environ.get("SHARPSPLAT_CHROMEDRIVER") or shutil.which("chromedriver")
    if not browser or not driver or not os.path.exists(browser) or not os.path.exists(driver):
        return None
    return browser, driver


def unavailable_reason() -> str | None:
    """Why a headless browser cannot run here (None when it can)."""
    try:
        import selenium  # noqa: F401
    except ImportError:
        return "selenium is not installed (pip install -e .[dev])"
    if find_chromium() is None:
        return (
            "no Chromium + chromedriver found (as root: scripts/setup --browser, or apt-get install "
            "chromium chromium-driver; or set SHARPSPLAT_CHROMIUM and SHARPSPLAT_CHROMEDRIVER)"
        )
    return None


class HeadlessBrowser:
    """A headless Chromium with a ``width`` x ``height`` CSS-pixel viewport at device pixel
    ratio 1 (so a screenshot has exactly that many pixels). Close it (or use ``with``).

    ``webgl``: "swiftshader" (default; or ``$SHARPSPLAT_BROWSER_WEBGL``), "llvmpipe" (Mesa) or
    "gpu" (see WEBGL_FLAGS). ``renderer()`` says which one the page got. ``frame_timeout``:
    seconds a page load or a screenshot may take (a screenshot waits for a frame).

    Raises:
        RuntimeError: no selenium / Chromium / chromedriver (the reason in the message).
    """

    def __init__(
        self, width: int, height: int, webgl: str | None = None, frame_timeout: float = 60.0
    ) -> None:
        webgl = webgl or os.environ.get("SHARPSPLAT_BROWSER_WEBGL", "swiftshader")
        if webgl not in WEBGL_FLAGS:
            raise ValueError(f"webgl must be one of {', '.join(WEBGL_FLAGS)}, got {webgl!r}")
        reason = unavailable_reason()
        if reason:
            raise RuntimeError(reason)
        from selenium import webdriver
        from selenium.webdriver.chrome.service import Service

        browser, driver = find_chromium()  # type: ignore[misc]
        options = webdriver.ChromeOptions()
        options.binary_location = browser
        for flag in (*_FLAGS, *WEBGL_FLAGS[webgl]):
            options.add_argument(flag)
        self.webgl = webgl
        options.add_argument(f"--window-size={int(width)},{int(height)}")
        self.width, self.height = int(width), int(height)
        self.driver: Any = webdriver.Chrome(options=options, service=Service(driver))
        # Also how long a screenshot may wait for its frame (minutes for 1M splats in software).
        self.driver.set_page_load_timeout(frame_timeout)
        self.driver.execute_cdp_cmd(
            "Emulation.setDeviceMetricsOverride",
            {"width": self.width, "height": self.height, "deviceScaleFactor": 1, "mobile": False},
        )

    def open(self, url: str) -> None:
        """Load the viewer at ``url`` (``?fixedDpr=1`` added: full resolution always)."""
        sep = "&" if "?" in url else "?"
        self.driver.get(f"{url.rstrip('/')}/{sep}fixedDpr=1")

    def hide_overlays(self, timeout: float = 30.0) -> None:
        """Hide everything over the WebGL canvas (panel, notices, axes gizmo), waiting for the
        canvas to exist.

        Raises:
            TimeoutError: no canvas within ``timeout`` seconds (the viewer did not load).
        """
        end = time.monotonic() + timeout
        while not self.driver.execute_script(_HIDE_OVERLAYS):
            if time.monotonic() >= end:
                raise TimeoutError(f"the page has no canvas after {timeout:g} s")
            time.sleep(0.1)

    def screenshot(self) -> np.ndarray:
        """[H, W, 3] float32 in [0, 1]: the viewport as it is now."""
        from PIL import Image

        png = self.driver.get_screenshot_as_png()
        img = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=np.float32) / 255.0
        return img

    def wait_until(self, predicate: Any, timeout: float, interval: float = 0.25) -> np.ndarray:
        """Screenshots until ``predicate(image)`` holds; returns that image. A screenshot the
        renderer is too busy to take counts as one that does not hold.

        Raises:
            TimeoutError: it did not hold within ``timeout`` seconds.
        """
        from selenium.common.exceptions import TimeoutException

        end = time.monotonic() + timeout
        while True:
            try:
                img = self.screenshot()
            except TimeoutException:  # a frame longer than chromedriver's 10 s (SwiftShader)
                img = None
            if img is not None and predicate(img):
                return img
            if time.monotonic() >= end:
                raise TimeoutError(f"the page did not show the expected frame in {timeout:g} s")
            time.sleep(interval)

    def renderer(self) -> str:
        """The page's WebGL renderer string (e.g. "ANGLE (... SwiftShader ...)")."""
        return str(
            self.driver.execute_script(
                "const g = document.createElement('canvas').getContext('webgl2');"
                "if (!g) return 'no WebGL 2';"
                "const e = g.getExtension('WEBGL_debug_renderer_info');"
                "return e ? g.getParameter(e.UNMASKED_RENDERER_WEBGL) : g.getParameter(g.RENDERER);"
            )
        )

    def console_errors(self) -> list[str]:
        """The page's console messages of level SEVERE."""
        try:
            logs = self.driver.get_log("browser")
        except Exception:  # not every driver keeps the log
            return []
        return [e.get("message", "") for e in logs if e.get("level") == "SEVERE"]

    def close(self) -> None:
        if self.driver is not None:
            try:
                self.driver.quit()
            finally:
                self.driver = None

    def __enter__(self) -> HeadlessBrowser:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
