// The live tip view's frames, pulled one at a time off the page's main thread (which the 3D view keeps busy): each
// request waits for the frame after the last one this worker has (GET /api/tip.jpg?after=N), so one frame is in
// flight however slow the link. The page is told of each frame (a JPEG blob and its number) and of each answer
// without one. {restart: true} from the page starts again from the server's newest frame (after a reconnection: a
// restarted console numbers its frames from 0 again). {paused: true} stops the pulls while the page is hidden (a
// phone in a pocket, another tab), {paused: false} starts them again.
let after = -1, paused = false, resume = null;
self.onmessage = (e) => {
  if (!e.data) return;
  if (e.data.restart) after = -1;
  if ("paused" in e.data) { paused = e.data.paused; if (!paused && resume) { resume(); resume = null; } }
};
const sleep = (ms) => new Promise((resolve) => setTimeout(resolve, ms));
(async () => {
  for (;;) {
    if (paused) await new Promise((resolve) => { resume = resolve; });
    let status = null;
    try {
      const r = await fetch(`/api/tip.jpg?after=${after}`, { cache: "no-store" });
      status = r.status;
      if (r.status === 200) {
        const blob = await r.blob();
        after = Number(r.headers.get("X-Frame-Index"));
        self.postMessage({ status, blob, index: after });
        continue;
      }
    } catch { /* no connection */ }
    self.postMessage({ status });
    if (status !== 204) await sleep(1000);  // no answer, or no frame yet (503): ask again in a second
  }
})();
