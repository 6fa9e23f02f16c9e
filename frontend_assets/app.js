// The operator page: every button calls the same REST API a script would use.
const $ = (id) => document.getElementById(id);
const wsScheme = location.protocol === "https:" ? "wss" : "ws";
$("scene").src = `/viser/?websocket=${encodeURIComponent(`${wsScheme}://${location.host}/viser/ws`)}`;
// The live tip view pulls frames one at a time in a worker (tip_worker.js), each request waiting for the next frame
// after the one it has. With one frame in flight it shows the camera as it is now however slow the tunnel's wifi:
// an MJPEG stream falls behind by all that the network buffers, tens of seconds on a slow link, and looks live. Off
// the main thread, the pulls do not wait on the 3D view's drawing. When no new frame comes (the camera or the
// connection gone) the caption under the picture says for how long.
const TIP_STALE_S = 2;
let tipShownAt = Date.now(), tipUrl = null, tipStatus = null;
const tipWorker = new Worker("/assets/tip_worker.js");
tipWorker.onmessage = (e) => {
  tipStatus = e.data.status;
  if (e.data.blob) {
    const old = tipUrl;
    tipUrl = URL.createObjectURL(e.data.blob);
    $("tip").src = tipUrl;
    $("tip").dataset.frame = e.data.index;  // the console's number of the frame shown (X-Frame-Index)
    if (old) URL.revokeObjectURL(old);
    tipShownAt = Date.now();
  }
  showTipAge();
};
function showTipAge() {  // at each answer, and twice a second (a request may hang while the wifi is down)
  const age = (Date.now() - tipShownAt) / 1000;
  $("tip-age").textContent = age < TIP_STALE_S ? "" : (tipStatus === 503 || !tipUrl ? "No tip-camera frame yet." :
    `No new tip-camera frame for ${age.toFixed(0)} s: the picture above is old.`);
}
const startTipStream = () => tipWorker.postMessage({ restart: true });
// No frames for a page no one looks at (a phone in a pocket, another tab): they would only take the wifi's bandwidth.
document.addEventListener("visibilitychange", () => {
  tipWorker.postMessage({ paused: document.hidden });
  tipShownAt = Date.now();  // back in view: the caption counts from now, not from when the page was hidden
});
let CAUSES = [];
let current = { plan: null, berries: [], trials: [], review: [], tagging: null, keyframes: [] };

async function api(method, path, body) {
  const r = await fetch(path, {
    method, headers: body ? { "Content-Type": "application/json" } : {}, body: body ? JSON.stringify(body) : undefined,
  });
  const data = r.headers.get("content-type")?.includes("json") ? await r.json() : await r.text();
  if (!r.ok) { const why = problemText(data); flash(why); throw Object.assign(new Error(why || r.status), { status: r.status }); }
  return data;
}
// A refusal's words: a 422 lists the fields at fault ({loc, msg} each), every other refusal says it in a sentence.
function problemText(data) {
  if (!Array.isArray(data?.detail)) return data?.detail || data;
  return data.detail.map((e) => [(e.loc || []).filter((l) => l !== "body").join("."), e.msg].filter(Boolean).join(": ")).join("; ");
}
// A message (an answer, a refusal) stays in the header for a few seconds before the state line comes back: the
// state is polled every second and used to overwrite it at once.
const FLASH_MS = 6000;
let flashUntil = 0;
function flash(msg) { $("status").textContent = typeof msg === "string" ? msg : JSON.stringify(msg); flashUntil = Date.now() + FLASH_MS; }
const fmt = (x, d = 2) => (x === null || x === undefined ? "–" : Number(x).toFixed(d));

function renderBerries(berries) {
  current.berries = berries;
  const tb = $("berries").querySelector("tbody");
  tb.innerHTML = "";
  for (const b of berries) {
    const tr = document.createElement("tr");
    tr.dataset.berry = b.id;
    tr.className = [b.state === "selected" ? "selected" : "", b.ripe ? "" : "unripe"].join(" ").trim();
    tr.innerHTML = `<td>${b.id}</td><td>${fmt(b.confidence)}</td><td>${b.n_views ?? "–"}</td><td>${b.ripe ? "yes" : "no"}</td>` +
      `<td class="s-${b.state}"${b.passed_over ? ` title="Next berry passes it over until the next scan: its plan was unreachable or rejected"` : ""}>${b.passed_over && b.state === "candidate" ? "passed over" : b.state}</td>` +
      `<td><button class="small" data-focus="${b.id}" title="Point the 3D view at it">view</button></td>`;
    tr.addEventListener("click", (e) => {
      if (e.target.dataset.focus) { api("POST", "/api/view/focus", { berry_id: b.id }); return; }
      api("POST", "/api/targets", { berry_id: b.id }).then(renderPlan);
    });
    tb.appendChild(tr);
  }
  updateNext();
  if (!current.plan) $("plan").textContent = noPlan();
}

