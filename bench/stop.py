"""Benchmark STOP during trials: from the operator's press to the arm at rest.

The console runs as users run it (``detect2grasp serve``, the simulated robot in real time, a process of its own).
In alternating rounds, each press falls at a random point of a running trial (the arm on its way, searching or
servoing):
- ``page``: the console's page in headless Chromium, its STOP button pressed with the mouse (held 100 ms).
  Chromium draws the 3D view with software WebGL here (SwiftShader, no GPU), and the page shares its main thread
  with that view: the worst case, a tablet or laptop without a usable GPU. With ``--view focus`` the 3D view looks
  closely at the target berry, the slowest view to draw here.
- ``api``: an HTTP client posts ``/api/stop`` at the same point of a trial (the baseline: no page).

Per press: the press to the request leaving the browser (the page's own delay), and the press to STOP's answer
(``POST /api/stop`` answers once the arm is at rest). Reported: the median and 95th percentile of each over all
presses, and the page's median over the API's.

Run: ``.venv/bin/python bench/stop.py [--presses 8] [--view overview|focus] [--json OUT]``
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import random
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path[:] = [p for p in sys.path if Path(p).resolve() != Path(__file__).resolve().parent]

import httpx  # noqa: E402
from tqdm import tqdm  # noqa: E402

_spec = importlib.util.spec_from_file_location("bench_console", Path(__file__).with_name("console.py"))
assert _spec is not None and _spec.loader is not None
console_bench = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(console_bench)

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
]  # fmt: skip


PRESS_MS = 100
"""How long the bench holds the button down, as a person's press does (50-150 ms); STOP counts from the press."""


def wait_state(c: httpx.Client, check: Any, what: str, timeout_s: float = 120.0) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    while not check(state := c.get("/api/state").json()):
        if time.monotonic() > deadline:
            raise RuntimeError(f"waited {timeout_s:.0f} s for {what}; the console says {state['state']}")
        time.sleep(0.05)
    return state


def start_trial(c: httpx.Client, ripe: list[str], turn: int) -> str:
    """Plan the ripe berries in turn, from ``turn`` on, until one has a plan; approve it. Returns the berry."""
    for k in range(len(ripe)):
        berry = ripe[(turn + k) % len(ripe)]
        r = c.post("/api/targets", json={"berry_id": berry})
        r.raise_for_status()
        plan = r.json()
        if plan["status"] == "proposed":
            c.post(f"/api/plans/{plan['id']}/approve").raise_for_status()
            return berry
    raise RuntimeError("no reachable ripe berry to run a trial on")


def percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, round(q * (len(ordered) - 1)))]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--presses", type=int, default=8, help="presses per method (default 8)")
    ap.add_argument("--view", choices=("overview", "focus"), default="overview", help="the page's 3D view")
    ap.add_argument("--seed", type=int, default=0, help="seeds when in a trial each press falls")
    ap.add_argument("--json", type=Path, help="also write the presses and the summary here")
    args = ap.parse_args()
    if not shutil.which(CHROMIUM):
        sys.exit(f"{CHROMIUM} is needed (apt-get install chromium); this benchmark drives the real page")
    from playwright.sync_api import sync_playwright

    rng = random.Random(args.seed)
    data_dir = Path(tempfile.mkdtemp(prefix="bench-stop-"))
    proc, url = console_bench.start_server(data_dir)
    presses: list[dict[str, Any]] = []
    try:
        with (
            httpx.Client(base_url=url, headers=console_bench.AUTH, timeout=60) as c,
            sync_playwright() as pw,
        ):
            browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
            page = browser.new_page(viewport={"width": 1400, "height": 860})
            page.set_default_timeout(120_000)
            page.goto(f"{url}/?token={console_bench.TOKEN}")
            wait_state(c, lambda s: s["viewers"] >= 1, "the page's 3D view to connect")
            berries = c.post("/api/scan").json()["berries"]
            ripe = [b["id"] for b in sorted(berries, key=lambda b: -b["confidence"]) if b["ripe"]]
            page.wait_for_selector("#berries tbody tr")
            box = page.get_by_test_id("stop").bounding_box()
            assert box is not None
            page.mouse.move(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)  # the pointer rests on STOP
            order = ["page", "api"] * args.presses
            for turn, method in enumerate(tqdm(order, desc=f"STOP presses ({args.view} view)", unit="press")):
                wait_state(c, lambda s: not s["busy"] and not s["arm_moving"], "the arm to be back and still")
                berry = start_trial(c, ripe, turn)
                if args.view == "focus":
                    c.post("/api/view/focus", json={"berry_id": berry}).raise_for_status()
                wait_state(c, lambda s: s["arm_moving"], "the trial to move the arm")
                time.sleep(rng.uniform(0.3, 3.0))  # somewhere in the move, the search or the servo
                before = c.get("/api/state").json()
                if method == "page":
                    with page.expect_response(lambda r: r.url.endswith("/api/stop")) as answer:
                        pressed = time.time()
                        page.mouse.down()
                        page.wait_for_timeout(PRESS_MS)
                        page.mouse.up()
                    response = answer.value
                    timing = response.request.timing  # the browser's clock: ms since the epoch, then offsets
                    sent_s = timing["startTime"] / 1000 - pressed
                    answered_s = (timing["startTime"] + timing["responseStart"]) / 1000 - pressed
                    after = response.json()
                else:
                    pressed = time.time()
                    r = c.post("/api/stop")
                    answered_s, sent_s = time.time() - pressed, 0.0
                    after = r.json()
                presses.append(
                    {
                        "method": method,
                        "sent_s": sent_s,
                        "answered_s": answered_s,
                        "state_before": before["state"],
                        "moving_before": before["arm_moving"],
                        "moving_after": after["arm_moving"],
                    }
                )
                c.post("/api/view/overview").raise_for_status()
                back = c.post("/api/retreat")  # 409 when there is nothing to back out of (the trial had ended)
                if back.status_code != 409:
                    back.raise_for_status()
            browser.close()
    finally:
        proc.terminate()
        proc.wait(timeout=30)
        shutil.rmtree(data_dir, ignore_errors=True)

    summary: dict[str, Any] = {"view": args.view, "presses_per_method": args.presses}
    print(f"\nSTOP during trials, {args.presses} presses each, the page's 3D view: {args.view}")
    print(f"{'method':<6} {'sent, median / p95':>22} {'arm at rest, median / p95':>28} {'moving before':>14}")
    for method in ("page", "api"):
        rows = [p for p in presses if p["method"] == method]
        sent = [p["sent_s"] * 1000 for p in rows]
        done = [p["answered_s"] * 1000 for p in rows]
        moving = sum(bool(p["moving_before"]) for p in rows)
        still = all(p["moving_after"] is False for p in rows)
        summary[method] = {
            "sent_ms_median": statistics.median(sent),
            "sent_ms_p95": percentile(sent, 0.95),
            "at_rest_ms_median": statistics.median(done),
            "at_rest_ms_p95": percentile(done, 0.95),
            "moving_before": moving,
            "all_at_rest_after": still,
        }
        sent_text = "-" if method == "api" else f"{statistics.median(sent):.0f} / {percentile(sent, 0.95):.0f} ms"
        rest_text = f"{statistics.median(done):.0f} / {percentile(done, 0.95):.0f} ms"
        print(f"{method:<6} {sent_text:>22} {rest_text:>28} {moving:>8} of {len(rows)}")
        if not still:
            print(f"  {method}: the arm was still moving when STOP answered in some presses")
    ratio = summary["page"]["at_rest_ms_median"] / summary["api"]["at_rest_ms_median"]
    summary["page_over_api_median"] = ratio
    print(f"page / api, median time to the arm at rest: {ratio:.2f}")
    if args.json:
        args.json.write_text(json.dumps({"summary": summary, "presses": presses}, indent=2) + "\n")


if __name__ == "__main__":
    main()
