"""Benchmark the console on the simulated robot (real uvicorn server, real HTTP and websocket clients).

Measures, each as the median over ``--repeats`` runs:
- tip frames per second reaching clients that pull them one at a time as the page does (GET /api/tip.jpg?after=N),
  with one client and five at once while the arm is still, and with one client while trials run (the view an
  operator watches the servo in); and the same for MJPEG clients (GET /api/tip.mjpg), one and five;
- how far behind the camera the tip view falls over a slow link (a client reading 150 kB/s, a weak wifi), pulled
  and as MJPEG: the age of the frames it receives, against when each frame was first served;
- joint updates per second reaching a 3D client through the viser relay while the arm moves (decoded from
  viser's own wire format; the console sends them at 25 Hz);
- API latency (median, 99th percentile) of GET /api/state at 50 requests per second while a trial runs.

The console runs as users run it, ``detect2grasp serve`` in a process of its own; the clients (standing in
for browsers and scripts) run in this one.

Run: ``.venv/bin/python bench/console.py [--repeats 3] [--seconds 8] [--backends sim,sim-inprocess]``
(several backends are measured in turn, each round on a fresh console, so they see the same host load).
Targets (issue 5): >= 25 fps for one browser, >= 15 fps each for five, joints at >= 20 Hz, API p99 < 50 ms at
50 requests/s during a trial.
"""

from __future__ import annotations

import argparse
import asyncio
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path[:] = [p for p in sys.path if Path(p).resolve() != Path(__file__).resolve().parent]

import httpx  # noqa: E402
import msgspec  # noqa: E402
import viser  # noqa: E402
import websockets  # noqa: E402
import zstandard  # noqa: E402

TOKEN = "bench"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def start_server(
    data_dir: Path, backend: str = "sim", options: tuple[str, ...] = ()
) -> tuple[subprocess.Popen[bytes], str]:
    """``detect2grasp serve`` in its own process (``options``: more of its flags); returns once it answers its health
    check."""
    port = free_port()
    exe = Path(sys.executable).with_name("detect2grasp")
    cmd = [str(exe), "serve", "--seed", "1", "--port", str(port), "--data-dir", str(data_dir), "--token", TOKEN]
    cmd += ["--backend", backend, *options]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"the console exited with {proc.returncode} before it answered: {' '.join(cmd)}")
        try:
            if httpx.get(url + "/api/health", timeout=1).status_code == 200:
                return proc, url
        except httpx.TransportError:
            pass
        time.sleep(0.2)
    proc.kill()
    raise RuntimeError("the console did not answer within 120 s")


async def wait_idle(c: httpx.AsyncClient, timeout_s: float = 120.0) -> None:
    """Until no trial runs (a trial started by an earlier round may still be servoing)."""
    deadline = time.monotonic() + timeout_s
    while (await c.get("/api/state")).json()["busy"]:
        if time.monotonic() > deadline:
            raise RuntimeError(f"the console stayed busy for {timeout_s:.0f} s")
        await asyncio.sleep(0.2)


async def start_trial(c: httpx.AsyncClient) -> None:
    """Select ripe berries, most confident first, until one has a plan; approve it (scans if nothing is known)."""
    await wait_idle(c)
    berries = (await c.get("/api/berries")).json() or (await c.post("/api/scan")).json()["berries"]
    for b in sorted((b for b in berries if b["ripe"]), key=lambda b: -b["confidence"]):
        r = await c.post("/api/targets", json={"berry_id": b["id"]})
        r.raise_for_status()
        plan = r.json()
        if plan["status"] == "proposed":
            (await c.post(f"/api/plans/{plan['id']}/approve")).raise_for_status()
            return
    raise RuntimeError("no reachable ripe berry to run a trial on")