// Next berry wants ripe berries and an arm at rest; both the berry list and the state decide it.
function updateNext() { $("next-berry").disabled = current.busy !== false || !(current.berries || []).some((b) => b.ripe); }

// With no plan waiting (none yet, or the last one ran), say what makes one.
const noPlan = () => (current.berries || []).length
  ? "No plan waiting: pick a berry in the 3D view or the list, or press Next berry."
  : "No plan waiting: Scan finds the berries to pick from.";
function renderPlan(plan) {
  current.plan = plan;
  const el = $("plan");
  if (!plan) el.textContent = noPlan();
  else {
    const deg = (r) => (r * 180 / Math.PI).toFixed(0);
    // Red only for a plan that will not run (unreachable, rejected); one that ran is plain, its outcome is the trial's.
    const tone = { proposed: "selected", approved: "running", executed: "done" }[plan.status] || "failed";
    const berry = current.berries.find((b) => b.id === plan.berry_id);
    el.innerHTML = `<b>${plan.id}</b> for berry <b>${plan.berry_id}</b>: <span class="s-${tone}">${plan.status}</span><br>` +
      (berry && !berry.ripe && plan.status === "proposed" ? `<span class="s-aborted">The detector called this berry unripe.</span><br>` : "") +
      (plan.reason ? `reason: ${plan.reason} – ${plan.detail}<br>` : `${plan.detail}<br>`) +
      `approach angle ${deg(plan.angle_rad)}°, offset ${fmt(plan.offset_m * 100, 0)} cm` +
      (plan.min_clearance_m !== null ? `, clearance ${fmt(plan.min_clearance_m * 100, 1)} cm` : "");
  }
  const proposed = plan && plan.status === "proposed";
  $("approve").disabled = !proposed; $("reject").disabled = !proposed; $("replan").disabled = !plan || plan.status === "executed";
  if (plan && plan.status !== "executed") revealInPanel($("plan-panel"));
}

// Scroll the side panel (not the page: the stacked layout of a phone keeps its own scroll) to show a section.
function revealInPanel(el) {
  const aside = el.closest("aside");
  if (!aside || aside.scrollHeight <= aside.clientHeight) return;
  const a = aside.getBoundingClientRect(), r = el.getBoundingClientRect();
  if (r.top < a.top || r.bottom > a.bottom) aside.scrollTop += r.top - a.top - 8;
}

// The table holds the newest trials only: a season's data directory holds thousands, and the page reads them after
// every trial; the CSV has every one. The failures to review (failed or stopped trials no operator has given a
// verdict on yet, what someone labelling failures goes through) come as the newest 100 of them, however old, with
// their count; each saved tag reads them again.
const TRIALS_SHOWN = 100;
async function loadPage(query) {  // a page of trials, and how many match in all (X-Total-Count)
  const r = await fetch(`/api/trials?limit=${TRIALS_SHOWN}${query}`);
  if (!r.ok) throw new Error(`trials: ${r.status}`);
  const trials = await r.json();
  return [trials, Number(r.headers.get("X-Total-Count") || trials.length)];
}
async function loadTrials() {
  const [[latest, total], [review, toReview]] = await Promise.all([loadPage(""), loadPage("&review=true")]);
  return { latest, total, review, toReview };
}

function renderTrials({ latest, total, review, toReview }) {
  current.trials = latest; current.review = review;
  const n = toReview;
  $("to-review").textContent = n ? `${n} failure${n === 1 ? "" : "s"} to review` : "";
  $("trials-older").textContent = total > latest.length ? `The newest ${latest.length} of ${total} trials; the CSV has every one.` : "";
  const tb = $("trials").querySelector("tbody");
  tb.innerHTML = "";
  for (const t of latest.slice().reverse()) {
    const tr = document.createElement("tr");
    tr.dataset.trial = t.id;
    // The operator's verdict decides the outcome; where it overrules the robot's judgement, the cell says so.
    const byOperator = t.outcome_source === "operator";
    const cause = t.failure ? `${t.failure.cause}${byOperator ? " ✎" : ""}` : (byOperator ? "none ✎" : "");
    const overruled = byOperator && t.outcome !== t.status;
    tr.innerHTML = `<td>${t.id}</td><td>${t.berry_id}</td>` +
      `<td class="s-${t.outcome}"${overruled ? ` title="the robot judged it ${t.status}"` : ""}>${t.outcome}${overruled ? " ✎" : ""}${t.recorded === false ? " (not recorded yet: the disk is full)" : ""}</td>` +
      `<td>${fmt(t.time_to_reach_s, 1)}</td><td>${cause}</td>` +
      `<td>${t.status === "running" ? "" : `<button class="small" data-tag="${t.id}">tag</button>`}</td>`;
    tb.appendChild(tr);
  }
  tb.querySelectorAll("button[data-tag]").forEach((b) => b.addEventListener("click", (e) => { e.stopPropagation(); openTag(Number(b.dataset.tag)); }));
}

