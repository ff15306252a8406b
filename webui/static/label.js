// The labelling page: one pair at a time, synchronised videos, keys, undo, an outbox that
// keeps every answer until the service has acknowledged it.
//
// An answer is held for UNDO_MS before it is sent: `u` takes it back while the pair is still
// leased to this person (nothing was stored). The next pair is fetched at once, asking the
// service not to hand back the held one. Answers not yet acknowledged live in localStorage
// (the outbox, one per annotator: answers are only ever sent as the person who gave them), so a
// reload, a lost connection, a restarting service or logging out loses none of them.

import { $, api, session, show } from "./common.js";
import { renderMarkdown } from "./markdown.js";

const params = new URLSearchParams(location.search);
const UNDO_MS = Number(params.get("undo_ms") ?? 2500);
const RUN_KEY = "rlhf.run";
const runId = (value) => (/^\d+$/.test(value ?? "") ? value : "");  // a run id, or "" for any run
let RUN_ID = runId(params.get("run") ?? localStorage.getItem(RUN_KEY));
let OUTBOX_KEY = null;  // rlhf.outbox.<annotator id>, once logged in
const SPEED_KEY = "rlhf.speed";
// rlhf.instructions.<run id>: the version of the run's instructions this browser has shown in full
const SEEN_KEY = (run) => `rlhf.instructions.${run}`;

const left = $("left");
const right = $("right");
const videos = [left, right];
let current = null;      // the pair on screen (an AssignedQuery)
let shownAt = 0;
let held = null;         // {query, choice, response_ms, timer} within its undo window
let labelled = 0;        // in this sitting
let polling = null;
let flushing = false;
let asking = 0;          // the latest `next` request: an earlier one answering late is not shown
let loading = 0;         // `next` requests in flight: the empty-queue poll waits for them
let generation = 0;      // bumped when the pair on screen is chosen by hand (undo, run picker):
                         // a `next` answer that was on its way by then is not shown
// page timings (ms since navigation), read by `make bench-webui`
const timings = (window.rlhfTimings = { ready: null, shown: [], playing: [], answered: [] });

// --- messages ----------------------------------------------------------------------------

function banner(text, kind = "error") {
  const element = $("banner");
  element.textContent = text ?? "";
  element.className = kind === "info" ? "banner info" : "banner";
  show(element, Boolean(text));
}

// an answer that was not stored: this stays until dismissed (the banner above is cleared as
// soon as the service answers again)
function notice(text) {
  $("notice-text").textContent = text;
  show($("notice"), true);
}

function fillRuns(runs, total) {
  const select = $("run");
  const option = (value, text) => Object.assign(document.createElement("option"), { value, textContent: text });
  const options = [option("", `any run (${total} waiting)`)].concat(
    runs.map((r) => option(String(r.run_id), `${r.name} · ${r.env} (${r.ready} waiting)`)));
  if (RUN_ID && !runs.some((r) => String(r.run_id) === RUN_ID)) options.push(option(RUN_ID, `run ${RUN_ID}`));
  select.replaceChildren(...options);
  select.value = RUN_ID;
}

async function refreshStatus() {
  let waiting = "";
  try {
    const [w, all] = await Promise.all([
      api("GET", "/api/v1/queries/waiting" + (RUN_ID ? `?run_id=${RUN_ID}` : "")),
      RUN_ID ? api("GET", "/api/v1/queries/waiting") : null,
    ]);
    // the pair on screen is this labeller's, not the queue's: say so rather than "0 waiting" beside it
    waiting = current ? ` · this pair on screen, ${w.ready} more waiting in the queue`
      : ` · ${w.ready} waiting in the queue`;
    if (document.activeElement !== $("run")) fillRuns(w.runs, (all ?? w).ready);
  } catch { /* the banner reports connection problems */ }
  const pending = outbox().length;
  $("status").textContent = `You labelled ${labelled} in this sitting${waiting}` +
    (pending ? ` · ${pending} answer(s) not yet sent` : "");
}

// --- the outbox --------------------------------------------------------------------------

function outbox() {
  if (!OUTBOX_KEY) return [];
  try { return JSON.parse(localStorage.getItem(OUTBOX_KEY) ?? "[]"); } catch { return []; }
}

// an answer leaves the outbox by its pair, not by its place: another tab may have changed the list
function drop(answer) { saveOutbox(outbox().filter((a) => a.query_id !== answer.query_id)); }

// what the service stores: the answer, and the version of the instructions its pair was shown with
function body(answer) {
  return { choice: answer.choice, response_ms: answer.response_ms, instructions_version: answer.instructions_version };
}

function heldAnswer() {
  return { query_id: held.query.id, choice: held.choice, response_ms: held.response_ms,
    instructions_version: held.query.instructions_version };
}

