// The experiment dashboard: the experiments, and live charts over outer iterations of the
// selected one (metrics posted by its trainer), refreshed every few seconds.
"use strict";

const $ = (id) => document.getElementById(id);
const CHARTS = [
  ["eval/return", "cumulative return"],
  ["eval/violation_rate", "violation rate"],
  ["eval/reward_return", "true reward return"],
  ["eval/cost_return", "true cost return"],
  ["lagrange/lambda", "lambda"],
  ["diag/train_j_c_hat", "J_c of the dual step (learned cost; > 0: violating)"],
  ["diag/cost_sign_agreement", "learned cost agrees with the true violations"],
  ["diag/acc_y_r", "reward model: accuracy on fresh labels, before fitting"],
  ["diag/acc_z", "cost model: z accuracy on fresh labels, before fitting"],
  ["upper/L_r", "reward loss L_r"],
  ["upper/L_c", "cost loss L_c"],
  ["upper/norm_grad_F_phi", "hypergradient: |grad F| (phi)"],
  ["upper/norm_grad_F_psi", "hypergradient: |grad F| (psi)"],
  ["upper/subdifferential_phi", "Prop. 1 branch: share subdifferential (phi)"],
  ["labels/staleness_mean", "age of the labels that arrived (policy versions)"],
  ["time/feedback_wait_s", "seconds waiting for labels"],
];
// Charts of several metrics, one line each (those the run reports: async adds pending and
// withdrawn).
const MULTI = [
  ["labels", "labels per iteration", [["labels/asked", "asked"], ["labels/received", "received"],
    ["labels/pending", "pending"], ["labels/withdrawn", "withdrawn"]]],
];
const state = { selected: null, timer: null, plots: {} };

async function signIn(token) {
  Api.setToken(token);
  try {
    const me = await Api.call("GET", "/me");
    if (me.role !== "admin" && me.role !== "trainer") throw Object.assign(
      new Error(`The dashboard needs a trainer or admin token; this one is ${me.role} ${me.name}.`), { status: 403 });
    $("who").textContent = `${me.name} (${me.role})`;
    $("sign-in").hidden = true; $("board").hidden = false; $("sign-out").hidden = false;
    const wanted = new URLSearchParams(location.search).get("experiment");
    if (wanted) state.selected = Number(wanted);
    refresh();
  } catch (err) {
    Api.setToken(null);
    $("sign-in").hidden = false; $("board").hidden = true;
    $("sign-in-error").textContent = err.status === 401
      ? "That token is not valid: it is unknown, mistyped or revoked." : err.message;
  }
}

async function refresh() {
  clearTimeout(state.timer);
  try {
    const experiments = await Api.call("GET", "/experiments");
    drawTable(experiments);
    if (state.selected !== null) await drawDetail(experiments.find((e) => e.id === state.selected));
    $("error").textContent = "";
  } catch (err) {
    $("error").textContent = err.network ? "The service cannot be reached; retrying…" : err.message;
  }
  state.timer = setTimeout(refresh, 5000);
}

function drawTable(experiments) {
  const body = $("experiments").querySelector("tbody");
  body.replaceChildren(...experiments.map((e) => {
    const tr = document.createElement("tr");
    tr.className = "experiment" + (e.id === state.selected ? " selected" : "");
    tr.dataset.id = e.id;
    for (const v of [e.id, e.name, e.status, e.algorithm, e.env, e.iteration ?? "–", e.labels_received]) {
      const td = document.createElement("td");
      td.textContent = v;
      tr.appendChild(td);
    }
    tr.addEventListener("click", () => { state.selected = e.id; state.plots = {}; $("charts").replaceChildren(); refresh(); });
    return tr;
  }));
}