async def mjpeg_fps(url: str, clients: int, seconds: float) -> list[float]:
    """Frames per second each MJPEG client received."""

    async def one(client: httpx.AsyncClient) -> float:
        n, t0 = 0, time.monotonic()
        async with client.stream("GET", url + "/api/tip.mjpg", headers=AUTH) as r:
            tail = b""
            first = True
            async for chunk in r.aiter_bytes():
                if first:  # count from the first frame: the live view starts when someone watches
                    first, t0 = False, time.monotonic()
                    continue
                data = tail + chunk
                n += data.count(b"Content-Type: image/jpeg")
                tail = data[-32:]  # a marker split across chunks is counted once, in the next round
                n -= tail.count(b"Content-Type: image/jpeg")
                if time.monotonic() - t0 > seconds:
                    break
        return n / (time.monotonic() - t0)

    async with httpx.AsyncClient(timeout=30) as client:
        return list(await asyncio.gather(*(one(client) for _ in range(clients))))


async def pull_fps(url: str, clients: int, seconds: float) -> list[float]:
    """Frames per second each client pulling frames one at a time, as the page does, received."""

    async def one(client: httpx.AsyncClient) -> float:
        n, after = -1, -1  # count from the first frame: the live view starts when someone watches
        t0 = time.monotonic()
        while True:
            r = await client.get(url + "/api/tip.jpg", params={"after": after}, headers=AUTH)
            if r.status_code == 200:
                after = int(r.headers["X-Frame-Index"])
                n += 1
                if n == 0:
                    t0 = time.monotonic()
            if time.monotonic() - t0 > seconds:
                return n / (time.monotonic() - t0)

    async with httpx.AsyncClient(timeout=30) as client:
        return list(await asyncio.gather(*(one(client) for _ in range(clients))))


SLOW_LINK_BPS = 150_000
"""A weak wifi link, in bytes per second: a tip frame is about 20 kB, so about 7 frames a second get through."""


def slow_link_lag(url: str, how: str, seconds: float, rate: float = SLOW_LINK_BPS) -> list[float]:
    """The ages in seconds of the tip frames a client reading ``rate`` bytes/s receives (``how``: "pull", one frame
    at a time as the page does, or "mjpeg"), each against when a fast client first saw that frame."""
    import hashlib
    import threading

    first_seen: dict[bytes, float] = {}
    done = threading.Event()

    def watch_fast() -> None:  # when each frame first came out, to a client with no bandwidth limit
        with httpx.Client(base_url=url, headers=AUTH, timeout=30) as c:
            while not done.is_set():
                first_seen.setdefault(hashlib.md5(c.get("/api/tip.jpg").content).digest(), time.monotonic())
                time.sleep(0.005)

    watcher = threading.Thread(target=watch_fast, daemon=True)
    watcher.start()
    host, port = url.removeprefix("http://").split(":")
    sock = socket.create_connection((host, int(port)))
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 32768)
    buf, got, t0 = b"", 0, time.monotonic()

    def read_more() -> None:  # at ``rate``: what a slow link lets through
        nonlocal buf, got
        chunk = sock.recv(max(int(rate * 0.02), 1))
        if not chunk:
            raise RuntimeError("the console closed the connection")
        buf, got = buf + chunk, got + len(chunk)
        time.sleep(max(0.0, got / rate - (time.monotonic() - t0)))

    def read_part() -> tuple[dict[str, str], bytes]:  # headers up to a blank line, then Content-Length bytes
        nonlocal buf
        while b"\r\n\r\n" not in buf:
            read_more()
        head, buf = buf.split(b"\r\n\r\n", 1)
        fields = dict(
            (k.strip().lower(), v.strip())
            for k, v in (ln.split(":", 1) for ln in head.decode().split("\r\n") if ":" in ln)
        )
        n = int(fields.get("content-length", 0))
        while len(buf) < n:
            read_more()
        body, buf = buf[:n], buf[n:]
        return fields, body

    ages: list[float] = []
    request = "GET {} HTTP/1.1\r\nHost: {}\r\nAuthorization: Bearer {}\r\n\r\n"
    try:
        if how == "mjpeg":
            sock.sendall(request.format("/api/tip.mjpg", host, TOKEN).encode())
            while b"\r\n\r\n" not in buf:  # the response's own head, then one part per frame
                read_more()
            buf = buf.split(b"\r\n\r\n", 1)[1]
        after = -1
        while time.monotonic() - t0 < seconds:
            if how == "pull":
                sock.sendall(request.format(f"/api/tip.jpg?after={after}", host, TOKEN).encode())
            fields, jpeg = read_part()
            after = int(fields.get("x-frame-index", after))
            seen = first_seen.get(hashlib.md5(jpeg).digest())
            if jpeg and seen is not None:
                ages.append(time.monotonic() - seen)
    finally:
        done.set()
        sock.close()
        watcher.join(timeout=5)
    return ages