function saveOutbox(items) { localStorage.setItem(OUTBOX_KEY, JSON.stringify(items)); }

function enqueue(answer) {
  saveOutbox([...outbox().filter((a) => a.query_id !== answer.query_id), answer]);
}

async function flush({ keepalive = false } = {}) {
  if (flushing) return;
  flushing = true;
  let delay = 1000;
  try {
    while (outbox().length) {
      const answer = outbox()[0];
      try {
        await api("POST", `/api/v1/queries/${answer.query_id}/labels`, body(answer), { keepalive });
        labelled += 1;
        drop(answer);
        banner(null);
      } catch (e) {
        if (e.status === 409 && /already labeled/.test(e.message)) {
          drop(answer);  // it was stored before the connection dropped (or by another tab)
        } else if (e.status >= 400 && e.status < 500 && ![401, 408, 429].includes(e.status)) {
          drop(answer);  // the service will never take it (409 lease gone, 404, 422, 403, 413, ...)
          notice(`Your answer to pair ${answer.query_id} was not stored: ${e.message}.`);
        } else if (e.status === 401) {
          banner("Your session has ended: log in again; your answers are kept until then.");
          logInAgain();
          return;
        } else {  // unreachable or 5xx: keep it and try again
          banner(`Can't reach the labeling service (${e.message}). Your answer is kept and will be sent when it is back.`);
          await new Promise((r) => setTimeout(r, delay));
          delay = Math.min(delay * 2, 15000);
        }
      }
    }
  } finally {
    flushing = false;
    refreshStatus();
  }
}

// the session ended (expired, logged out elsewhere, revoked): the page starts again at the login
// form; the outbox stays in localStorage and goes once the same person is back
function logInAgain() {
  if (polling) { clearInterval(polling); polling = null; }
  setTimeout(() => location.reload(), 1500);  // long enough to read the banner
}

// --- the pair ----------------------------------------------------------------------------

function setSpeed(rate) {
  for (const v of videos) v.playbackRate = rate;
  localStorage.setItem(SPEED_KEY, String(rate));
  $("speed").value = String(rate);
}

function playing() { return !left.paused; }

function setPlaying(on) {
  for (const v of videos) (on ? v.play() : v.pause())?.catch?.(() => {});
  $("play").innerHTML = on ? "Pause <kbd>space</kbd>" : "Play <kbd>space</kbd>";
  $("play").setAttribute("aria-label", on ? "Pause both (space)" : "Play both (space)");
}

function restart() {
  for (const v of videos) v.currentTime = 0;
  setPlaying(true);
}

// keep the right video on the left one's clock (they have the same length)
left.addEventListener("timeupdate", () => {
  if (Math.abs(right.currentTime - left.currentTime) > 0.15 && right.readyState >= 2) right.currentTime = left.currentTime;
});

// The run's instructions above the pair: in full the first time this browser shows their version,
// folded (one click away) on every pair after; a new version (an admin edited them) unfolds again.
function showInstructions(query) {
  const panel = $("instructions");
  if (!query.instructions) { show(panel, false); return; }
  const version = String(query.instructions_version);
  if (panel.dataset.run !== String(query.run_id) || panel.dataset.version !== version) {
    $("instructions-text").innerHTML = renderMarkdown(query.instructions);  // escaped, then a safe subset
    $("instructions-version").textContent = `(version ${version})`;
    panel.dataset.run = String(query.run_id);
    panel.dataset.version = version;
  }
  let seen = null;
  try { seen = localStorage.getItem(SEEN_KEY(query.run_id)); } catch { /* storage off: always in full */ }
  panel.open = seen !== version;
  try { localStorage.setItem(SEEN_KEY(query.run_id), version); } catch { /* as above */ }
  show(panel, true);
}

function display(query) {
  current = query;
  showInstructions(query);
  const pair = $("pair");
  pair.dataset.queryId = query.id;
  pair.dataset.leftStart = query.segments[0].start_step;
  pair.dataset.rightStart = query.segments[1].start_step;
  left.src = query.videos.left;
  right.src = query.videos.right;
  const rate = Number(localStorage.getItem(SPEED_KEY) ?? 1);
  for (const v of videos) { v.defaultPlaybackRate = rate; v.playbackRate = rate; }
  setPlaying(true);
  shownAt = performance.now();
  timings.shown.push(shownAt);
  let started = 0;
  for (const v of videos) {
    v.addEventListener("playing", () => { if (++started === 2) timings.playing.push(performance.now()); }, { once: true });
  }
  show($("empty"), false);
  show($("work"), true);
  setAnswering(true);
}

// A keyboard user who answered with a focused button keeps that focus for the next pair: the
// button is disabled while nothing is on screen, which would send focus back to the page.
let refocus = null;

