"""The commissioning page in a real browser: headless Chromium (Debian's chromium + chromium-driver)
driven by Selenium through /usr/bin/chromedriver, against a real daemon on the emulated chip.

- the live value follows the emulator's pose (the emulated part is turned by a fixture);
- a zero-set from the page changes Modbus input register 2 (read by a real pymodbus client), and the
  same click without the token is refused (403) and changes nothing;
- the page shows the fault when the emulated chip is disconnected and is correct again after it.

Selenium blocks, so each browser call runs in a thread while the daemon runs on the test's loop.
With GATEWAYD_WEB_SCREENSHOTS=DIR the tests also write the docs' screenshots (web-level.png,
web-tumble.png, web-fault.png) there.
"""

from __future__ import annotations

import asyncio
import os
import shutil
import tempfile
from collections.abc import AsyncIterator, Callable
from pathlib import Path
from typing import Any

import pytest
from pymodbus.client import AsyncModbusTcpClient
from selenium import webdriver
from selenium.webdriver.chrome.service import Service
from selenium.webdriver.common.by import By

from gatewayd import geometry
from gatewayd.calibration.fixture import pose_rotation
from tests.helpers import free_port, stop_daemon
from tests.support.web import PITCH, ROLL, FixtureBus, config_text, start

CHROMIUM, CHROMEDRIVER = "/usr/bin/chromium", "/usr/bin/chromedriver"
FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
         "--disable-component-update", "--no-first-run", "--disable-sync", "--window-size=1280,1500")
SHOTS = os.environ.get("GATEWAYD_WEB_SCREENSHOTS")

pytestmark = pytest.mark.skipif(
    not (os.path.exists(CHROMIUM) and os.path.exists(CHROMEDRIVER)),
    reason="headless browser tests need Debian's chromium and chromium-driver "
           "(apt-get install chromium chromium-driver; .ci/run installs them)")


class Browser:
    """The few Selenium calls the tests need, each in a worker thread."""

    def __init__(self, driver: Any) -> None:
        self.driver = driver

    async def get(self, url: str) -> None:
        await asyncio.to_thread(self.driver.get, url)

    def _el(self, element_id: str) -> Any:
        return self.driver.find_element(By.ID, element_id)

    async def text(self, element_id: str) -> str:
        return await asyncio.to_thread(lambda: self._el(element_id).text)

    async def shown(self, element_id: str) -> bool:
        return await asyncio.to_thread(lambda: self._el(element_id).is_displayed())

    async def click(self, element_id: str) -> None:
        await asyncio.to_thread(lambda: self._el(element_id).click())

    async def type(self, element_id: str, text: str) -> None:
        def do() -> None:
            e = self._el(element_id)
            e.clear()
            e.send_keys(text)

        await asyncio.to_thread(do)

    async def until(self, cond: Callable[[], Any], timeout: float, what: str) -> Any:
        """Poll an async ``cond`` until truthy; AssertionError naming ``what`` (with the last value)."""
        loop = asyncio.get_running_loop()
        end, last = loop.time() + timeout, None
        while loop.time() < end:
            last = await cond()
            if last:
                return last
            await asyncio.sleep(0.1)
        raise AssertionError(f"{what}: not within {timeout} s (last: {last!r})")

    async def number(self, element_id: str) -> float | None:
        try:
            return float(await self.text(element_id))
        except ValueError:
            return None

    async def screenshot(self, name: str, scroll_to: str | None = None) -> None:
        if not SHOTS:
            return

        def do() -> None:
            if scroll_to:
                self.driver.execute_script("document.getElementById(arguments[0]).scrollIntoView()",
                                           scroll_to)
            Path(SHOTS).mkdir(parents=True, exist_ok=True)
            self.driver.save_screenshot(str(Path(SHOTS) / name))

        await asyncio.sleep(1.2)  # a second of chart and a status block on the page
        await asyncio.to_thread(do)