function openTag(id) {
  const t = current.trials.find((x) => x.id === id) || current.review.find((x) => x.id === id);
  current.tagging = id;
  $("tag-trial").textContent = `#${id}`;
  // The operator's own verdict where there is one (its cause, or none: it did not fail), else the robot's cause.
  const verdict = t.outcome_source === "operator" ? t.failure_history[t.failure_history.length - 1] : null;
  $("tag-cause").value = verdict ? (verdict.cause || "") : (t.auto_cause || "");
  $("tag-note").value = (verdict && verdict.note) || "";
  $("tag-auto").textContent = `automatic cause: ${t.auto_cause || "none (succeeded)"}` + (t.detail ? ` – ${t.detail}` : "");
  $("tag").hidden = false;
  $("tag-cause").focus({ preventScroll: false });  // the form's keys work at once
  showKeyframes(id);
}

// What the tip camera saw during the trial being tagged, with the detector's boxes: it opens on the last kept frame
// (the last the detector saw: at the servo's stop, what lay between the fingers) and the slider steps back through
// the rest.
async function showKeyframes(id) {
  const img = $("tag-frame"), scrub = $("tag-scrub"), info = $("tag-frame-info");
  img.hidden = true; scrub.hidden = true; info.textContent = "loading the trial's tip frames…";
  let frames;
  try { frames = await api("GET", `/api/trials/${id}/keyframes`); } catch { info.textContent = "the trial's tip frames could not be loaded"; return; }
  if (current.tagging !== id) return;  // another trial's form was opened meanwhile
  current.keyframes = frames;
  if (!frames.length) { info.textContent = "No tip frames were kept: the trial ended before the tip camera's detector ran."; return; }
  scrub.max = String(frames.length - 1); scrub.value = scrub.max;
  img.hidden = false; scrub.hidden = frames.length < 2;
  showKeyframe(frames.length - 1);
}
function showKeyframe(i) {
  const frames = current.keyframes, f = frames[i];
  $("tag-frame").src = f.url;
  const ripe = f.boxes.filter((b) => b[5] === "ripe").length;
  const boxes = f.boxes.length ? `${f.boxes.length} box${f.boxes.length === 1 ? "" : "es"}, ${ripe} ripe` : "no boxes";
  $("tag-frame-info").textContent = `frame ${i + 1} of ${frames.length}${i === frames.length - 1 ? " (the last)" : ""}, ` +
    `+${f.since_first_s.toFixed(1)} s: ${boxes}`;
}

function renderSummary(s) {
  const rows = s.rows.map((r) => `<tr><td>${r.scenario}</td><td>${(r.success_rate * 100).toFixed(1)}%</td>` +
    `<td>${r.time_mean_s === null ? "–" : `${fmt(r.time_mean_s)} ± ${fmt(r.time_std_s)}`}</td><td>${r.trials}</td></tr>`).join("");
  $("summary").innerHTML = `<table><thead><tr><th>scenario</th><th>success</th><th>time to reach (s)</th><th>n</th></tr></thead><tbody>${rows}</tbody></table>`;
  const entries = Object.entries(s.failures);
  const max = Math.max(1, ...entries.map(([, n]) => n));
  const svg = $("chart");
  svg.innerHTML = entries.length ? "" : `<text class="axis" x="4" y="20">no failures tagged yet</text>`;
  entries.forEach(([cause, n], i) => {
    const y = 6 + i * 16, w = (n / max) * 180;
    svg.innerHTML += `<text class="axis" x="0" y="${y + 10}">${cause}</text><rect class="bar" x="150" y="${y}" width="${w}" height="12"></rect><text class="axis" x="${154 + w}" y="${y + 10}">${n}</text>`;
  });
  svg.setAttribute("height", String(Math.max(30, entries.length * 16 + 10)));
}