function setAnswering(enabled) {
  for (const id of ["answer-left", "answer-right", "answer-equal", "answer-skip"]) $(id).disabled = !enabled;
  if (!enabled || !refocus) return;
  const active = document.activeElement;
  if (!active || active === document.body || active.disabled) $(refocus).focus();
  refocus = null;
}

function focusedAnswerButton() {
  const active = document.activeElement;
  return active?.closest?.(".answers button") ? active : null;
}

function nothingWaiting() {
  current = null;
  show($("empty"), true);
  // the pair just answered stays in view, with its Undo button, until its answer is sent
  if (held) setAnswering(false); else hidePair();
  startPolling();
}

function hidePair() {
  for (const v of videos) { v.removeAttribute("src"); v.load(); }
  $("pair").dataset.queryId = "";
  show($("work"), false);
}

function startPolling() {
  if (!polling) polling = setInterval(() => { if (!loading) loadNext(); }, 2000);
}

async function loadNext() {
  const query = new URLSearchParams();
  if (RUN_ID) query.set("run_id", RUN_ID);
  // neither the answer in its undo window nor those still being sent may come back
  const exclude = [...new Set([held?.query.id, ...outbox().map((a) => a.query_id)])].filter(Boolean).slice(0, 20);
  for (const id of exclude) query.append("exclude", id);
  const asked = generation;
  const ticket = ++asking;
  loading += 1;
  try {
    const next = await api("GET", "/api/v1/queries/next?" + query);
    // the pair on screen was chosen meanwhile (undo, run picker), or a later request was sent:
    // this answer is stale (a pair it holds comes back later)
    if (asked !== generation || ticket !== asking) return;
    if (next === null) {
      if (current === null || held?.query.id === current.id) nothingWaiting();
    } else {
      if (polling) { clearInterval(polling); polling = null; }
      display(next);
    }
    if (!outbox().length) banner(null);
  } catch (e) {
    if (e.status === 401) { logInAgain(); return; }
    if (ticket === asking) {
      banner(e.status === 0 || e.status >= 500 ? `Can't reach the labeling service (${e.message}); retrying.` :
        `Could not get the next pair: ${e.message}`);
      startPolling();
    }
  } finally {
    loading -= 1;
  }
  refreshStatus();
}

// --- answers and undo ----------------------------------------------------------------------

// Undo is disabled once its answer is sent: a keyboard user on it goes back to the answers
function disableUndo() {
  if (document.activeElement === $("undo") && held) {
    refocus = `answer-${held.choice}`;
    if (!$(refocus).disabled) { $(refocus).focus(); refocus = null; }  // else when the next pair shows
  }
  $("undo").disabled = true;
}

function commitHeld() {
  if (!held) return;
  clearTimeout(held.timer);
  enqueue(heldAnswer());
  disableUndo();
  held = null;
  $("toast").textContent = "";
  if (current === null) hidePair();  // nothing came after it
  flush();
}

const WORDS = { left: "Left is better", right: "Right is better", equal: "Equally good", skip: "Can't tell" };

function answer(choice) {
  if (!current || (held && held.query.id === current.id)) return;
  commitHeld();  // an earlier answer still in its window goes now
  timings.answered.push(performance.now());
  const response_ms = Math.min(Math.round(performance.now() - shownAt), 86_400_000);  // the API's limit: a day
  held = { query: current, choice, response_ms, timer: setTimeout(commitHeld, UNDO_MS) };
  refocus = focusedAnswerButton()?.id ?? null;
  $("undo").disabled = false;
  $("toast").textContent = `“${WORDS[choice]}” for pair ${current.id}: sent in ${(UNDO_MS / 1000).toFixed(1)} s. Press U to undo.`;
  setAnswering(false);
  loadNext();
}

function undo() {
  if (!held) {
    $("toast").textContent = "Nothing to undo: an answer can be taken back only in the seconds before it is sent.";
    return;
  }
  clearTimeout(held.timer);
  const query = held.query;
  if (focusedAnswerButton()) refocus = `answer-${held.choice}`;  // back to the answer taken back
  held = null;
  generation += 1;
  $("undo").disabled = true;
  $("toast").textContent = `Answer to pair ${query.id} taken back.`;
  if (polling) { clearInterval(polling); polling = null; }
  display(query);  // still leased to this person; the pair fetched meanwhile comes back next
}

// --- wiring ------------------------------------------------------------------------------

