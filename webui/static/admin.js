// The admin dashboard: runs, a run's batches, curves and annotators, a batch's queries with
// their videos and selection records, and token management. Hash routes: #runs, #run/ID,
// #batch/ID, #tokens. Views refresh every few seconds while shown.

import { $, api, fmt, session, show } from "./common.js";
import { escapeHtml, renderMarkdown } from "./markdown.js";

const view = $("view");
const charts = [];
let refreshTimer = null;

// the service's times are UTC; some carry their offset already
const when = (iso) => new Date(/[zZ]|[+-]\d\d:\d\d$/.test(iso) ? iso : iso + "Z");
// queries withdrawn by a later batch gave their budget back: they do not count as asked
const asked = (r) => r.n_queries - (r.n_withdrawn ?? 0);
const withdrawnNote = (n) => n ? ` <span class="muted withdrawn">(${n} withdrawn)</span>` : "";
// a query skipped by everyone it went to (up to the run's max_skips) is final but has no answer
const skippedOut = (n) => n ? ` <span class="muted skipped-out">(${n} skipped by all)</span>` : "";
const esc = (value) => String(value ?? "").replace(/[&<>"']/g, (c) => ({ "&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;", "'": "&#39;" })[c]);

function banner(text) {
  $("banner").textContent = text ?? "";
  show($("banner"), Boolean(text));
}

function clearCharts() {
  while (charts.length) charts.pop().destroy();
}

function lineChart(canvas, title, points, color) {
  const chart = new Chart(canvas, {
    type: "line",
    data: { datasets: [{ label: title, data: points, borderColor: color, backgroundColor: color, pointRadius: 2, tension: 0.1 }] },
    options: {
      animation: false, maintainAspectRatio: false, parsing: false,
      scales: { x: { type: "linear", title: { display: true, text: "environment steps" } }, y: { title: { display: true, text: title } } },
      plugins: { legend: { display: false }, title: { display: true, text: title } },
    },
  });
  charts.push(chart);
  return chart;
}

// --- runs ----------------------------------------------------------------------------------

async function runsView(_id, _first, live = () => true) {
  const runs = await api("GET", "/api/v1/runs");
  if (!live()) return;
  const rows = runs.map((r) => {
    const budget = Number.isFinite(r.config?.budget) ? r.config.budget : null;  // config is the trainer's JSON
    return `<tr class="clickable" tabindex="0" data-href="#run/${r.id}">
      <td>${r.id}</td><td><a href="#run/${r.id}">${esc(r.name)}</a></td><td>${esc(r.env)}</td><td>${esc(r.method)}</td>
      <td>${esc(r.status)}</td><td>${asked(r)}${budget ? ` / ${budget}` : ""}
        ${budget ? `<progress max="${budget}" value="${asked(r)}" aria-label="budget used"></progress>` : ""}</td>
      <td>${r.n_labeled} / ${r.n_queries}${skippedOut(r.n_skipped_out)}</td><td>${r.n_labels}</td></tr>`;
  }).join("");
  view.innerHTML = `<div class="card"><h2>Runs</h2>
    <table aria-label="Runs"><thead><tr><th>id</th><th>name</th><th>env</th><th>scheme</th><th>status</th>
      <th>queries asked / budget</th><th>labelled</th><th>labels</th></tr></thead>
    <tbody>${rows || `<tr><td colspan="8" class="muted">No runs yet.</td></tr>`}</tbody></table></div>`;
  for (const row of view.querySelectorAll("tr[data-href]")) {
    const go = () => { location.hash = row.dataset.href; };
    row.addEventListener("click", go);
    row.addEventListener("keydown", (e) => { if (e.key === "Enter") go(); });
  }
}

// --- one run -------------------------------------------------------------------------------

async function runView(runId, first, live = () => true) {
  const [run, batches, metrics, stats, pace, evaluations] = await Promise.all([
    api("GET", `/api/v1/runs/${runId}`), api("GET", `/api/v1/runs/${runId}/batches`),
    api("GET", `/api/v1/runs/${runId}/metrics`), api("GET", `/api/v1/runs/${runId}/stats`),
    api("GET", `/api/v1/runs/${runId}/pace`), api("GET", `/api/v1/runs/${runId}/evaluations`),
  ]);
  if (!live()) return;
  const series = Object.create(null);  // metric names are the trainer's: `constructor` is one too
  for (const m of metrics) (series[m.name] ??= []).push({ x: m.step, y: m.value });
  const success = (series.eval_success ?? []).some((p) => Number.isFinite(p.y));
  // a behaviour taught with no task reward: no true return exists; its curve is the learned
  // reward's return (on that reward's own scale), and the videos are what tell
  const noReward = run.task_reward === false;
  const returnSeries = noReward ? "learned_return" : success ? "eval_success" : "eval_return";
  const returnTitle = noReward ? "learned reward's return (its own scale)" : success ? "success rate" : "true return";
  const batchRows = batches.map((b) => `<tr class="clickable" tabindex="0" data-href="#batch/${b.id}">
      <td><a href="#batch/${b.id}">${b.index}</a></td><td>${esc(b.status)}</td>
      <td><progress max="${b.n_queries}" value="${b.n_labeled}" aria-label="batch ${b.index} labelled"></progress>
        <span class="batch-progress">${b.n_labeled} / ${b.n_queries}</span>${skippedOut(b.n_skipped_out)}${withdrawnNote(b.n_withdrawn)}</td>
      <td>${when(b.created_at).toLocaleString()}</td></tr>`).join("");
  const people = stats.annotators.map((a) => `<tr><td>${esc(a.name)}</td><td>${esc(a.source)}</td><td>${a.labels}</td>
      <td>${a.median_response_ms === null ? "–" : (a.median_response_ms / 1000).toFixed(1) + " s"}</td>
      <td>${a.left_share === null ? "–" : Math.round(a.left_share * 100) + "% left"}</td>
      <td>${a.agreement === null ? "–" : Math.round(a.agreement * 100) + "%"} <span class="muted">(${a.judged})</span></td></tr>`).join("");
  if (first) {
    clearCharts();
    view.innerHTML = `<p><a href="#runs">← Runs</a></p>
      <div class="card"><h2 id="run-title"></h2><p id="run-summary" class="muted"></p>
        <p><a href="/api/v1/runs/${run.id}/export" download>Export queries and labels (JSON Lines)</a></p></div>
      <div class="card instructions-card"><h3>Instructions for the people labelling <span id="instructions-version" class="muted"></span></h3>
        <div id="run-instructions" class="markdown"></div>
        <details id="instructions-edit" class="instructions-edit"><summary>Edit them</summary>
          <form id="instructions-form">
            <label for="instructions-input">Markdown without HTML (paragraphs, - lists, **bold**, *italic*, \`code\`,
              [links](https://...)), at most 10,000 characters. Saving makes a new version: the pairs handed out from
              then on show it, and each label records the version it was given under.</label>
            <textarea id="instructions-input" maxlength="10000"></textarea>
            <button class="primary" type="submit">Save as a new version</button>
            <p id="instructions-error" class="error" role="alert"></p>
          </form></details>
        <details id="instructions-history" class="instructions-edit" hidden><summary>Earlier versions</summary>
          <ol id="instructions-versions" reversed></ol></details></div>
      <div class="card"><h3>What the policy does</h3>
        <p class="muted">One deterministic episode at each evaluation, latest first. Pick one to play it on the left, or
          “compare” to play it on the right beside it.</p>
        <div class="policy-players"><figure><video id="policy-left" controls muted loop playsinline aria-label="policy video"></video>
          <figcaption id="policy-left-caption" class="muted"></figcaption></figure>
          <figure><video id="policy-right" controls muted loop playsinline aria-label="policy video to compare"></video>
          <figcaption id="policy-right-caption" class="muted">Pick “compare” on an earlier evaluation.</figcaption></figure></div>
        <ol id="policy-timeline" class="policy-timeline" aria-label="Evaluations"></ol></div>
      <div class="card"><h3>Learning curves</h3><div class="charts">
        <div class="chart"><canvas id="chart-return" aria-label="true return or success rate against environment steps" role="img"></canvas></div>
        <div class="chart"><canvas id="chart-accuracy" aria-label="reward model accuracy on fresh on-policy pairs and on its training labels, against environment steps" role="img"></canvas></div>
        <div class="chart"><canvas id="chart-choices" aria-label="label distribution" role="img"></canvas></div>
        <div class="chart"><canvas id="chart-sessions" aria-label="queries asked in each feedback session" role="img"></canvas></div></div></div>
      <div class="card"><h3>Pace: queries asked, answered, and how old they were when answered</h3>
        <p id="pace-summary"></p>
        <table aria-label="Pace"><thead><tr><th></th><th>${pace.recent_window_s < pace.window_s ? `since the run began (${Math.max(1, Math.round(pace.recent_window_s / 60))} min)` : `last ${Math.round(pace.window_s / 60)} minutes`}</th><th>whole run</th></tr></thead>
          <tbody id="pace-rates"></tbody></table>
        <table aria-label="Age at answer"><thead><tr><th>age at answer</th><th>median</th><th>mean</th><th>90th percentile</th></tr></thead>
          <tbody id="pace-ages"></tbody></table>
        <div class="charts">
          <div class="chart"><canvas id="chart-pace" aria-label="queries asked and labels given against minutes since the first batch" role="img"></canvas></div>
          <div class="chart"><canvas id="chart-age" aria-label="age at answer in environment steps against the step of the answer" role="img"></canvas></div></div></div>
      <div class="card"><h3>Batches</h3><table aria-label="Batches"><thead><tr><th>batch</th><th>status</th><th>labelled</th><th>created</th></tr></thead>
        <tbody id="batch-rows"></tbody></table></div>
      <div class="card"><h3>Annotators</h3><table aria-label="Annotators"><thead><tr><th>name</th><th>source</th><th>labels</th>
        <th>median response</th><th>position bias</th><th>agreement with true reward</th></tr></thead><tbody id="people"></tbody></table></div>`;
    lineChart($("chart-return"), returnTitle, series[returnSeries] ?? [], "#1f6feb");
    // the reward where the policy goes (fresh pairs from its own episodes, judged by the true
    // reward: only where the trainer knows it) beside the accuracy on the labels it was fitted to
    const accuracyChart = lineChart($("chart-accuracy"), "reward model accuracy", series.onpolicy_accuracy ?? [], "#1a7f37");
    accuracyChart.data.datasets[0].label = "on-policy pairs (true reward)";
    accuracyChart.data.datasets.push({ label: "its own training labels", data: series.reward_accuracy ?? [],
      borderColor: "#8c959f", backgroundColor: "#8c959f", borderDash: [4, 3], pointRadius: 2, tension: 0.1 });
    accuracyChart.options.plugins.legend.display = true;
    charts.push(new Chart($("chart-choices"), {
      type: "bar",
      data: { labels: ["left", "right", "equal", "skip"], datasets: [{ label: "labels", data: [], backgroundColor: ["#1f6feb", "#8250df", "#9a6700", "#8c959f"] }] },
      options: { animation: false, maintainAspectRatio: false, plugins: { legend: { display: false }, title: { display: true, text: "label distribution" } } },
    }));
    // DUO asks K <= the session's batch (its elbow picks K): this shows what each session asked
    const perSession = run.config?.queries_per_session;
    charts.push(new Chart($("chart-sessions"), {
      type: "bar",
      data: { labels: [], datasets: [{ label: "queries asked", data: [], backgroundColor: "#1f6feb" }] },
      options: {
        animation: false, maintainAspectRatio: false,
        scales: { x: { title: { display: true, text: "feedback session (batch)" } },
                  y: { beginAtZero: true, suggestedMax: perSession, title: { display: true, text: "queries" } } },
        plugins: { legend: { display: false },
                   title: { display: true, text: perSession ? `queries per session (batch size ${perSession})` : "queries per session" } },
      },
    }));
    // asked against answered over time: the gap between the two is the queue a person faces
    const paceChart = lineChart($("chart-pace"), "queries asked and labels given", [], "#1f6feb");
    Object.assign(paceChart.data.datasets[0], { label: "queries asked", stepped: "after", pointRadius: 0 });
    paceChart.data.datasets.push({ label: "labels given", data: [], borderColor: "#1a7f37", backgroundColor: "#1a7f37",
      pointRadius: 0, stepped: "after" });
    paceChart.options.scales.x.title.text = "minutes since the first batch";
    paceChart.options.scales.y.title.text = "so far";
    paceChart.options.plugins.legend.display = true;
    const ageChart = lineChart($("chart-age"), "age at answer (env steps)", [], "#9a6700");
    Object.assign(ageChart.data.datasets[0], { showLine: false, pointRadius: 3 });
    wireInstructions(run.id);
  }
  showRunInstructions(run);
  $("run-title").textContent = `Run ${run.id}: ${run.name}`;
  $("run-summary").textContent = `${run.env} · ${run.method} · ${run.status} · ${asked(run)} queries asked` +
    (run.config?.budget ? ` of a budget of ${run.config.budget}` : "") + ` · ${run.n_labels} labels` +
    (noReward ? " · taught with no task reward: judge it by the policy's videos" : "");
  $("batch-rows").innerHTML = batchRows || `<tr><td colspan="4" class="muted">No batches yet.</td></tr>`;
  $("people").innerHTML = people || `<tr><td colspan="6" class="muted">No labels yet.</td></tr>`;
  showPace(run, pace);
  showPolicyVideos(evaluations, first);
  const [returns, accuracy, choices, sessions, paceChart, ageChart] = charts;
  const start = pace.timeline.length ? when(pace.timeline[0].at) : null;
  const minutes = (p) => (when(p.at) - start) / 60000;
  paceChart.data.datasets[0].data = pace.timeline.map((p) => ({ x: minutes(p), y: p.asked }));
  paceChart.data.datasets[1].data = pace.timeline.map((p) => ({ x: minutes(p), y: p.labels }));
  ageChart.data.datasets[0].data = pace.ages.filter((a) => a.step !== null).map((a) => ({ x: a.step, y: a.age_steps }));
  sessions.data.labels = batches.map((b) => b.index);
  sessions.data.datasets[0].data = batches.map((b) => b.n_queries);
  returns.data.datasets[0].data = series[returnSeries] ?? [];  // a success rate can appear after the first draw
  returns.data.datasets[0].label = returnTitle;
  returns.options.plugins.title.text = returnTitle;
  returns.options.scales.y.title.text = returnTitle;
  accuracy.data.datasets[0].data = series.onpolicy_accuracy ?? [];
  accuracy.data.datasets[1].data = series.reward_accuracy ?? [];
  choices.data.datasets[0].data = ["left", "right", "equal", "skip"].map((c) => stats.choices[c]);
  for (const chart of charts) chart.update();
  for (const row of view.querySelectorAll("tr[data-href]")) {
    row.onclick = () => { location.hash = row.dataset.href; };
    row.onkeydown = (e) => { if (e.key === "Enter") location.hash = row.dataset.href; };
  }
}

// The policy's videos (GET /runs/{id}/evaluations): a timeline, latest first; the newest plays
// on the left until another is picked; "compare" plays one on the right.
const policyView = { left: null, right: null, steps: "" };
// The run's labelling instructions, rendered as the labelling page shows them (escaped, then a
// safe subset of Markdown); redrawn only when their version moves on.
function showRunInstructions(run) {
  const shown = $("run-instructions");
  if (shown.dataset.version === String(run.instructions_version)) return;
  shown.dataset.version = String(run.instructions_version);
  shown.dataset.text = run.instructions ?? "";
  if (run.instructions) shown.innerHTML = renderMarkdown(run.instructions);
  else shown.innerHTML = `<p class="muted">None yet: the people labelling see only the pair. Add some below.</p>`;
  $("instructions-version").textContent = run.instructions_version ? `(version ${run.instructions_version})` : "";
  if (run.instructions_version > 1) showEarlierInstructions(run.id);
  else $("instructions-history").hidden = true;
}

// every version before the current one (GET /runs/{id}/instructions), newest first: what the
// labels given under them were told; the texts are rendered as the labelling page showed them
async function showEarlierInstructions(runId) {
  let history;
  try {
    history = await api("GET", `/api/v1/runs/${runId}/instructions`);
  } catch { return; }  // the card still shows the current text
  const earlier = history.versions.filter((v) => v.version < history.version).reverse();
  const list = $("instructions-versions");
  list.replaceChildren(...earlier.map((v) => {
    const item = document.createElement("li");
    item.value = v.version;
    item.className = "instructions-version";
    const when = v.created_at ? new Date(v.created_at + (v.created_at.endsWith("Z") ? "" : "Z")).toLocaleString() : "";
    item.innerHTML = `<p class="muted">version ${v.version}${when ? ` · ${escapeHtml(when)}` : ""}</p>` +
      `<div class="markdown">${renderMarkdown(v.instructions)}</div>`;
    return item;
  }));
  $("instructions-history").hidden = earlier.length === 0;
}

// the edit box starts from the text shown when it is opened; saving names that version, so that
// an edit made meanwhile by someone else is not overwritten (a 409 says so)
function wireInstructions(runId) {
  const edit = $("instructions-edit"), input = $("instructions-input"), error = $("instructions-error");
  edit.addEventListener("toggle", () => {
    if (!edit.open) return;
    input.value = $("run-instructions").dataset.text ?? "";
    input.dataset.base = $("run-instructions").dataset.version;
    error.textContent = "";
  });
  $("instructions-form").addEventListener("submit", async (event) => {
    event.preventDefault();
    error.textContent = "";
    try {
      const saved = await api("PUT", `/api/v1/runs/${runId}/instructions`,
        { instructions: input.value, version: Number(input.dataset.base) });
      showRunInstructions({ id: runId, instructions: saved.instructions, instructions_version: saved.version });
      edit.open = false;
    } catch (e) {
      error.textContent = `Not saved: ${e.status === 422 ? validationMessage(e.message) : e.message}`;
    }
  });
}

// a 422's detail is pydantic's list of issues: their messages, without the echo of the input
function validationMessage(detail) {
  try {
    const issues = JSON.parse(detail);
    if (Array.isArray(issues)) return issues.map((i) => String(i.msg ?? "").replace(/^Value error, /, "")).join("; ");
  } catch { /* a plain message */ }
  return detail;
}

function showPolicyVideos(evaluations, first) {
  if (first) Object.assign(policyView, { left: null, right: null, steps: "" });
  const steps = evaluations.map((e) => `${e.step}:${e.video.split("?")[0]}`).join(",");
  if (steps === policyView.steps) return;  // nothing new: leave the players alone
  const followLatest = policyView.left === null || policyView.left === policyView.latest;
  policyView.steps = steps;
  policyView.latest = evaluations.length ? evaluations[0].step : null;
  const list = $("policy-timeline");
  if (!evaluations.length) {
    list.innerHTML = `<li class="muted">No evaluation videos yet: the trainer uploads one at each evaluation.</li>`;
    return;
  }
  list.innerHTML = evaluations.map((e) => `<li data-step="${e.step}"><button type="button" class="play-left">step ${e.step.toLocaleString()}</button>
      <span class="muted">${e.queries} queries, ${e.labels} labels</span>
      <button type="button" class="play-right" aria-label="compare step ${e.step}">compare</button></li>`).join("");
  const byStep = new Map(evaluations.map((e) => [e.step, e]));
  const play = (side, e) => {
    policyView[side] = e.step;
    const video = $(`policy-${side}`);
    video.src = e.video;
    video.dataset.step = e.step;
    video.play().catch(() => {});  // a browser that blocks autoplay leaves the controls to the person
    $(`policy-${side}-caption`).textContent = `step ${e.step.toLocaleString()} · ${e.queries} queries asked`;
    for (const item of list.children) item.classList.toggle(`on-${side}`, Number(item.dataset.step) === e.step);
  };
  for (const item of list.children) {
    const e = byStep.get(Number(item.dataset.step));
    item.querySelector(".play-left").onclick = () => play("left", e);
    item.querySelector(".play-right").onclick = () => play("right", e);
  }
  if (followLatest) play("left", evaluations[0]);
  else if (byStep.has(policyView.left)) list.querySelector(`li[data-step="${policyView.left}"]`).classList.add("on-left");
  if (policyView.right !== null && byStep.has(policyView.right)) {
    list.querySelector(`li[data-step="${policyView.right}"]`).classList.add("on-right");
  }
}

// How fast the run asks and is answered, and the age of the answers (GET /runs/{id}/pace).
function showPace(run, pace) {
  const rate = (v) => v === null ? "–" : `${v.toFixed(1)} / min`;
  $("pace-rates").innerHTML = `<tr><th scope="row">queries asked</th><td>${rate(pace.recent_ask_per_min)}</td><td>${rate(pace.ask_per_min)}</td></tr>
    <tr><th scope="row">answers</th><td>${rate(pace.recent_answer_per_min)}</td><td>${rate(pace.answer_per_min)}</td></tr>`;
  const row = (name, summary, unit, digits) => `<tr><th scope="row">${name}</th>${["median", "mean", "p90"].map((k) =>
    `<td>${summary[k] === null || summary[k] === undefined ? "–" : summary[k].toFixed(digits) + unit}</td>`).join("")}</tr>`;
  $("pace-ages").innerHTML = pace.age_s.labels
    ? row("environment steps", pace.age_steps, "", 0) + row("policy updates", pace.age_updates, "", 0) + row("seconds", pace.age_s, " s", 1)
    : `<tr><td colspan="4" class="muted">No answers yet.</td></tr>`;
  // the trainer's pacing settings are in its configuration (rlhf train --wait, --max-unanswered)
  const cap = run.config?.max_unanswered;
  const pacing = run.config?.wait === true ? "the trainer waits for each batch"
    : Number.isFinite(cap) ? `at most ${cap} unanswered at once` : run.config?.wait === false ? "no cap on unanswered queries" : "";
  $("pace-summary").textContent = `${pace.asked} asked, ${pace.answered} answered, ${pace.unanswered} unanswered now` +
    (pacing ? ` (${pacing})` : "") + (pace.withdrawn ? `; ${pace.withdrawn} withdrawn unseen (budget given back)` : "");
}

// --- one batch -----------------------------------------------------------------------------

const RECORD_FIELDS = [
  ["scheme", "scheme"], ["onpolicy_first", "on-policiness O′ (left)"], ["onpolicy_second", "on-policiness O′ (right)"],
  ["interval_length", "interval length"], ["score", "score"], ["cluster", "cluster"], ["cluster_size", "cluster size"],
  ["k", "K chosen"], ["inertia_ratio", "inertia at K / at 1"], ["kept_by_uncertainty", "kept by ξ_U"], ["pool_size", "pool"], ["session", "session"],
];

async function batchView(batchId, first, live = () => true) {
  const batch = await api("GET", `/api/v1/batches/${batchId}`);
  if (!live()) return;
  const cards = batch.queries.map((q) => {
    const record = RECORD_FIELDS.filter(([key]) => q.selection?.[key] !== undefined && q.selection[key] !== null)
      .map(([key, name]) => `<dt>${name}</dt><dd>${esc(fmt(q.selection[key], 3))}</dd>`).join("");
    const probabilities = q.selection?.member_probabilities;
    const members = Array.isArray(probabilities) ? `<dt>members' P[right]</dt><dd>${probabilities.map((p) => esc(fmt(p, 2))).join(", ")}</dd>` : "";
    const labels = q.labels.map((l) => `${esc(l.annotator)}: ${esc(l.outcome)}`).join("; ") || "none yet";
    const player = (src, side) => src
      ? `<video src="${esc(src)}" muted loop autoplay playsinline aria-label="query ${q.id}, ${side} segment"></video>`
      : `<span class="muted no-video" role="note" aria-label="query ${q.id}, ${side} segment">no video yet</span>`;
    return `<article class="card query" aria-label="query ${q.id}" data-query="${q.id}">
      <strong>Query ${q.id}</strong> <span class="muted query-status">${esc(q.status)}</span>
      <div class="videos">${player(q.videos.left, "first")}${player(q.videos.right, "second")}</div>
      <dl>${record}${members}<dt>steps</dt><dd>${q.segments.map((s) => s.start_step).join(" vs ")}</dd><dt>labels</dt><dd>${labels}</dd></dl>
    </article>`;
  }).join("");
  if (first || view.querySelectorAll(".query").length !== batch.queries.length) {
    view.innerHTML = `<p><a href="#run/${batch.run_id}">← Run ${batch.run_id}</a></p>
      <div class="card"><h2>Batch ${batch.index} of run ${batch.run_id}</h2>
      <p id="batch-summary"></p>
      <button type="button" id="close-batch" hidden>Close batch</button></div><div class="queries">${cards}</div>`;
    // a batch that waits on pairs nobody will answer (say, ones skipped by the only annotator):
    // its unfinished queries expire, and a trainer waiting on it trains on with what it got
    $("close-batch").onclick = async () => {
      if (!confirm(`Close batch ${batch.index}? Its unfinished queries expire: nobody is offered them again, and a waiting trainer trains on without them.`)) return;
      try { await api("POST", `/api/v1/batches/${batchId}/close`); } catch (e) { banner(`Not closed: ${e.message}`); }
      batchView(batchId, false, live);
    };
  } else {  // keep the playing videos; refresh the text, the status and videos uploaded since
    const fresh = new DOMParser().parseFromString(cards, "text/html");
    for (const card of view.querySelectorAll(".query")) {
      const update = fresh.querySelector(`.query[data-query="${card.dataset.query}"]`);
      if (!update) continue;
      card.querySelector("dl").replaceWith(update.querySelector("dl"));
      card.querySelector(".query-status").textContent = update.querySelector(".query-status").textContent;
      const players = update.querySelectorAll(".videos > *");
      card.querySelectorAll(".videos > *").forEach((old, i) => {  // a placeholder gives way to its video
        if (old.classList.contains("no-video") && players[i]?.tagName === "VIDEO") old.replaceWith(players[i]);
      });
    }
  }
  for (const video of view.querySelectorAll(".query video:not([data-watched])")) {
    video.dataset.watched = "1";
    video.addEventListener("error", () => explainBrokenVideo(video), { once: true });
  }
  $("close-batch").hidden = batch.status !== "open";
  $("batch-summary").innerHTML = `${esc(batch.status)} · <progress max="${batch.n_queries}" value="${batch.n_labeled}"></progress> ${batch.n_labeled} / ${batch.n_queries} labelled${skippedOut(batch.n_skipped_out)}${withdrawnNote(batch.n_withdrawn)}`;
}

// A video that does not load (pruned by `rlhf media prune`: 410; an expired link: 403) is
// replaced by the service's own reason instead of a broken player.
async function explainBrokenVideo(video) {
  let reason = "the video could not be loaded";
  try {
    const response = await fetch(video.currentSrc || video.src, { headers: { Range: "bytes=0-0" } });
    if (!response.ok) {
      const body = await response.json().catch(() => null);
      reason = body?.detail ? `${response.status}: ${body.detail}` : `the service answered ${response.status}`;
    }
  } catch (_) { reason = "the service could not be reached for the video"; }
  const note = document.createElement("span");
  note.className = "muted video-unavailable";
  note.setAttribute("role", "note");
  note.setAttribute("aria-label", video.getAttribute("aria-label") || "video");
  note.textContent = reason;
  video.replaceWith(note);
}

// --- tokens --------------------------------------------------------------------------------

async function tokensView(_id, first, live = () => true) {
  const annotators = await api("GET", "/api/v1/annotators");
  if (!live()) return;
  if (first) {
    view.innerHTML = `<div class="card"><h2>Tokens</h2>
      <form id="new-token"><label for="new-name">Make a token for</label>
        <input id="new-name" required placeholder="name" autocomplete="off">
        <label for="new-role" class="visually-hidden">role</label>
        <select id="new-role"><option>labeler</option><option>teacher</option><option>trainer</option><option>admin</option></select>
        <button class="primary" type="submit">Make token</button></form>
      <p id="new-token-out" role="status"></p>
      <table aria-label="Annotators"><thead><tr><th>id</th><th>name</th><th>role</th><th>made</th><th>state</th><th></th></tr></thead>
      <tbody id="annotator-rows"></tbody></table></div>`;
    $("new-token").onsubmit = async (event) => {
      event.preventDefault();
      try {
        const made = await api("POST", "/api/v1/annotators", { name: $("new-name").value.trim(), role: $("new-role").value });
        $("new-token-out").innerHTML = `Token for ${esc(made.name)} (${made.role}), shown once: <span class="token" id="made-token">${esc(made.token)}</span>`;
        $("new-name").value = "";
        tokensView(null, false, live);
      } catch (e) {
        $("new-token-out").textContent = `Not made: ${e.message}`;
      }
    };
  }
  $("annotator-rows").innerHTML = annotators.map((a) => `<tr><td>${a.id}</td><td>${esc(a.name)}</td><td>${a.role}</td>
      <td>${when(a.created_at).toLocaleDateString()}</td><td>${a.revoked_at ? "revoked" : "active"}</td>
      <td>${a.revoked_at ? "" : `<button type="button" data-revoke="${a.id}" aria-label="revoke ${esc(a.name)}">Revoke</button>`}</td></tr>`).join("");
  for (const button of view.querySelectorAll("[data-revoke]")) {
    button.onclick = async () => {
      if (!confirm(`${button.getAttribute("aria-label")}? Their token and sessions stop working; this cannot be undone.`)) return;
      try { await api("POST", `/api/v1/annotators/${button.dataset.revoke}/revoke`); } catch (e) { banner(`Not revoked: ${e.message}`); }
      tokensView(null, false, live);
    };
  }
}

// --- routing -------------------------------------------------------------------------------

const ROUTES = { runs: runsView, run: runView, batch: batchView, tokens: tokensView };

let routeGeneration = 0;  // a draw that finishes after the view changed is dropped

async function route() {
  const generation = ++routeGeneration;
  const live = () => generation === routeGeneration;
  clearInterval(refreshTimer);
  const [name, id] = (location.hash.slice(1) || "runs").split("/");
  const render = ROUTES[name] ?? runsView;
  let built = false;  // the view's frame is built by its first draw that succeeds
  const draw = async () => {
    if (!live()) return;
    try {
      await render(id, !built, live);
      if (!live()) return;
      built = true;
      banner(null);
    } catch (e) {
      if (!live()) return;
      if (e.status === 401) { clearInterval(refreshTimer); location.reload(); return; }  // the session ended: log in again
      banner(e.status === 0 ? "The service cannot be reached; retrying." : `Could not load this view: ${e.message}`);
    }
    document.body.dataset.ready = "true";
  };
  clearCharts();
  refreshTimer = setInterval(draw, 5000);
  await draw();
}

async function main() {
  await session({ roles: ["admin"] });
  addEventListener("hashchange", route);
  route();
}

main();