// The summary counts every run's trials, or one console run's (each start of the console is a run: its scene, seed
// and detector), as chosen above it.
const loadSummary = () => api("GET", `/api/summary${$("summary-run").value ? `?run=${$("summary-run").value}` : ""}`);
// Only the runs that have trials, and this one: each start of the console makes a run, and a season's restarts would
// fill the list with empty ones (GET /api/runs has them all).
function renderRuns(runs, thisRun) {
  const select = $("summary-run"), chosen = select.value;
  const shown = runs.filter((r) => r.trials > 0 || r.id === thisRun);
  select.innerHTML = `<option value="">every run</option>` + shown.slice().reverse().map((r) =>
    `<option value="${r.id}">run ${r.id}${r.id === thisRun ? " (this one)" : ""}: ${r.started_at.slice(0, 16).replace("T", " ")}, ` +
    `${r.scene} seed ${r.seed}${r.detector ? `, ${r.detector}` : ""}, ${r.trials} trial${r.trials === 1 ? "" : "s"}</option>`).join("");
  select.value = shown.some((r) => String(r.id) === chosen) ? chosen : "";
  showRunCsv();
}
function showRunCsv() {  // the chosen run's trials as CSV (the Trials header's link has every trial)
  const run = $("summary-run").value, link = $("summary-csv");
  link.hidden = !run;
  if (run) { link.href = `/api/trials.csv?run=${run}`; link.download = `trials-run-${run}.csv`; }
}
$("summary-run").addEventListener("change", () => { showRunCsv(); loadSummary().then(renderSummary).catch(() => {}); });

async function refresh() {
  const [state, berries, trials, summary, runs] = await Promise.all([
    api("GET", "/api/state"), api("GET", "/api/berries"), loadTrials(), loadSummary(), api("GET", "/api/runs"),
  ]);
  showState(state); renderBerries(berries); renderTrials(trials); renderSummary(summary); renderRuns(runs, state.run_id);
  renderPlan(state.current_plan);
}
const AFTER_TRIAL = ["done", "failed"];
// The base camera's calibration, while it runs: the pill says so (the pipeline's own state does not change).
const calibrating = (run) => run && ["running", "returning"].includes(run.status);
const calibrationProgress = (run) => run.status === "returning" ? "calibration: bringing the arm back"
  : run.poses_done === 0 && run.views_looked < run.views_total ? `calibrating the base camera: looking at view ${run.views_looked + 1} of ${run.views_total} with the arm still`
  : `calibrating the base camera: pose ${run.poses_done} of ${run.poses_total}, ball seen at ${run.ball_seen}${run.plants === "kept" ? ", in front of the plants" : ""}`;
// The base camera's calibration in the side panel: what is applied, the last run, and for a finished run the ball's
// error at each pose it was seen, uncorrected (grey) and calibrated (green), so a bad pose or a bad fit shows at once.
let shownRun = "";
const BALL_OUTCOMES = [["seen", "seen", "rgb(85, 210, 122)"], ["not seen", "not seen", "rgb(255, 200, 60)"],
  ["plants", "refused for the plants", "rgb(230, 60, 60)"], ["unreachable", "out of reach", "rgb(150, 150, 150)"]];
// ``note``: what the console said at start of the calibration saved in its data folder (applied, or why not), less
// the command-line flag it ends with.
const sentence = (t) => t.charAt(0).toUpperCase() + t.slice(1);
function renderCalibration(run, applied, note) {
  const key = JSON.stringify([run, applied && applied.rms_m, applied && applied.made_at, note]);
  if (key === shownRun) return;
  shownRun = key;
  $("calibration-panel").hidden = !run && !applied && !note;
  const mm = (m) => (m * 1000).toFixed(1);
  const made = applied && applied.made_at ? ` ${applied.made_at.replace("T", " ").replace("+00:00", " UTC")}` : "";
  let text = applied ? `Calibrated${made}: residual ${applied.rms_m == null ? "–" : `${mm(applied.rms_m)} mm`} over ${applied.n_used} poses (${applied.file || "not saved: until the console stops"}).`
    : "Not calibrated: the pose the robot computes." + (note ? ` ${sentence(note.replace(/ \(--[^)]*\)$/, ""))}; Calibrate camera makes a new one.` : "");
  if (run && !["done", "undone"].includes(run.status)) text += ` Last run ${run.status}: ${calibrating(run) ? calibrationProgress(run) : run.detail}.`;
  if (run && run.status === "undone") text += ` The last calibration was undone${run.undone_file ? ` (kept as ${run.undone_file})` : ""}.`;
  $("calibration").textContent = text;
  $("undo-calibration").hidden = !(run && run.undoable);
  // What became of the ball's positions, coloured as the 3D view marks them (server/scene.py, BALL_COLORS).
  const targets = (run && run.targets) || [], legend = $("ball-legend");
  legend.hidden = !targets.length;
  legend.innerHTML = !targets.length ? "" : "In the 3D view, where the ball was taken: " + BALL_OUTCOMES.map(([outcome, words, color]) =>
    `<span class="ball" style="color: ${color}">●</span> ${targets.filter((t) => t.outcome === outcome).length} ${words}`).join(", ") + ".";
  const svg = $("residuals"), poses = (run && run.status === "done" && run.poses) || [];
  svg.hidden = !poses.length;
  if (!poses.length) return;
  // Bars from y = 18 (the largest error) down to y = 118 (zero); the legend above them, the scan views below.
  const top = Math.max(...poses.map((p) => Math.max(p.before_m, p.after_m))), h = 100, base = 118, w = 330 / poses.length;
  const y = (m) => base - (m / top) * h;
  let out = `<text class="axis" x="0" y="11">${mm(top)} mm</text><text class="axis" x="130" y="11"><tspan class="before">■</tspan> uncorrected  <tspan class="after">■</tspan> calibrated</text>`;
  let labelEnd = -Infinity;  // a view with one or two poses seen would put its label over the next one's
  poses.forEach((p, i) => {
    const x = 4 + i * w, where = `view ${p.view + 1}, point ${p.point + 1}`;
    out += `<rect class="before" x="${x}" y="${y(p.before_m)}" width="${w * 0.45}" height="${base - y(p.before_m)}"><title>${where}: ${mm(p.before_m)} mm uncorrected</title></rect>`;
    out += `<rect class="after" x="${x + w * 0.45}" y="${Math.min(y(p.after_m), base - 1)}" width="${w * 0.45}" height="${Math.max(1, base - y(p.after_m))}"><title>${where}: ${mm(p.after_m)} mm calibrated</title></rect>`;
    if ((i === 0 || poses[i - 1].view !== p.view) && Math.min(x, 300) >= labelEnd) {
      out += `<text class="axis" x="${Math.min(x, 300)}" y="${base + 13}">view ${p.view + 1}</text>`;
      labelEnd = Math.min(x, 300) + 40;
    }
  });
  svg.innerHTML = out;
}

