"""The trial store: SQLite (WAL) in the data directory, plus the tip-camera keyframes of each trial as JPEG.

Tables: runs (one per console start), berries, plans, trials, failure_tags (every tag ever given, with who,
when and whether it was automatic or an operator's; a trial's current tag is its newest), keyframes.
An operator's tag is their verdict: a cause says the trial failed so, even when the robot judged it a success, and
"no failure" (``cause`` None, stored as an empty cause) says it succeeded, even when the robot judged otherwise.
Each trial reads back with ``status`` (the robot's judgement, never changed) and ``outcome`` (the verdict that
counts: the operator's where there is one).
Everything survives a restart. One connection per call keeps it safe across the API's and the pipeline's
threads; WAL lets readers run while a trial writes.
"""

from __future__ import annotations

import contextlib
import json
import shutil
import sqlite3
import statistics
from collections.abc import Iterator
from contextlib import contextmanager
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, NoReturn

SCHEMA = """
CREATE TABLE IF NOT EXISTS runs (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    started_at TEXT NOT NULL, backend TEXT NOT NULL, scene TEXT NOT NULL, seed INTEGER NOT NULL
);
CREATE TABLE IF NOT EXISTS berries (
    run_id INTEGER NOT NULL REFERENCES runs(id), id TEXT NOT NULL,
    x REAL, y REAL, z REAL, confidence REAL, ripe INTEGER, state TEXT NOT NULL,
    PRIMARY KEY (run_id, id)
);
CREATE TABLE IF NOT EXISTS plans (
    run_id INTEGER NOT NULL REFERENCES runs(id), id TEXT NOT NULL, berry_id TEXT NOT NULL,
    status TEXT NOT NULL, reason TEXT, body TEXT NOT NULL, created_at TEXT NOT NULL,
    PRIMARY KEY (run_id, id)
);
CREATE TABLE IF NOT EXISTS trials (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    run_id INTEGER NOT NULL REFERENCES runs(id), berry_id TEXT NOT NULL, plan_id TEXT NOT NULL,
    scene TEXT NOT NULL, status TEXT NOT NULL, started_at TEXT NOT NULL, finished_at TEXT,
    time_to_reach_s REAL, final_error_m REAL, detail TEXT, base_calibration TEXT
);
CREATE TABLE IF NOT EXISTS failure_tags (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    trial_id INTEGER NOT NULL REFERENCES trials(id), cause TEXT NOT NULL, note TEXT NOT NULL DEFAULT '',
    source TEXT NOT NULL CHECK (source IN ('auto', 'operator')), author TEXT NOT NULL, created_at TEXT NOT NULL
);
CREATE TABLE IF NOT EXISTS keyframes (
    trial_id INTEGER NOT NULL REFERENCES trials(id), idx INTEGER NOT NULL, path TEXT NOT NULL,
    time_s REAL NOT NULL, boxes TEXT NOT NULL, PRIMARY KEY (trial_id, idx)
);
CREATE INDEX IF NOT EXISTS failure_tags_by_trial ON failure_tags (trial_id);
CREATE INDEX IF NOT EXISTS trials_by_berry ON trials (run_id, berry_id);
"""

FINISHED = ("succeeded", "failed", "aborted")
TO_REVIEW = (
    "status IN ('failed', 'aborted') AND NOT EXISTS "
    "(SELECT 1 FROM failure_tags f WHERE f.trial_id = trials.id AND f.source = 'operator')"
)
"""The trials an operator has yet to look at: failed or aborted by the robot's judgement, with no verdict of theirs."""
NO_FAILURE = ""
"""The cause stored for an operator's "it did not fail"; it reads back as None."""
ADDED_COLUMNS = {"trials": {"base_calibration": "TEXT"}, "runs": {"detector": "TEXT"}}
"""Columns added since the first schema: a store made before gains them when opened (older rows hold NULL)."""


def now_iso() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="milliseconds")