async def pull_fps_during_trials(url: str, seconds: float) -> float:
    """Frames per second one client pulling frames as the page does receives while trials run one after another
    (the arm servoing)."""
    async with httpx.AsyncClient(base_url=url, headers=AUTH, timeout=30) as c:
        await start_trial(c)
        done = asyncio.Event()

        async def keep_busy() -> None:
            while not done.is_set():
                if not (await c.get("/api/state")).json()["busy"]:
                    await start_trial(c)
                await asyncio.sleep(0.1)

        busy = asyncio.create_task(keep_busy())
        try:
            fps = (await pull_fps(url, 1, seconds))[0]
        finally:
            done.set()
            await busy
        await c.post("/api/stop")
    return fps


def viser_messages(frame: bytes) -> list[dict]:
    """The messages in one viser websocket frame: two little-endian sizes, zstd-compressed msgpack, then binary
    buffers (msgspec and zstandard come with viser)."""
    n_inner = int.from_bytes(frame[:8], "little")
    n_compressed = int.from_bytes(frame[8:16], "little")
    inner = zstandard.ZstdDecompressor().decompress(frame[16 : 16 + n_compressed], max_output_size=n_inner)
    return list(msgspec.msgpack.decode(inner)["messages"])


async def joint_updates_per_s(url: str, seconds: float) -> float:
    """Orientation updates per second of the busiest arm link frame reaching a 3D client through the relay,
    counted only over the time the arm moves (a still arm sends nothing)."""
    async with httpx.AsyncClient(base_url=url, headers=AUTH, timeout=30) as c:
        await c.post("/api/view/overview")
        await start_trial(c)
        ws_url = url.replace("http", "ws") + "/viser/ws"
        async with websockets.connect(
            ws_url, additional_headers=AUTH, subprotocols=[websockets.Subprotocol(f"viser-v{viser.__version__}")],
            max_size=None,
        ) as ws:  # fmt: skip
            counts: dict[str, int] = {}
            moving_s, t_end = 0.0, time.monotonic() + seconds
            last = time.monotonic()

            async def poll_state() -> httpx.Response:
                await asyncio.sleep(0.1)  # ten polls a second say when the arm moves; more would only load the server
                return await c.get("/api/state")

            state_task = asyncio.create_task(poll_state())
            moving = False
            while (left := t_end - time.monotonic()) > 0:
                try:
                    frame = await asyncio.wait_for(ws.recv(), min(left, 0.1))
                except TimeoutError:
                    frame = None
                now = time.monotonic()
                if moving:
                    moving_s += now - last
                last = now
                if state_task.done():
                    moving = bool(state_task.result().json()["arm_moving"])
                    state_task = asyncio.create_task(poll_state())
                if frame is None or not moving:
                    continue
                for m in viser_messages(frame if isinstance(frame, bytes) else frame.encode()):
                    name = str(m.get("name", ""))
                    if (
                        m.get("type") == "SetOrientationMessage"
                        and name.startswith("/robot/visual/")
                        and "link" in name
                    ):
                        counts[name] = counts.get(name, 0) + 1
            await state_task
        await c.post("/api/stop")
    return max(counts.values(), default=0) / moving_s if moving_s > 0 else 0.0


async def api_latency_during_trial(url: str, seconds: float, rate_hz: float = 50.0) -> list[float]:
    """GET /api/state at ``rate_hz`` while trials run (started one after another); latencies in ms."""
    latencies: list[float] = []
    async with httpx.AsyncClient(base_url=url, headers=AUTH, timeout=30) as c:
        await wait_idle(c)
        await c.post("/api/scan")

        async def one() -> None:
            t = time.perf_counter()
            r = await c.get("/api/state")
            r.raise_for_status()
            latencies.append((time.perf_counter() - t) * 1000)

        await start_trial(c)
        tasks = []
        t0 = time.monotonic()
        k = 0
        while time.monotonic() - t0 < seconds:
            state = (await c.get("/api/state")).json() if k % 25 == 0 else None
            if state is not None and not state["busy"]:
                await start_trial(c)
            tasks.append(asyncio.create_task(one()))
            k += 1
            await asyncio.sleep(max(0.0, t0 + k / rate_hz - time.monotonic()))
        await asyncio.gather(*tasks)
        await c.post("/api/stop")
    return latencies


