"""GET /dashboard in real headless chromium against the real service: the page loads, shows the bundle,
updates after steer requests (decisions with their narrations and chosen index, latency lines for
every stage, request rate), logs no console errors, and leaves a screenshot for people to look at."""

from __future__ import annotations

import base64
import os
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
SCREENSHOT = Path(os.environ.get("FOREWARN_SCREENSHOT", REPO / "bench" / "results" / "dashboard.png"))
TASKS = ["pick up the cup by the handle", "lift the cup without touching the handle",
         "hand me the cup so that I can hold its handle", "grasp the cup by its rim"]


# what a reader sees, read in one go: the page re-renders on every poll, so element handles go stale
READ_PAGE = """
const text = id => document.getElementById(id).textContent;
return {
  status: text("status"), bundle: text("bundle"), server: text("server"),
  service: Object.fromEntries([...document.querySelectorAll("#service dt")]
                              .map(dt => [dt.textContent, dt.nextElementSibling && dt.nextElementSibling.textContent])),
  rate: text("t-rate"), batch: text("t-batch"), p95: text("t-p95"),
  series: Object.fromEntries([...document.querySelectorAll("#chart-latency path[data-series]")]
                             .map(p => [p.dataset.series, p.getAttribute("d")])),
  rateSeries: [...document.querySelectorAll("#chart-rate path[data-series]")].map(p => p.dataset.series),
  stageCounts: Object.fromEntries([...document.querySelectorAll("#stage-table tr[data-stage]")]
                                  .map(r => [r.dataset.stage, Number(r.cells[1].textContent)])),
  decisions: [...document.querySelectorAll("#decisions details")].map(d => ({
    request_id: d.dataset.requestId, chosen: d.dataset.chosen, abstain: d.dataset.abstain,
    task: d.querySelector(".task").textContent,
    rows: [...d.querySelectorAll("table.cands tbody tr")].map(r => ({
      index: r.dataset.index, chosen: r.classList.contains("chosen"),
      narration: r.querySelector("td.narration").textContent}))})),
};
"""


def _page(driver) -> dict:
    return driver.execute_script(READ_PAGE)


def _full_page_png(driver) -> bytes:
    size = driver.execute_cdp_cmd("Page.getLayoutMetrics", {})["cssContentSize"]
    shot = driver.execute_cdp_cmd("Page.captureScreenshot", {
        "format": "png", "captureBeyondViewport": True,
        "clip": {"x": 0, "y": 0, "width": size["width"], "height": size["height"], "scale": 1}})
    return base64.b64decode(shot["data"])


def test_dashboard_updates_with_steer_decisions_and_logs_no_errors(chromium, live_service):
    from selenium.webdriver.common.by import By  # selenium is imported where the browser fixture ran
    from selenium.webdriver.support.ui import WebDriverWait

    driver, wait = chromium, WebDriverWait(chromium, 30, poll_frequency=0.2)
    driver.get(f"{live_service.url}/dashboard?interval=300")
    wait.until(lambda d: _page(d)["status"] == "ready" and _page(d)["bundle"] == live_service.info["bundle"]["id"])
    assert _page(driver)["server"] == live_service.info["server_id"]

    def steer(i: int) -> dict:
        r = live_service.client.post("/steer", json=live_service.steer_body(TASKS[i], n=12, k=3, seed=i))
        assert r.status_code == 200, r.text
        return r.json()

    answers = []
    with ThreadPoolExecutor(3) as pool:
        for wave in ([0, 1, 2], [3], [0, 1], [2]):  # waves of concurrent requests (the engine batches them)
            answers += pool.map(steer, wave)
            time.sleep(0.5)
    shown = {a["request_id"] for a in answers}
    wait.until(lambda d: shown <= {x["request_id"] for x in _page(d)["decisions"]})
    page = _page(driver)

    decisions = {d["request_id"]: d for d in page["decisions"]}
    for answer in answers:
        card = decisions[answer["request_id"]]
        assert card["chosen"] == str(answer["chosen"])
        assert card["abstain"] == str(answer["abstain"]).lower()
        assert [r["narration"] for r in card["rows"]] == [c["narration"] for c in answer["candidates"]]
        assert [r["index"] for r in card["rows"] if r["chosen"]] == [str(answer["chosen"])]
    assert page["decisions"][0]["request_id"] == answers[-1]["request_id"]  # newest first
    assert TASKS[2] in page["decisions"][0]["task"]
    assert page["service"]["device"] == live_service.info["device"]

    # one p50 and one p95 line per stage, the stage table counting every request
    for stage in ("queue", "aggregate", "world_model", "narrate", "verify", "total"):
        assert stage in answers[0]["timings_ms"]
        for q in ("p50", "p95"):
            assert page["series"][f"{stage} {q}"].startswith("M"), f"no {stage} {q} line"
        assert page["stageCounts"][stage] >= len(answers)
    assert page["rateSeries"] == ["requests/s"]
    assert float(page["rate"].removesuffix("/s")) > 0
    assert float(page["batch"]) >= 1.0
    assert page["p95"].endswith(("ms", " s"))

    # a legend entry hides and shows its stage's lines
    legend = '#legend button[data-stage="narrate"]'
    driver.find_element(By.CSS_SELECTOR, legend).click()
    assert "narrate p50" not in _page(driver)["series"]
    driver.find_element(By.CSS_SELECTOR, legend).click()
    assert "narrate p50" in _page(driver)["series"]

    errors = [e for e in driver.get_log("browser") if e["level"] == "SEVERE"]
    assert not errors, f"console errors: {errors}"

    SCREENSHOT.parent.mkdir(parents=True, exist_ok=True)
    SCREENSHOT.write_bytes(_full_page_png(driver))
    assert SCREENSHOT.stat().st_size > 10_000


def test_dashboard_asks_for_the_api_key_and_then_shows_the_service(chromium, start_service):
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import WebDriverWait

    service = start_service(zenoh=False, api_key="s3cret-key")
    driver, wait = chromium, WebDriverWait(chromium, 30, poll_frequency=0.2)
    try:
        driver.get(f"{service.url}/dashboard?interval=300")
        wait.until(lambda d: _page(d)["status"] == "API key needed")
        key_input = driver.find_element(By.ID, "key")
        assert key_input.is_displayed()
        key_input.send_keys("s3cret-key")
        driver.find_element(By.CSS_SELECTOR, "#auth button").click()
        wait.until(lambda d: _page(d)["status"] == "ready" and _page(d)["bundle"] == service.info["bundle"]["id"])
        assert not driver.find_element(By.ID, "auth").is_displayed()
        assert _page(driver)["service"]["auth"] == "bearer"
        # the only console errors are the refused /stats before the key was given
        errors = [e for e in driver.get_log("browser") if e["level"] == "SEVERE"]
        assert errors and all("/stats" in e["message"] and "401" in e["message"] for e in errors), errors
    finally:
        driver.execute_script("sessionStorage.clear()")
        service.close()