function showState(s) {
  const run = s.calibration;
  renderCalibration(run, s.base_calibration, s.base_calibration_note);
  $("state").textContent = calibrating(run) ? "calibrating" : s.state;
  $("retreat").disabled = s.busy || !(AFTER_TRIAL.includes(s.state) || (run && run.arm_away));
  $("calibrate").disabled = s.busy;
  $("undo-calibration").disabled = s.busy;
  current.busy = s.busy; updateNext();
  // Space for the trial records running out is said before it runs out: trials cannot start once it has.
  const low = s.disk_free_mb != null && s.disk_free_mb < s.disk_low_mb && !s.store_error
    ? `Only ${Math.round(s.disk_free_mb)} MB free for the trial records: free space on the data directory's disk soon.` : null;
  if (current.robotError !== s.robot_error || current.storeError !== s.store_error || current.diskLow !== low) {
    current.robotError = s.robot_error; current.storeError = s.store_error; current.diskLow = low; showConnection();
  }
  const bc = s.base_calibration;
  const cal = !bc ? "" : ` · base camera calibrated` + (bc.rms_m == null ? "" : ` (residual ${(bc.rms_m * 1000).toFixed(1)} mm)`);
  if (Date.now() < flashUntil) return;
  $("status").textContent = calibrating(run) ? calibrationProgress(run)
    : s.time_s == null ? `${s.backend} · not answering`  // robot_error says why, in the red bar
    : `${s.backend} · t = ${s.time_s.toFixed(1)} s · arm ${s.arm_moving ? "moving" : "still"}${cal}`;
}
function showCalibration(run) {
  if (calibrating(run)) { $("state").textContent = "calibrating"; $("calibrate").disabled = true; if (Date.now() >= flashUntil) $("status").textContent = calibrationProgress(run); return; }
  const mm = (m) => (m * 1000).toFixed(1), err = run.sim_pose_error_m;
  const sim = err ? ` In the simulator, points 40 cm ahead were ${mm(err.before)} mm off, now ${mm(err.after)} mm.` : "";
  if (run.status === "done") {  // the file's path and the rest are in run.detail, for API clients
    const c = run.calibration;
    flash(`Base camera calibrated: residual ${mm(c.rms_before_m)} → ${mm(c.rms_m)} mm (ball seen at ${run.ball_seen} of ${run.poses_done} poses); scan again.${sim}`);
  } else if (run.status === "undone") flash(`Calibration undone: ${run.detail}.`);
  else flash(`${run.status === "stopped" ? "Calibration stopped" : "Calibration failed"}: ${run.detail}.`);
  refresh().catch(() => {});
}
// A question with OK and Cancel, answered as a promise. Not the browser's confirm(): that blocks the whole page, STOP
// and Esc included, for as long as it is open; this dialog is not modal and sits below the header.
function ask(text) {
  const dialog = $("ask-dialog");
  $("ask-text").textContent = text;
  dialog.returnValue = "";
  openDialog(dialog, $("ask-no"));
  return new Promise((resolve) => dialog.addEventListener("close", () => resolve(dialog.returnValue === "yes"), { once: true }));
}
$("ask-no").addEventListener("click", () => $("ask-dialog").close("no"));
$("undo-calibration").addEventListener("click", async () => {
  if (!await ask("Undo the last calibration? The base camera goes back to the pose it had before, the data folder to its earlier file, and the berries found so far are forgotten.")) return;
  showCalibration(await api("POST", "/api/calibration/base-camera/undo"));
});
// Calibrate camera opens a dialog with what will happen (and, in the simulator, whether to keep the plants);
// Start begins the run, Cancel or Escape inside it starts nothing.
$("calibrate").addEventListener("click", async () => {
  const info = await api("GET", "/api/calibration/base-camera");
  $("calibrate-instructions").textContent = info.instructions;
  $("keep-plants-row").hidden = !info.simulated;
  $("keep-plants").checked = false;
  // On the real robot the operator says the ball is in place and the way is clear before Start will start.
  $("ready-row").hidden = info.simulated;
  $("ready").checked = false;
  $("calibrate-start").disabled = !info.simulated;
  openDialog($("calibrate-dialog"), $("calibrate-cancel"));
});
// The page's dialogs open below the header, however tall it is (on a phone it wraps), so STOP is never covered;
// each scrolls within the rest. Not modal: the header stays within reach.
function placeBelowHeader(dialog) {
  const top = Math.max(0, document.querySelector("header").getBoundingClientRect().bottom) + 8;
  dialog.style.top = `${top}px`;
  dialog.style.maxHeight = `calc(100vh - ${top + 16}px)`;
}
function openDialog(dialog, focus) {
  placeBelowHeader(dialog);
  dialog.show();
  focus.focus();
}
window.addEventListener("resize", () => {
  for (const dialog of document.querySelectorAll("dialog[open]")) placeBelowHeader(dialog);
});
$("calibrate-cancel").addEventListener("click", () => $("calibrate-dialog").close("cancel"));
$("ready").addEventListener("change", () => { $("calibrate-start").disabled = !$("ready").checked; });
$("calibrate-dialog").addEventListener("close", async () => {
  if ($("calibrate-dialog").returnValue !== "start") return;
  $("calibrate-dialog").returnValue = "";
  $("calibrate").disabled = true;
  const body = { keep_plants: $("keep-plants").checked };
  showCalibration(await api("POST", "/api/calibration/base-camera", body).catch((e) => { $("calibrate").disabled = false; throw e; }));
});