def measure(backend: str, seconds: float) -> dict[str, float | list[float]]:
    """One round of every measurement on a fresh console."""
    with tempfile.TemporaryDirectory() as tmp:
        proc, url = start_server(Path(tmp), backend)
        try:
            return {
                "one": statistics.median(asyncio.run(pull_fps(url, 1, seconds))),
                "five": min(asyncio.run(pull_fps(url, 5, seconds))),
                "servoing": asyncio.run(pull_fps_during_trials(url, seconds)),
                "mjpeg_one": statistics.median(asyncio.run(mjpeg_fps(url, 1, seconds))),
                "mjpeg_five": min(asyncio.run(mjpeg_fps(url, 5, seconds))),
                "slow_pull": slow_link_lag(url, "pull", seconds),
                "slow_mjpeg": slow_link_lag(url, "mjpeg", seconds),
                "joints": asyncio.run(joint_updates_per_s(url, seconds)),
                "latency": asyncio.run(api_latency_during_trial(url, seconds)),
            }
        finally:
            proc.terminate()
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=8.0)
    ap.add_argument(
        "--backends", default="sim",
        help="comma-separated console backends, measured in turn each round (e.g. sim,sim-inprocess)",
    )  # fmt: skip
    args = ap.parse_args()
    backends = [b.strip() for b in args.backends.split(",") if b.strip()]
    runs: dict[str, list[dict[str, float | list[float]]]] = {b: [] for b in backends}
    for r in range(args.repeats):
        for b in backends:
            runs[b].append(m := measure(b, args.seconds))
            print(
                f"round {r + 1} {b}: one {m['one']:.1f}, five {m['five']:.1f}, during trials {m['servoing']:.1f} fps "
                f"(MJPEG {m['mjpeg_one']:.1f}, {m['mjpeg_five']:.1f}), joints {m['joints']:.1f} Hz",
                file=sys.stderr, flush=True,
            )  # fmt: skip
    for b in backends:
        rs = runs[b]

        def med(key: str, rs: list[dict[str, float | list[float]]] = rs) -> float:
            return statistics.median(float(r[key]) for r in rs)  # type: ignore[arg-type]

        lat = [list(r["latency"]) for r in rs]  # type: ignore[call-overload]
        p50 = statistics.median(statistics.median(x) for x in lat)
        p99 = statistics.median(statistics.quantiles(x, n=100)[98] for x in lat)
        print(f"backend {b}")
        print(f"  tip frames/s, one client pulling (page):   {med('one'):.1f}   (target >= 25)")
        print(f"  tip frames/s, slowest of five pulling:     {med('five'):.1f}   (target >= 15)")
        print(f"  tip frames/s, one pulling during trials:   {med('servoing'):.1f}   (target >= 25)")
        print(f"  tip frames/s, one / slowest of five MJPEG: {med('mjpeg_one'):.1f} / {med('mjpeg_five'):.1f}")
        for key, how in (("slow_pull", "pulled"), ("slow_mjpeg", "MJPEG")):
            ages = [list(r[key]) for r in rs]  # type: ignore[call-overload]
            typical = statistics.median(statistics.median(a) for a in ages)
            last = statistics.median(a[-1] for a in ages)
            fps = statistics.median(len(a) for a in ages) / args.seconds
            print(
                f"  tip frame age at {SLOW_LINK_BPS // 1000} kB/s, {how + ':':7} median {typical:.2f} s, "
                f"at the end {last:.2f} s, {fps:.1f} frames/s"
            )
        print(f"  joint updates/s in the 3D scene (moving):  {med('joints'):.1f}   (target >= 20)")
        print(f"  GET /api/state at 50/s during a trial:     median {p50:.1f} ms, p99 {p99:.1f} ms   (target < 50)")
        print(f"  ({len(rs)} rounds of {args.seconds:.0f} s; {sum(len(x) for x in lat)} API requests)")


if __name__ == "__main__":
    main()
