"""Benchmark reading a season's trials: what the console's page reads after every trial, against a data directory
of thousands of trials.

Fills a fresh store (a temporary directory) with N trials as a console leaves them: each finished, a third failed
with the robot's cause, a tenth of those reviewed by an operator, 30 keyframe rows each. A copy of it without the
indexes on failure_tags and trials (as stores were before them) is the baseline, read side by side. Times, as the
median of ``--repeats`` runs:
- every trial (``GET /api/trials`` without parameters), with the indexes and without;
- what the page reads after each trial now (the newest 100 trials, the newest 100 failures to review, their counts
  and the summary), against what it read before (every trial, and the summary's own walk over them all again,
  without the indexes);
with the kilobytes of JSON each sends, and compressed as the console sends it to a browser (gzip, level 9:
starlette's GZipMiddleware).

Run: ``.venv/bin/python bench/trials.py [--trials 2000,10000] [--repeats 5]``.
"""

from __future__ import annotations

import argparse
import gzip
import json
import shutil
import sqlite3
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

sys.path[:] = [p for p in sys.path if Path(p).resolve() != Path(__file__).resolve().parent]

from server.store import Store, now_iso  # noqa: E402

KEYFRAMES_PER_TRIAL = 30
CALIBRATION = {"file": "data/base_camera.json", "made_at": "2026-12-24T00:00:00+00:00", "rms_m": 0.0005, "n_used": 23}


def fill(store: Store, n: int) -> None:
    """N trials written in one transaction (filling is not what is measured)."""
    run = store.new_run("sim", "base", 1)
    db = sqlite3.connect(store.path)
    with db:
        for i in range(n):
            failed = i % 3 == 0
            cur = db.execute(
                "INSERT INTO trials (run_id, berry_id, plan_id, scene, status, started_at, finished_at, "
                "time_to_reach_s, final_error_m, detail, base_calibration) "
                "VALUES (?, ?, ?, 'base', ?, ?, ?, ?, ?, ?, ?)",
                (run, f"b{i % 40}", f"p{i}", "failed" if failed else "succeeded", now_iso(), now_iso(),
                 None if failed else 3.2, 0.004, "selected berry between the fingers", json.dumps(CALIBRATION)),
            )  # fmt: skip
            trial = cur.lastrowid
            if failed:
                db.execute(
                    "INSERT INTO failure_tags (trial_id, cause, note, source, author, created_at) "
                    "VALUES (?, 'occlusion', '', 'auto', 'detect2grasp', ?)",
                    (trial, now_iso()),
                )
                if i % 30 == 0:
                    db.execute(
                        "INSERT INTO failure_tags (trial_id, cause, note, source, author, created_at) "
                        "VALUES (?, 'collision', 'leaf', 'operator', 'operator', ?)",
                        (trial, now_iso()),
                    )
            db.executemany(
                "INSERT INTO keyframes (trial_id, idx, path, time_s, boxes) VALUES (?, ?, ?, ?, '[]')",
                [(trial, k, f"keyframes/{trial}/{k:05d}.jpg", 0.2 * k) for k in range(KEYFRAMES_PER_TRIAL)],
            )
    db.close()


def median_ms(fn: Callable[[], Any], repeats: int) -> tuple[float, Any]:
    times, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return 1000 * statistics.median(times), out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--trials", default="2000,10000", help="Store sizes, comma separated.")
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    print(f"{'trials':>7} | {'what':<44} | {'median ms':>9} | {'JSON KB':>8} | {'gzip KB':>8}")
    for n in (int(x) for x in args.trials.split(",")):
        with tempfile.TemporaryDirectory() as tmp:
            store = Store(Path(tmp) / "now")
            fill(store, n)
            (Path(tmp) / "before").mkdir()
            shutil.copy(store.path, Path(tmp) / "before" / store.path.name)
            before = Store(Path(tmp) / "before")
            with sqlite3.connect(before.path) as db:  # opening it made them: the baseline goes without
                db.execute("DROP INDEX failure_tags_by_trial")
                db.execute("DROP INDEX trials_by_berry")

            def page_now(store: Store = store) -> list[Any]:  # with the two counts the page reads too
                return [
                    store.trials(limit=100),
                    store.count_trials(),
                    store.trials(limit=100, to_review=True),
                    store.count_trials(to_review=True),
                    store.summary(),
                ]

            def page_before(store: Store = before) -> list[Any]:  # every trial, and the summary walked them again
                return [store.trials(), store.trials()]

            rows: list[tuple[str, Callable[[], Any]]] = [
                ("every trial", store.trials),
                ("every trial, without the indexes (baseline)", before.trials),
                ("the page after a trial, now", page_now),
                ("the page after a trial, before (baseline)", page_before),
            ]
            for what, fn in rows:
                ms, out = median_ms(fn, args.repeats)
                sent = json.dumps(out).encode()
                kb, gz = len(sent) / 1024, len(gzip.compress(sent, compresslevel=9)) / 1024
                print(f"{n:>7} | {what:<44} | {ms:>9.1f} | {kb:>8.0f} | {gz:>8.0f}")


if __name__ == "__main__":
    main()