$("scan").addEventListener("click", async () => {
  $("scan").disabled = true; flash("scanning…");
  try {
    const r = await api("POST", "/api/scan"); renderBerries(r.berries);
    flash(r.stopped ? `scan stopped after ${r.views} of ${r.views_total} views: the berries seen so far are listed` : "scan done");
  } finally { $("scan").disabled = false; }
});
$("approve").addEventListener("click", async () => { const r = await api("POST", `/api/plans/${current.plan.id}/approve`); flash(`trial ${r.trial_id} running`); $("approve").disabled = true; });
$("reject").addEventListener("click", async () => renderPlan(await api("POST", `/api/plans/${current.plan.id}/reject`)));
$("replan").addEventListener("click", async () => renderPlan(await api("POST", `/api/plans/${current.plan.id}/replan`, {})));
$("next-berry").addEventListener("click", async () => {
  $("next-berry").disabled = true;
  try {
    const seen = current.plan && current.plan.status === "proposed" ? current.plan.id : null;  // what it passes over
    const r = await api("POST", "/api/targets/next", { passing_over: seen }); renderPlan(r.plan);
    const passed = r.passed_over.map((p) => `${p.berry_id} (${p.why})`).join(", ");
    flash(`berry ${r.plan.berry_id}: plan ${r.plan.id}` + (passed ? `; passed over ${passed}` : ""));
  } catch { /* api() has shown why: no ripe berry left, the arm busy, or another's plan waiting */ } finally { refresh().catch(() => {}); }
});
$("overview").addEventListener("click", () => api("POST", "/api/view/overview"));
const sendStop = () => api("POST", "/api/stop").then((s) => {
  showState(s);  // out in the plant (after a trial, or a calibration stopped away): nothing moves until asked
  if (!$("retreat").disabled) flash("Stopped: the arm stays where it halted; Back out brings it back");
}).catch((e) => {
  if (e instanceof TypeError) flash("STOP did not reach the robot: no connection");  // fetch's network error
});
// STOP goes out as the press begins (a mouse button or a finger going down), not as it lifts: a press lasts 50-150
// ms. The click that ends that press is not sent again; a click no press began (Enter or Space on the focused
// button, Esc below: event.detail 0) is sent.
let stopPressedAt = -Infinity;
$("stop").addEventListener("pointerdown", (e) => {
  if (e.button !== 0) return;
  stopPressedAt = performance.now();
  sendStop();
});
$("stop").addEventListener("click", (e) => {
  if (e.detail > 0 && performance.now() - stopPressedAt < 10_000) return;  // this press's STOP went out already
  sendStop();
});
// Escape stops the arm, as the button does, from anywhere on the page and from the 3D view (its frame is served from
// this origin, so it can be listened to); inside the tag form and the page's dialogs it means what it means in a
// form, cancel, so that someone labelling an earlier trial does not stop the one running.
const escapeStops = (e) => {
  if (e.key !== "Escape" || e.repeat) return;
  if (!$("tag").hidden && e.target instanceof Element && e.target.closest("#tag")) { $("tag").hidden = true; return; }
  const dialog = e.target instanceof Element ? e.target.closest("dialog[open]") : null;
  if (dialog) { dialog.close("cancel"); return; }
  $("stop").click();
};
document.addEventListener("keydown", escapeStops);
// On a phone viser puts its own controls in a sheet over the lower 60% of the 3D view, open when it appears. The page
// closes each sheet once, as it appears (a tap on its handle, "Connected", opens it again); a sheet someone opened
// stays open. Nothing is done where viser draws its controls otherwise (a wider view, another viser version).
const sheetsSeen = new WeakMap();  // sheet -> when first seen, or true once closed or left
function foldViserSheet(doc) {
  if (doc.defaultView.innerWidth > 640) return;  // viser's phone layout begins at 576 px (Mantine's xs)
  for (const sheet of doc.querySelectorAll('div[style*="position: fixed"][style*="bottom: 0px"]')) {
    const seen = sheetsSeen.get(sheet);
    if (seen === true) continue;
    const handle = [...sheet.querySelectorAll("div")].find((el) => el.style.cursor === "pointer");
    if (!handle || !handle.offsetHeight) continue;
    if (seen === undefined) sheetsSeen.set(sheet, performance.now());
    else if (performance.now() - seen > 3000) { sheetsSeen.set(sheet, true); continue; }  // opened since: by someone
    if (sheet.offsetHeight > 2 * handle.offsetHeight) { handle.click(); sheetsSeen.set(sheet, true); }
  }
}
$("scene").addEventListener("load", () => {
  let doc;
  try { doc = $("scene").contentWindow.document; } catch { return; /* another origin */ }
  doc.addEventListener("keydown", escapeStops);
  let queued = false;  // one look a frame, however many changes viser's page makes in it
  new MutationObserver(() => {
    if (queued) return;
    queued = true;
    requestAnimationFrame(() => { queued = false; foldViserSheet(doc); });
  }).observe(doc.body, { childList: true, subtree: true });
});
$("retreat").addEventListener("click", () => { $("retreat").disabled = true; api("POST", "/api/retreat").then(showState); });
$("tag-cancel").addEventListener("click", () => { $("tag").hidden = true; });
$("tag-scrub").addEventListener("input", () => showKeyframe(Number($("tag-scrub").value)));
// Save the tag; with "next", open the next failure to review, going down the table (older trials), then from the top.
let saving = false;  // pressed twice before the first save is back, it saves once
async function saveTag(next) {
  if (saving) return;
  saving = true;
  try { await saveAndOpen(next); } finally { saving = false; }
}
async function saveAndOpen(next) {
  const id = current.tagging;
  await api("PUT", `/api/trials/${id}/failure`, { cause: $("tag-cause").value || null, note: $("tag-note").value });
  flash(`trial ${id} tagged`);
  const trials = await loadTrials();
  renderTrials(trials);
  if (next) {
    const queue = trials.review.filter((t) => t.id !== id).sort((a, b) => b.id - a.id);
    const following = queue.find((t) => t.id < id) || queue[0];
    if (following) { openTag(following.id); return; }
    flash(`trial ${id} tagged; no other failure to review`);
  }
  $("tag").hidden = true; refresh().catch(() => {});
}
$("tag").addEventListener("submit", (e) => { e.preventDefault(); saveTag(false); });
$("tag-next").addEventListener("click", () => saveTag(true));
// Keys in the tag form, for whoever goes through many failures: 0 "none: it did not fail" and 1-9 the causes in the
// list's order, the arrow keys left and right step through the kept frames (not while typing the note), Enter is
// "Save, next" and Shift+Enter "Save tag". Esc cancels (escapeStops).
$("tag").addEventListener("keydown", (e) => {
  if (e.key === "Enter" && !e.isComposing && !(e.target instanceof HTMLButtonElement)) {
    e.preventDefault();
    if (!e.repeat) saveTag(!e.shiftKey);  // Enter held down does not go on saving down the queue
    return;
  }
  if (e.target === $("tag-note") || e.ctrlKey || e.metaKey || e.altKey) return;
  const options = $("tag-cause").options, k = Number(e.key);
  if (/^[0-9]$/.test(e.key) && k < options.length) { e.preventDefault(); $("tag-cause").selectedIndex = k; return; }
  const step = { ArrowLeft: -1, ArrowRight: 1 }[e.key], scrub = $("tag-scrub");
  if (step && current.keyframes.length > 1 && e.target !== scrub) {  // the slider steps by itself
    e.preventDefault();
    scrub.value = String(Math.min(Math.max(Number(scrub.value) + step, 0), current.keyframes.length - 1));
    showKeyframe(Number(scrub.value));
  }
});