async function drawDetail(exp) {
  if (!exp) { $("detail").hidden = true; return; }
  $("detail").hidden = false;
  $("detail-title").textContent = `${exp.name}: ${exp.algorithm} on ${exp.env}`;
  $("detail-status").textContent = `status ${exp.status}` + (exp.error ? ` — ${exp.error}` : "") +
    ` · ${exp.labels_received} labels · ${exp.queries_pending} queries pending`;
  const [metrics, agreement] = await Promise.all([
    Api.call("GET", `/experiments/${exp.id}/metrics`),
    Api.call("GET", `/experiments/${exp.id}/agreement`)]);
  const pct = (q) => q.agreement === null ? "–" : `${Math.round(100 * q.agreement)} %`;
  $("agreement").textContent = agreement.queries_with_several_labels
    ? `agreement between annotators over ${agreement.queries_with_several_labels} queries: ` +
      `task ${pct(agreement.y_r)}, constraint ${pct(agreement.y_c)}, violation ${pct(agreement.z)}`
    : "agreement between annotators: no query has several labels yet";
  const series = {};
  for (const m of metrics) (series[m.name] ||= []).push([m.iteration, m.value]);
  for (const [name, title] of CHARTS) {
    const points = series[name];
    if (!points) continue;
    points.sort((a, b) => a[0] - b[0]);
    chart(name, title, [points.map((p) => p[0]), points.map((p) => p[1])], [{ label: title }]);
  }
  for (const [key, title, parts] of MULTI) {
    const present = parts.filter(([name]) => series[name]);
    if (!present.length) continue;
    const xs = [...new Set(present.flatMap(([name]) => series[name].map((p) => p[0])))]
      .sort((a, b) => a - b);
    const ys = present.map(([name]) => {
      const at = new Map(series[name]);
      return xs.map((x) => (at.has(x) ? at.get(x) : null));
    });
    chart(key, title, [xs, ...ys], present.map(([, label]) => ({ label })));
  }
  const rows = agreement.by_iteration;
  if (rows.length) {
    chart("agreement", "agreement between annotators (share of answer pairs alike)",
      [rows.map((r) => r.iteration), ...AGREEMENT.map(([key]) => rows.map((r) => r[key]))],
      AGREEMENT.map(([, label]) => ({ label })), { min: 0, max: 1 });
  }
  $("dl-csv").onclick = () => Api.download(`/experiments/${exp.id}/labels/export?format=csv`, `${exp.name}-labels.csv`);
  $("dl-jsonl").onclick = () => Api.download(`/experiments/${exp.id}/labels/export?format=jsonl`, `${exp.name}-labels.jsonl`);
  $("dl-metrics").onclick = () => Api.download(`/experiments/${exp.id}/metrics`, `${exp.name}-metrics.json`);
}

const COLOURS = ["#3366cc", "#dc3912", "#109618", "#ff9900"];
const AGREEMENT = [["y_r", "task"], ["y_c", "constraint"], ["z", "violation"]];

// The y range of a chart: a little around the values; around a single value (the first
// iteration, a constant) +-1 or +-10 %, rather than uPlot's 0 to 100.
function padded(u, min, max) {
  if (min === null || max === null) return [0, 1];
  if (min === max) { const d = Math.abs(min) * 0.1 || 1; return [min - d, max + d]; }
  return uPlot.rangeNum(min, max, 0.1, true);
}

// The x range: the iterations shown, and one either side of a single one (uPlot widens a
// single x to 0..6 before it asks, so the data says which case this is).
function around(u, min, max) {
  const xs = u.data && u.data[0];
  return xs && xs.length === 1 ? [xs[0] - 1, xs[0] + 1] : [min, max];
}

// One chart per key, drawn once and then given new data; several lines get a legend.
function chart(key, title, data, lines, range) {
  if (state.plots[key]) { state.plots[key].setData(data); return; }
  const box = document.createElement("div");
  box.className = "chart";
  box.dataset.metric = key;
  box.innerHTML = `<h3></h3>`;
  box.querySelector("h3").textContent = title;
  $("charts").appendChild(box);
  state.plots[key] = new uPlot({
    width: 320, height: 180, legend: { show: lines.length > 1 },
    scales: { x: { time: false, range: around }, y: { range: range ? [range.min, range.max] : padded } },
    axes: [{ label: "outer iteration", incrs: [1, 2, 5, 10, 20, 50, 100, 200, 500, 1000] }, {}],
    series: [{ label: "iteration" }, ...lines.map((line, i) => ({
      label: line.label, stroke: COLOURS[i % COLOURS.length], width: 2,
      points: { show: true, size: 5 }, spanGaps: true }))],
  }, data, box);
}

async function create(event) {
  event.preventDefault();
  const f = new FormData(event.target);
  const body = { name: f.get("name"), env: f.get("env"), algorithm: f.get("algorithm") };
  if (f.get("launch")) {
    body.launch = { preset: f.get("preset") };
    for (const k of ["steps", "pairs_per_iter"]) if (f.get(k)) body.launch[k] = Number(f.get(k));
  }
  try {
    const exp = await Api.call("POST", "/experiments", body);
    $("new-result").textContent = `created experiment ${exp.id} (${exp.status})`;
    state.selected = exp.id;
    refresh();
  } catch (err) {
    $("new-result").textContent = "not created: " + err.message;
  }
}

document.addEventListener("DOMContentLoaded", () => {
  $("new-form").addEventListener("submit", create);
  $("sign-in-form").addEventListener("submit", (e) => { e.preventDefault(); signIn($("token").value.trim()); });
  $("sign-out").addEventListener("click", () => { Api.setToken(null); location.reload(); });
  if (Api.token()) signIn(Api.token()); else $("sign-in").hidden = false;
});