function wire() {
  for (const button of document.querySelectorAll("[data-choice]")) {
    // the second click of a double click would answer the next pair, unseen
    button.addEventListener("click", (event) => { if (event.detail <= 1) answer(button.dataset.choice); });
  }
  $("undo").addEventListener("click", undo);
  $("policy").addEventListener("toggle", showPolicy);
  $("notice-close").addEventListener("click", () => show($("notice"), false));
  $("play").addEventListener("click", () => setPlaying(!playing()));
  $("restart").addEventListener("click", restart);
  $("speed").addEventListener("change", (e) => { setSpeed(Number(e.target.value)); e.target.blur(); });
  $("run").addEventListener("change", (e) => {  // the pair on screen is let go (its lease runs out)
    RUN_ID = runId(e.target.value);
    localStorage.setItem(RUN_KEY, RUN_ID);
    generation += 1;
    e.target.blur();
    current = null;
    loadNext();
  });
  document.addEventListener("keydown", (event) => {
    if (event.target.closest?.("input, select, textarea") || event.metaKey || event.ctrlKey || event.altKey) return;
    // Enter held on a focused answer button would click it again for every pair that comes
    if (event.key === "Enter" && event.repeat) { event.preventDefault(); return; }
    const actions = {
      ArrowLeft: () => answer("left"), ArrowRight: () => answer("right"), ArrowDown: () => answer("equal"),
      "=": () => answer("equal"), s: () => answer("skip"), S: () => answer("skip"), u: undo, U: undo,
      " ": () => setPlaying(!playing()),
    };
    const action = actions[event.key];
    if (!action) return;
    event.preventDefault();
    if (!event.repeat) action();  // a held key would answer every pair that comes, unseen
  });
  // leaving the page, or the page going out of sight (a phone may then freeze or discard it
  // without a pagehide), sends an answer still in its undo window; it stays in the outbox
  addEventListener("pagehide", sendBeforeLeaving);
  document.addEventListener("visibilitychange", () => { if (document.visibilityState === "hidden") sendBeforeLeaving(); });
  addEventListener("online", () => flush());
  setInterval(refreshStatus, 5000);
  setInterval(() => { if (outbox().length) flush(); }, 10000);
}

// The run's latest policy video, fetched only when the person opens the panel (and again when
// they reopen it), so that it never competes with the next pair's videos.
async function showPolicy() {
  const panel = $("policy"), video = $("policy-video"), caption = $("policy-caption");
  if (!panel.open) { video.pause(); return; }
  const run = current?.run_id ?? (RUN_ID || null);
  if (!run) { caption.textContent = "Pick a run, or wait for a pair: the video is of the pair's run."; return; }
  try {
    const [latest] = await api("GET", `/api/v1/runs/${run}/evaluations`);
    if (!latest) {
      caption.textContent = "No evaluation video yet: the trainer uploads one at each evaluation.";
      show(video, false);
      return;
    }
    caption.textContent = `Run ${run} at step ${latest.step.toLocaleString()}, after ${latest.queries} queries.`;
    if (video.dataset.src !== latest.video) { video.src = latest.video; video.dataset.src = latest.video; }
    video.dataset.step = latest.step;
    show(video, true);
    video.play().catch(() => {});
  } catch (e) {
    caption.textContent = `The video could not be loaded: ${e.message}`;
  }
}

function sendBeforeLeaving() {
  if (held) {
    clearTimeout(held.timer);
    enqueue(heldAnswer());
    disableUndo();
    held = null;
    $("toast").textContent = "";
  }
  if (!flushing) { if (outbox().length) flush({ keepalive: true }); return; }
  // a POST is in flight, and the page may be gone before it ends: send every answer now with
  // keepalive; one stored twice over is refused as "already labeled"
  for (const a of outbox()) {
    api("POST", `/api/v1/queries/${a.query_id}/labels`, body(a), { keepalive: true }).then(() => drop(a), () => {});
  }
}

// before logging out (which ends the session, so the outbox could not be sent): send what is
// waiting, for up to 5 s; what the service cannot take now stays in this browser's outbox
async function sendBeforeLogout() {
  commitHeld();
  const sent = (async () => {
    while (outbox().length) {
      if (flushing) { await new Promise((r) => setTimeout(r, 100)); continue; }
      await flush();
      if (outbox().length) return;  // refused for now (401)
    }
  })();
  await Promise.race([sent, new Promise((r) => setTimeout(r, 5000))]);
}

async function main() {
  const me = await session({ roles: ["labeler", "teacher", "admin"], beforeLogout: sendBeforeLogout });
  OUTBOX_KEY = `rlhf.outbox.${me.id}`;
  show($("labeler"), true);
  $("speed").value = localStorage.getItem(SPEED_KEY) ?? "1";
  wire();
  flush();  // in the background: an answer the service keeps refusing must not hold up the first pair
  await loadNext();
  document.body.dataset.ready = "true";
  timings.ready = performance.now();
}

main();
