"""Benchmark the 3D view's frames in a browser without a GPU: the scan's point cloud thinned against every point.

The console runs as users run it (``detect2grasp serve``, the simulated robot, a process of its own), once with the
point cloud thinned to one point in each 5 mm cube (the default, ``--cloud-voxel-mm 5``) and once with every point
(``--cloud-voxel-mm 0``), in alternating order over the repeats. Each time the page opens in headless Chromium, whose
WebGL is software (SwiftShader) here: the worst case, a tablet or laptop without a usable GPU. After a scan the
page's 3D view is timed from its own animation frames for ``--seconds``, in the overview and then looking closely at
a berry, while a mouse wheel zooms it a little in and out at every frame (the view draws on demand: with nothing
changing it does not draw). The page shares its main thread with the view, so a slow frame also holds up the page's
buttons.

Reported: each setting's points and median frame time per view (medians over repeats), and the thinned setting's
frame time over every point's within each repeat (median over repeats), which a busy host changes less.

Run: ``.venv/bin/python bench/scene.py [--repeats 3] [--seconds 6]``
"""

from __future__ import annotations

import argparse
import importlib.util
import itertools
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

_spec = importlib.util.spec_from_file_location("bench_stop", Path(__file__).with_name("stop.py"))
assert _spec is not None and _spec.loader is not None
stop_bench = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(stop_bench)
console_bench = stop_bench.console_bench

SETTINGS = {"thinned 5 mm": "5", "every point": "0"}
"""The settings compared, by their ``--cloud-voxel-mm``."""

FRAME_TIMES = """(body, s) => new Promise(done => {
  const canvas = [...document.querySelectorAll("canvas")].sort((a, b) => b.width * b.height - a.width * a.height)[0];
  const r = canvas.getBoundingClientRect(), at = {clientX: r.x + r.width / 2, clientY: r.y + r.height / 2};
  const times = [], start = performance.now();
  const tick = now => {
    times.push(now);
    // A small zoom in and out, as an operator's mouse wheel: the view draws on demand, so something must change.
    canvas.dispatchEvent(new WheelEvent("wheel", {...at, deltaY: times.length % 2 ? 1 : -1, bubbles: true}));
    if (now - start < s * 1000) requestAnimationFrame(tick); else done(times);
  };
  requestAnimationFrame(tick);
})"""
"""The page's animation frames in the 3D view's document for ``s`` seconds, the view zoomed a little in and out at
each: their timestamps (ms)."""


def frame_ms(frame: Any, seconds: float) -> float:
    """The median interval between the 3D view's animation frames over ``seconds``."""
    stamps = frame.locator("body").evaluate(FRAME_TIMES, seconds)
    gaps = [b - a for a, b in itertools.pairwise(stamps)]
    return float(statistics.median(gaps))


def one_round(browser: Any, voxel_mm: str, seconds: float) -> dict[str, float]:
    """One console with ``--cloud-voxel-mm voxel_mm``: the 3D view's frame times after a scan, in the overview and close
    on a berry, and how many points its cloud draws (GET /api/state's ``cloud_points``)."""
    data_dir = Path(tempfile.mkdtemp(prefix="bench-scene-"))
    proc, url = console_bench.start_server(data_dir, options=("--cloud-voxel-mm", voxel_mm))
    try:
        with httpx.Client(base_url=url, headers=console_bench.AUTH, timeout=120) as c:
            page = browser.new_page(viewport={"width": 1400, "height": 860})
            page.set_default_timeout(120_000)
            page.goto(f"{url}/?token={console_bench.TOKEN}")
            stop_bench.wait_state(c, lambda s: s["viewers"] >= 1, "the page's 3D view to connect")
            berries = c.post("/api/scan").json()["berries"]
            page.wait_for_selector("#berries tbody tr")
            time.sleep(3.0)  # the cloud and the spheres reach the view
            scene = page.frame_locator("#scene")
            out = {"points": float(c.get("/api/state").json()["cloud_points"]), "overview_ms": frame_ms(scene, seconds)}
            target = max(berries, key=lambda b: (b["ripe"], b["confidence"]))
            c.post("/api/view/focus", json={"berry_id": target["id"]}).raise_for_status()
            time.sleep(3.0)
            out["focus_ms"] = frame_ms(scene, seconds)
            page.close()
        return out
    finally:
        proc.terminate()
        proc.wait(timeout=30)
        shutil.rmtree(data_dir, ignore_errors=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=3, help="rounds of both settings (default 3)")
    ap.add_argument("--seconds", type=float, default=6.0, help="how long each view is timed (default 6)")
    args = ap.parse_args()
    if not shutil.which(stop_bench.CHROMIUM):
        sys.exit(f"{stop_bench.CHROMIUM} is needed (apt-get install chromium); this benchmark drives the real page")
    from playwright.sync_api import sync_playwright

    rounds: list[dict[str, dict[str, float]]] = []
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=stop_bench.CHROMIUM, args=stop_bench.CHROMIUM_ARGS)
        for r in tqdm(range(args.repeats), desc="rounds of both settings", unit="round"):
            names = list(SETTINGS) if r % 2 == 0 else list(SETTINGS)[::-1]
            rounds.append({name: one_round(browser, SETTINGS[name], args.seconds) for name in names})
        browser.close()
    points = {name: int(rounds[0][name]["points"]) for name in SETTINGS}

    print(f"\nThe 3D view's frames in headless Chromium (software WebGL), seed 1's scan, {args.repeats} rounds")
    print(f"{'setting':<14} {'points':>8} {'overview, ms a frame':>22} {'close view, ms a frame':>24}")
    for name in SETTINGS:
        over = statistics.median(r[name]["overview_ms"] for r in rounds)
        close = statistics.median(r[name]["focus_ms"] for r in rounds)
        print(f"{name:<14} {points[name]:>8} {over:>22.0f} {close:>24.0f}")
    thin, every = SETTINGS
    for view in ("overview_ms", "focus_ms"):
        ratio = statistics.median(r[thin][view] / r[every][view] for r in rounds)
        print(f"{thin} / {every}, {view.split('_')[0]}: {ratio:.2f} (median over rounds of the ratio within each)")


if __name__ == "__main__":
    main()