def outcome(status: str, current_tag: dict[str, Any] | None) -> str:
    """The verdict that counts for a trial the robot judged ``status``: the operator's newest tag decides (a cause:
    failed, or aborted for "aborted"; no cause: succeeded); without one, the robot's judgement."""
    if status not in FINISHED or current_tag is None or current_tag["source"] != "operator":
        return status
    if current_tag["cause"] is None:
        return "succeeded"
    return "aborted" if current_tag["cause"] == "aborted" else "failed"


class TrialNotFound(KeyError):
    pass


class StorageError(RuntimeError):
    """The data directory took no write: its disk full, its file system read-only or gone. Nothing else written
    before it is lost; the console says so (HTTP 507) and goes on."""


class Store:
    def __init__(self, data_dir: Path) -> None:
        self.data_dir = Path(data_dir)
        self.data_dir.mkdir(parents=True, exist_ok=True)
        self.path = self.data_dir / "detect2grasp.sqlite"
        self.keyframe_dir = self.data_dir / "keyframes"
        self.write_error: str | None = None
        """What the latest write the data directory refused failed with; None once one goes through again."""
        with self._write() as db:
            db.execute("PRAGMA journal_mode=WAL")
            db.executescript(SCHEMA)
            for table, columns in ADDED_COLUMNS.items():
                have = {r["name"] for r in db.execute(f"PRAGMA table_info({table})")}
                for name, kind in columns.items():
                    if name not in have:
                        db.execute(f"ALTER TABLE {table} ADD COLUMN {name} {kind}")

    @contextmanager
    def _connect(self) -> Iterator[sqlite3.Connection]:
        db = sqlite3.connect(self.path, timeout=10.0)
        db.row_factory = sqlite3.Row
        try:
            with db:
                yield db
        finally:
            db.close()

    @contextmanager
    def _write(self) -> Iterator[sqlite3.Connection]:
        """A connection for one write (a transaction): a write the disk refuses raises StorageError and is kept in
        ``write_error`` until a write goes through again."""
        try:
            with self._connect() as db:
                yield db
        except sqlite3.OperationalError as exc:  # "database or disk is full", "disk I/O error", "readonly database"
            self._write_failed(f"the trial store {self.path} took no write: {exc}", exc)
        self.write_error = None

    def _write_failed(self, message: str, exc: Exception) -> NoReturn:
        self.write_error = message
        raise StorageError(message) from exc

    # ------------------------------------------------------------------ writes
    def new_run(self, backend: str, scene: str, seed: int, detector: str | None = None) -> int:
        """A console's start: its backend, scene, seed and the detector's weights file, for telling runs apart."""
        with self._write() as db:
            cur = db.execute(
                "INSERT INTO runs (started_at, backend, scene, seed, detector) VALUES (?, ?, ?, ?, ?)",
                (now_iso(), backend, scene, seed, detector),
            )
            return int(cur.lastrowid or 0)

    def put_berries(self, run_id: int, berries: list[dict[str, Any]]) -> None:
        with self._write() as db:
            db.executemany(
                "INSERT INTO berries (run_id, id, x, y, z, confidence, ripe, state) VALUES (?, ?, ?, ?, ?, ?, ?, ?) "
                "ON CONFLICT (run_id, id) DO UPDATE SET x=excluded.x, y=excluded.y, z=excluded.z, "
                "confidence=excluded.confidence, ripe=excluded.ripe, state=excluded.state",
                [(run_id, b["id"], *b["p_base_m"], b["confidence"], int(b["ripe"]), b["state"]) for b in berries],
            )

    def put_plan(self, run_id: int, plan: dict[str, Any]) -> None:
        with self._write() as db:
            db.execute(
                "INSERT INTO plans (run_id, id, berry_id, status, reason, body, created_at) "
                "VALUES (?, ?, ?, ?, ?, ?, ?) "
                "ON CONFLICT (run_id, id) DO UPDATE SET status=excluded.status, body=excluded.body",
                (run_id, plan["id"], plan["berry_id"], plan["status"], plan["reason"], json.dumps(plan), now_iso()),
            )

    def start_trial(
        self, run_id: int, berry_id: str, plan_id: str, scene: str, base_calibration: dict[str, Any] | None = None
    ) -> int:
        """``base_calibration``: the base camera's calibration the trial's scan and plan used, as
        ``ConsoleService.base_calibration`` gives it (None: the pose the backend computes)."""
        with self._write() as db:
            cur = db.execute(
                "INSERT INTO trials (run_id, berry_id, plan_id, scene, status, started_at, base_calibration) "
                "VALUES (?, ?, ?, ?, 'running', ?, ?)",
                (
                    run_id,
                    berry_id,
                    plan_id,
                    scene,
                    now_iso(),
                    None if base_calibration is None else json.dumps(base_calibration),
                ),
            )
            return int(cur.lastrowid or 0)

    def finish_trial(
        self,
        trial_id: int,
        status: str,
        time_to_reach_s: float | None,
        final_error_m: float | None,
        detail: str,
        auto_cause: str | None,
    ) -> None:
        if status not in FINISHED:
            raise ValueError(f"a finished trial is one of {FINISHED}, not {status!r}")
        with self._write() as db:
            db.execute(
                "UPDATE trials SET status=?, finished_at=?, time_to_reach_s=?, final_error_m=?, detail=? WHERE id=?",
                (status, now_iso(), time_to_reach_s, final_error_m, detail, trial_id),
            )
            if auto_cause is not None:
                db.execute(
                    "INSERT INTO failure_tags (trial_id, cause, note, source, author, created_at) "
                    "VALUES (?, ?, ?, 'auto', 'detect2grasp', ?)",
                    (trial_id, auto_cause, detail, now_iso()),
                )

    def end_unfinished_trials(self, detail: str) -> list[int]:
        """End as aborted, with ``detail``, every trial still marked running: at a console's start those are the
        trials of one that stopped without finishing them (killed, or the power gone), which could otherwise be
        neither tagged nor counted. Returns their ids."""
        with self._connect() as db:
            ids = [r["id"] for r in db.execute("SELECT id FROM trials WHERE status='running' ORDER BY id")]
        for trial_id in ids:
            self.finish_trial(trial_id, "aborted", None, None, detail, "aborted")
        return ids

    def tag_failure(self, trial_id: int, cause: str | None, note: str, author: str = "operator") -> dict[str, Any]:
        """Record an operator's verdict: ``cause`` the failure they saw, or None for "it did not fail"."""
        with self._write() as db:
            db.execute(
                "INSERT INTO failure_tags (trial_id, cause, note, source, author, created_at) "
                "VALUES (?, ?, ?, 'operator', ?, ?)",
                (trial_id, NO_FAILURE if cause is None else cause, note, author, now_iso()),
            )
        return self.trial(trial_id)

    def add_keyframe(self, trial_id: int, idx: int, jpeg: bytes, time_s: float, boxes: list) -> Path:
        folder = self.keyframe_dir / str(trial_id)
        path = folder / f"{idx:05d}.jpg"
        try:
            folder.mkdir(parents=True, exist_ok=True)
            path.write_bytes(jpeg)
        except OSError as exc:  # ENOSPC, EROFS, EIO: no half-written picture is left behind
            with contextlib.suppress(OSError):
                path.unlink(missing_ok=True)
            self._write_failed(f"trial {trial_id}'s keyframes are not written to {folder}: {exc.strerror or exc}", exc)
        with self._write() as db:
            db.execute(
                "INSERT OR REPLACE INTO keyframes (trial_id, idx, path, time_s, boxes) VALUES (?, ?, ?, ?, ?)",
                (trial_id, idx, str(path.relative_to(self.data_dir)), time_s, json.dumps(boxes)),
            )
        return path

    # ------------------------------------------------------------------ reads
    def _trial_row(self, db: sqlite3.Connection, row: sqlite3.Row) -> dict[str, Any]:
        tags = db.execute(
            "SELECT cause, note, source, author, created_at FROM failure_tags WHERE trial_id=? ORDER BY id",
            (row["id"],),
        ).fetchall()
        history = [{**dict(t), "cause": t["cause"] or None} for t in tags]
        auto = next((t for t in history if t["source"] == "auto"), None)
        current = history[-1] if history else None
        n_frames = db.execute("SELECT COUNT(*) FROM keyframes WHERE trial_id=?", (row["id"],)).fetchone()[0]
        return {
            "id": row["id"],
            "run_id": row["run_id"],
            "berry_id": row["berry_id"],
            "plan_id": row["plan_id"],
            "scene": row["scene"],
            "status": row["status"],
            "started_at": row["started_at"],
            "finished_at": row["finished_at"],
            "time_to_reach_s": row["time_to_reach_s"],
            "final_error_m": row["final_error_m"],
            "detail": row["detail"],
            "outcome": outcome(row["status"], current),
            "outcome_source": "operator" if current is not None and current["source"] == "operator" else "robot",
            "failure": None
            if current is None or current["cause"] is None
            else {k: current[k] for k in ("cause", "note", "source")},
            "auto_cause": None if auto is None else auto["cause"],
            "failure_history": history,
            "keyframes": n_frames,
            "base_calibration": None if row["base_calibration"] is None else json.loads(row["base_calibration"]),
        }

    def trial(self, trial_id: int) -> dict[str, Any]:
        with self._connect() as db:
            row = db.execute("SELECT * FROM trials WHERE id=?", (trial_id,)).fetchone()
            if row is None:
                raise TrialNotFound(f"no trial {trial_id}")
            return self._trial_row(db, row)

    def trials(
        self,
        limit: int | None = None,
        before: int | None = None,
        to_review: bool = False,
        run_id: int | None = None,
    ) -> list[dict[str, Any]]:
        """Trials, oldest first: every one, or the newest ``limit`` of those with an id under ``before``.
        ``to_review``: only the trials that ended failed or aborted by the robot's judgement and that no operator
        has given a verdict on yet (the page's "failures to review"). ``run_id``: one console run's only."""
        where, args = self._where(to_review, run_id, before)
        sql = "SELECT * FROM trials" + where
        if limit is not None:  # the newest of them, given back oldest first as without a limit
            sql = f"SELECT * FROM ({sql} ORDER BY id DESC LIMIT ?) ORDER BY id"
            args.append(limit)
        else:
            sql += " ORDER BY id"
        with self._connect() as db:
            return [self._trial_row(db, r) for r in db.execute(sql, args).fetchall()]

    def free_bytes(self) -> int:
        """Free space on the data directory's disk, as this process may use it."""
        return shutil.disk_usage(self.data_dir).free

    def count_trials(self, to_review: bool = False, run_id: int | None = None) -> int:
        """How many trials the store holds (``to_review``, ``run_id``: of those ``trials`` would give)."""
        where, args = self._where(to_review, run_id)
        with self._connect() as db:
            return int(db.execute("SELECT COUNT(*) FROM trials" + where, args).fetchone()[0])

    @staticmethod
    def _where(to_review: bool, run_id: int | None, before: int | None = None) -> tuple[str, list[Any]]:
        """The WHERE clause (empty for none) and its arguments that pick trials for ``trials`` and ``count_trials``."""
        terms = [TO_REVIEW] if to_review else []
        args: list[Any] = []
        for term, value in (("run_id = ?", run_id), ("id < ?", before)):
            if value is not None:
                terms.append(term)
                args.append(value)
        return (" WHERE " + " AND ".join(terms) if terms else ""), args

    def has_run(self, run_id: int) -> bool:
        with self._connect() as db:
            return db.execute("SELECT 1 FROM runs WHERE id=?", (run_id,)).fetchone() is not None

    def latest_trial(self, run_id: int, berry_id: str) -> int | None:
        """The id of the newest trial on this berry in this run, or None."""
        with self._connect() as db:
            row = db.execute("SELECT MAX(id) FROM trials WHERE run_id=? AND berry_id=?", (run_id, berry_id)).fetchone()
        return None if row[0] is None else int(row[0])

    def berries(self, run_id: int) -> list[dict[str, Any]]:
        with self._connect() as db:
            rows = db.execute("SELECT * FROM berries WHERE run_id=? ORDER BY rowid", (run_id,)).fetchall()
        return [
            {
                "id": r["id"],
                "p_base_m": [r["x"], r["y"], r["z"]],
                "confidence": r["confidence"],
                "ripe": bool(r["ripe"]),
                "state": r["state"],
            }
            for r in rows
        ]

    def keyframes(self, trial_id: int | None = None) -> list[dict[str, Any]]:
        with self._connect() as db:
            q = (
                "SELECT * FROM keyframes"
                + (" WHERE trial_id=?" if trial_id is not None else "")
                + " ORDER BY trial_id, idx"
            )
            rows = db.execute(q, () if trial_id is None else (trial_id,)).fetchall()
        return [self._keyframe_row(r) for r in rows]

    def keyframe(self, trial_id: int, idx: int) -> dict[str, Any] | None:
        """One keyframe of a trial (as ``keyframes`` lists them), None if the store has no such frame."""
        with self._connect() as db:
            r = db.execute("SELECT * FROM keyframes WHERE trial_id=? AND idx=?", (trial_id, idx)).fetchone()
        return None if r is None else self._keyframe_row(r)

    def _keyframe_row(self, r: sqlite3.Row) -> dict[str, Any]:
        return {
            "trial_id": r["trial_id"],
            "idx": r["idx"],
            "path": self.data_dir / r["path"],
            "time_s": r["time_s"],
            "boxes": json.loads(r["boxes"]),
        }

    def runs(self) -> list[dict[str, Any]]:
        """Every console start, oldest first, with how many trials it ran (a run made before the detector was
        recorded has it None)."""
        with self._connect() as db:
            rows = db.execute(
                "SELECT r.*, (SELECT COUNT(*) FROM trials t WHERE t.run_id = r.id) AS trials FROM runs r ORDER BY r.id"
            ).fetchall()
        return [{k: r[k] for k in ("id", "started_at", "backend", "scene", "seed", "detector", "trials")} for r in rows]

    def summary(self, run_id: int | None = None) -> dict[str, Any]:
        """Table I of the paper for the trials in this store (``run_id``: of one console run): per scene, success
        rate, time to reach and the failure causes, by each trial's ``outcome`` (the operator's verdict where there
        is one) and current tag. A trial the operator counts a success although the robot did not reach the berry
        adds no time."""
        rows: dict[str, dict[str, Any]] = {}
        with self._connect() as db:  # each finished trial with its current (newest) tag, in one query
            finished = db.execute(
                "SELECT t.scene, t.status, t.time_to_reach_s, f.cause, f.source FROM trials t LEFT JOIN failure_tags f "
                "ON f.id = (SELECT MAX(id) FROM failure_tags WHERE trial_id = t.id) WHERE t.status != 'running' "
                + ("AND t.run_id = ? " if run_id is not None else "")
                + "ORDER BY t.id",
                () if run_id is None else (run_id,),
            ).fetchall()
        for t in finished:
            current = None if t["source"] is None else {"cause": t["cause"] or None, "source": t["source"]}
            r = rows.setdefault(
                t["scene"], {"scenario": t["scene"], "trials": 0, "succeeded": 0, "times": [], "failures": {}}
            )
            r["trials"] += 1
            if outcome(t["status"], current) == "succeeded":  # the operator's verdict where there is one
                r["succeeded"] += 1
                if t["time_to_reach_s"] is not None:
                    r["times"].append(t["time_to_reach_s"])
            elif current is not None and current["cause"] is not None:
                c = current["cause"]
                r["failures"][c] = r["failures"].get(c, 0) + 1
        out = []
        for r in rows.values():
            times = r.pop("times")
            r["success_rate"] = r["succeeded"] / r["trials"] if r["trials"] else 0.0
            r["time_mean_s"] = statistics.fmean(times) if times else None
            r["time_std_s"] = statistics.stdev(times) if len(times) > 1 else (0.0 if times else None)
            out.append(r)
        total: dict[str, int] = {}
        for r in out:
            for c, n in r["failures"].items():
                total[c] = total.get(c, 0) + n
        return {"rows": out, "failures": total}