@pytest.fixture
async def browser() -> AsyncIterator[Browser]:
    profile = tempfile.mkdtemp(prefix="gatewayd-chromium-")
    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for flag in (*FLAGS, f"--user-data-dir={profile}"):
        opts.add_argument(flag)
    driver = await asyncio.to_thread(webdriver.Chrome, service=Service(executable_path=CHROMEDRIVER),
                                     options=opts)
    try:
        yield Browser(driver)
    finally:
        await asyncio.to_thread(driver.quit)
        shutil.rmtree(profile, ignore_errors=True)


async def test_live_value_follows_the_emulators_pose(tmp_path: Path, browser: Browser) -> None:
    rig = FixtureBus(PITCH, ROLL)
    d, task, web = await start(config_text(tmp_path, free_port(), writes=False), open_bus=rig)
    try:
        await browser.get(web.url)
        # ideal errors: one sample's noise is ~0.01 deg; the page shows 3 decimals
        await browser.until(lambda: near(browser, "slope-long", PITCH, 0.05), 15.0, "pitch shown")
        await browser.until(lambda: near(browser, "slope-lat", ROLL, 0.05), 5.0, "roll shown")
        assert await browser.text("valid") == "valid"
        await browser.screenshot("web-level.png")
        rig.turn(geometry.pose_matrix(-7.0, 12.0)[0])
        await browser.until(lambda: near(browser, "slope-long", -7.0, 0.05), 10.0, "new pitch shown")
        await browser.until(lambda: near(browser, "slope-lat", 12.0, 0.05), 5.0, "new roll shown")
        # the tumble guide on the same live stream: the part placed at position 0 of the 4-point tumble
        rig.turn(pose_rotation("0", 2), 0.5)
        await browser.until(lambda: contains(browser, "tumble-pose", "from 0"), 10.0, "tumble pose")
        await browser.until(lambda: contains(browser, "tumble-pose", "in position"), 10.0, "in position")
        await browser.until(lambda: contains(browser, "tumble-still", "still"), 10.0, "still")
        assert await browser.text("tumble-next") == "0"
    finally:
        await stop_daemon(d, task)


async def test_guided_tumble_from_the_page(tmp_path: Path, browser: Browser) -> None:
    """Start, four positions recorded by clicking (the fixture turned to each), the result shown and
    stored: the buttons are live because the command layer has tumble_start/_step/_cancel."""
    from gatewayd.calibration import store

    rig = FixtureBus(0.0, 0.0, errors={"accel_bias_mg": (6.0, -4.0, 0.0)})
    d, task, web = await start(config_text(tmp_path, free_port(), writes=True), open_bus=rig)
    token = (tmp_path / "web-token").read_text().strip()
    try:
        await browser.get(web.url)
        await browser.until(lambda: contains(browser, "tumble-next", "0"), 15.0, "guide loaded")
        assert await asyncio.to_thread(lambda: browser._el("tumble-step").is_enabled())
        await browser.type("token", token)
        await browser.click("token-save")
        await browser.click("tumble-start")
        await browser.until(lambda: contains(browser, "msg", "tumble_start: done"), 5.0, "started")
        for i, name in enumerate(("0", "90", "180", "270")):
            rig.turn(pose_rotation(name, 2), 0.3)
            await browser.until(lambda: contains(browser, "tumble-pose", "in position"), 10.0, "in position")
            await browser.until(lambda: contains(browser, "tumble-still", "still"), 10.0, "still")
            if i == 2:  # two done, the third in place: the docs' screenshot of a tumble step
                await browser.screenshot("web-tumble.png", scroll_to="commission")
            await browser.click("tumble-step")
            count = f"{i + 1}/4"
            await browser.until(lambda c=count: contains(browser, "tumble-count", c), 25.0, f"step {name}")
        text = await browser.until(lambda: browser.text("tumble-result"), 5.0, "result shown")
        quality = text.split("quality ")[1].split(",")[0]
        assert quality in ("GOOD", "OK"), text
        residual = float(text.split("residual ")[1].split(" mg")[0])
        assert 0.0 <= residual < 1.0, text  # a linear emulated element: the residual is noise
        assert await browser.text("tumble-next") == "all done"
        rec = store.load(tmp_path)
        assert rec is not None and rec.method == "tumble4" and rec.quality == quality
        assert abs(rec.accel.bias_g[0] * 1e3 - 6.0) < 0.3 and abs(rec.accel.bias_g[1] * 1e3 + 4.0) < 0.3
    finally:
        await stop_daemon(d, task)