// After a break in the connection the two live views need a new start: the tip view asks again from the new
// server's first frame (its numbers start again after a restart), and the 3D view's client (viser's) only retries
// while its own frame has the keyboard's focus, which on this page it seldom has, so it would stay "Inactive"; the
// 3D view opens again on the overview.
function reconnectViews() {
  startTipStream();
  try { $("scene").contentWindow.location.reload(); } catch { $("scene").src = $("scene").src; }
}
let eventsOpened = false;
function connectEvents() {
  const ws = new WebSocket(`${wsScheme}://${location.host}/api/events`);
  ws.onopen = () => { if (eventsOpened) reconnectViews(); eventsOpened = true; };  // back after a break
  ws.onmessage = (m) => {
    const ev = JSON.parse(m.data);
    if (ev.kind === "state") { $("state").textContent = ev.data.state; if (!AFTER_TRIAL.includes(ev.data.state)) $("retreat").disabled = true; }
    else if (ev.kind === "berries") renderBerries(ev.data.berries);
    else if (ev.kind === "plan") renderPlan(ev.data);
    else if (ev.kind === "servo") $("servo").textContent = `servo: ${ev.data.phase}, box ${(ev.data.box_fraction * 100).toFixed(0)}% of the width`;
    else if (ev.kind === "trial") refresh().catch(() => {});
    else if (ev.kind === "calibration") showCalibration(ev.data);
    else if (ev.kind === "notice") flash(ev.data.text);  // e.g. a click in the 3D view that was refused
  };
  ws.onclose = () => setTimeout(connectEvents, 1000);
}