async def near(b: Browser, element_id: str, value: float, tol: float) -> bool:
    x = await b.number(element_id)
    return x is not None and abs(x - value) < tol


async def contains(b: Browser, element_id: str, text: str) -> bool:
    return text in await b.text(element_id)


async def read_reg2(c: AsyncModbusTcpClient) -> int:
    rr = await c.read_input_registers(2, count=1, device_id=1)
    assert not rr.isError(), rr
    v = rr.registers[0]
    return v - 0x10000 if v >= 0x8000 else v  # int16, 0.01 deg


async def test_zero_set_from_the_page_changes_modbus_register_2(tmp_path: Path, browser: Browser) -> None:
    mb_port = free_port()
    d, task, web = await start(config_text(tmp_path, free_port(), writes=True, modbus_port=mb_port))
    token = (tmp_path / "web-token").read_text().strip()
    client = AsyncModbusTcpClient("127.0.0.1", port=mb_port, timeout=1, retries=0)
    try:
        for _ in range(50):
            if await client.connect():
                break
            await asyncio.sleep(0.1)
        before = await read_reg2(client)
        assert abs(before - ROLL * 100) <= 5, before  # -3 deg = -300 counts, noise ~1 count
        await browser.get(web.url)
        await browser.until(lambda: near(browser, "slope-lat", ROLL, 0.05), 15.0, "roll shown")
        await browser.click("zero-both")  # no token yet
        await browser.until(lambda: contains(browser, "msg", "refused (403)"), 5.0, "403 shown")
        await asyncio.sleep(0.3)
        assert abs(await read_reg2(client) - before) <= 5  # refused: nothing changed
        await browser.type("token", token)
        await browser.click("token-save")
        await browser.click("zero-both")
        await browser.until(lambda: contains(browser, "msg", "zero_set: done"), 5.0, "zero-set done")
        loop = asyncio.get_running_loop()
        end = loop.time() + 5.0
        while abs(after := await read_reg2(client)) > 5 and loop.time() < end:
            await asyncio.sleep(0.05)
        assert abs(after) <= 5, after  # zero within the noise of the 0.5 s teach window
        await browser.until(lambda: near(browser, "slope-lat", 0.0, 0.05), 5.0, "page reads zero")
    finally:
        client.close()
        await stop_daemon(d, task)


async def test_page_shows_the_fault_and_recovers(tmp_path: Path, browser: Browser) -> None:
    rig = FixtureBus(PITCH, ROLL)
    d, task, web = await start(config_text(tmp_path, free_port(), writes=False), open_bus=rig)
    try:
        await browser.get(web.url)
        await browser.until(lambda: near(browser, "slope-long", PITCH, 0.05), 15.0, "pitch shown")
        assert not await browser.shown("fault")
        faults = rig.bus.faults(d.config.sensor.address)
        faults.disconnect()
        await browser.until(lambda: browser.shown("fault"), 5.0, "fault banner")
        assert "Sensor fault" in await browser.text("fault")
        assert await browser.text("valid") == "INVALID"
        assert await browser.text("state-badge") == "FAULT"
        assert "SENSOR_FAULT" in await browser.text("flags")
        assert await browser.text("slope-long") == "-"  # no stale number shown as if it were live
        await browser.screenshot("web-fault.png")
        faults.reconnect()
        await browser.until(lambda: valid_without_fault(browser), 15.0, "valid again")
        await browser.until(lambda: near(browser, "slope-long", PITCH, 0.05), 5.0, "pitch again")
        await browser.until(lambda: contains(browser, "episodes", "cleared after"), 5.0, "episode listed")
    finally:
        await stop_daemon(d, task)


async def valid_without_fault(b: Browser) -> bool:
    return await b.text("valid") == "valid" and not await b.shown("fault")