// In a tunnel the wifi drops: say so when the robot has not answered for a while, rather than show a stale state.
// The page may itself be held up (a slow phone drawing the 3D view, a tab in the background): its timers and the
// answers it has been sent then wait their turn for seconds, and the time since the last answer it read grows though
// the robot answered at once. So silence counts only once a request failed, or once the page has run STALE_CHECKS of
// its own checks (3 s of them on a page that keeps time) since it last read an answer.
const STALE_S = 3, CHECK_MS = 500, STALE_CHECKS = (STALE_S * 1000) / CHECK_MS;
let lastAnswer = Date.now(), checksSinceAnswer = 0, pollFailed = false, tokenRefused = false;
function pollState() {
  api("GET", "/api/state").then((st) => {
    lastAnswer = Date.now(); checksSinceAnswer = 0; pollFailed = tokenRefused = false;
    showState(st);
  }).catch((e) => { pollFailed = true; tokenRefused = e.status === 401; });  // 401: the console has another token
}
function robotSilent(age) { return age > STALE_S && (pollFailed || checksSinceAnswer >= STALE_CHECKS); }
function showConnection() {
  const age = (Date.now() - lastAnswer) / 1000, stale = robotSilent(age);
  // The server not answering, the robot behind it failed, or the data directory taking no writes (the disk full) or
  // nearly full.
  $("offline").hidden = !stale && !current.robotError && !current.storeError && !current.diskLow;
  document.body.classList.toggle("stale", stale);
  if (stale && tokenRefused) $("offline").textContent = "The console refuses this page's access token (it was started with another): STOP from this page does not reach the robot. Open the URL the console printed at start, which carries ?token=, again.";
  else if (stale) $("offline").textContent = `No answer from the robot for ${age.toFixed(0)} s: this page may be out of date and STOP may not reach it. Retrying…`;
  else {
    const store = current.storeError ? `Trials are not being recorded: ${current.storeError}. Free space on its disk.` : "";
    $("offline").textContent = [current.robotError ? `${sentence(current.robotError)}.` : "", store, current.diskLow].filter(Boolean).join(" ");
  }
}

(async () => {
  CAUSES = await api("GET", "/api/causes");
  // Each option shows its key (the tag form's keys: 0 for none, then 1-9).
  $("tag-cause").innerHTML = `<option value="">0 · none: it did not fail</option>` + CAUSES.map((c, i) => `<option value="${c}">${i < 9 ? `${i + 1} · ` : ""}${c}</option>`).join("");
  await refresh();
  connectEvents();
  setInterval(pollState, 1000);
  setInterval(() => { checksSinceAnswer += 1; showConnection(); showTipAge(); }, CHECK_MS);
})();
