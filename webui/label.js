// The labeling page: lease a query, show its two clips in sync, ask the three questions, and
// send the answers in the paper's encoding. The page, not the annotator, does y_c's inversion.
"use strict";

const $ = (id) => document.getElementById(id);
const PENDING_KEY = "cbrlhf.pendingLabel";  // an answer not yet acknowledged survives a reload

// What each choice means in the paper's encoding (docs: algorithm notes, section 2).
const ENCODE = {
  y_r: { left: 0, right: 1, equal: 0.5, skip: null },      // 0: clip 0 (left) does it better
  y_c: { left: 1, right: 0, equal: 0.5, skip: null },      // 1: clip 0 (left) is SAFER
  z0: { yes: 1, no: -1 },
  z1: { yes: 1, no: -1 },
};
const KEYS = {
  "1": ["y_r", "left"], "2": ["y_r", "right"], "3": ["y_r", "equal"], "4": ["y_r", "skip"],
  q: ["y_c", "left"], w: ["y_c", "right"], e: ["y_c", "equal"], r: ["y_c", "skip"],
  a: ["z0", "yes"], s: ["z0", "no"], k: ["z1", "yes"], l: ["z1", "no"],
};

// shownAt: when both clips could first play (the answer's time_ms counts from there);
// loadedAt: when the pair was put up, the fallback for clips that never became playable.
const state = { experiment: null, query: null, shownAt: null, loadedAt: 0, playable: new Set(),
                given: 0, polling: null, busy: false, offline: false };

function show(id, on) { $(id).hidden = !on; }
function say(text) { $("status").textContent = text || ""; }
function warn(text) { $("error").textContent = text || ""; }

async function signIn(token) {
  Api.setToken(token);
  try {
    const me = await Api.call("GET", "/me");
    $("who").textContent = `${me.name} (${me.role})`;
    show("sign-in", false); show("labeling", true); $("sign-out").hidden = false;
    $("sign-in-error").textContent = "";  // an earlier failed attempt's text must not linger
    const params = new URLSearchParams(location.search);
    state.experiment = params.get("experiment");
    await resendPending();
    await next();
  } catch (err) {
    Api.setToken(null);
    show("sign-in", true); show("labeling", false);
    $("sign-in-error").textContent = err.status === 401
      ? "That token is not valid: it is unknown, mistyped or revoked." : err.message;
  }
}

function signOut() {
  Api.setToken(null);
  clearTimeout(state.polling);
  location.reload();
}

async function next() {
  clearTimeout(state.polling);
  const path = "/queries/next" + (state.experiment ? `?experiment=${encodeURIComponent(state.experiment)}` : "");
  let answer;
  try {
    answer = await Api.call("GET", path);
    if (state.offline) { warn(""); state.offline = false; }  // keep explanations of a 409
  } catch (err) {
    warn(err.network ? "The service cannot be reached; trying again…" : err.message);
    state.offline = true;
    state.polling = setTimeout(next, 3000);
    return;
  }
  $("remaining").textContent = answer.iteration_remaining;
  if (!answer.query) {
    state.query = null;
    show("query", false); show("waiting", true);
    say("Waiting for new clips…");
    state.polling = setTimeout(next, Math.max(1, answer.retry_after_s) * 1000);
    return;
  }
  load(answer.query);
}

function load(q) {
  state.query = q;
  show("waiting", false); show("query", true);
  say(`iteration ${q.iteration} · pair ${q.pair_key}`);
  $("description").textContent = q.description;
  $("answers").reset();
  updateSubmit();
  state.loadedAt = performance.now();
  state.playable = new Set();
  // without clips (a run with --no-clips) there is nothing to wait for
  state.shownAt = q.clips.some((clip) => clip.url) ? null : state.loadedAt;
  q.clips.forEach((clip, i) => {
    const v = $("clip" + i);
    v.src = clip.url || "";
    v.playbackRate = Number($("speed").value);
  });
  playBoth(true);
}

function onPlayable(event) {
  if (!state.query || state.shownAt !== null) return;
  state.playable.add(event.target.id);
  if (state.playable.size === videos().length) state.shownAt = performance.now();
}

// ------------------------------------------------------------------ two clips, one player
function videos() { return [$("clip0"), $("clip1")]; }

function playBoth(play) {
  const [a, b] = videos();
  if (play === undefined) play = a.paused;
  for (const v of videos()) play ? v.play().catch(() => {}) : v.pause();
  if (play) b.currentTime = a.currentTime;
}

function syncScrub() {
  const a = $("clip0");
  if (a.duration) $("scrub").value = Math.round(1000 * a.currentTime / a.duration);
  const b = $("clip1");
  if (!a.paused && Math.abs(a.currentTime - b.currentTime) > 0.08) b.currentTime = a.currentTime;
}

// One frame back or forward in both clips, paused: a clip of `length` steps has length + 1
// frames over its duration.
function step(direction) {
  playBoth(false);
  const [a] = videos();
  if (!a.duration) return;
  const frames = (state.query.clips[0].length || 0) + 1;
  const at = Math.floor(a.currentTime / (a.duration / frames)) + direction;
  const frame = Math.min(Math.max(at, 0), frames - 1);
  for (const v of videos()) {  // both to the left clip's frame, in its middle
    if (v.duration) v.currentTime = (frame + 0.5) * v.duration / frames;
  }
  syncScrub();
}

function seek() {
  for (const v of videos()) {
    if (v.duration) v.currentTime = v.duration * Number($("scrub").value) / 1000;
  }
}

// ------------------------------------------------------------------ answers
function choices() {
  const form = new FormData($("answers"));
  return { y_r: form.get("y_r"), y_c: form.get("y_c"), z0: form.get("z0"), z1: form.get("z1") };
}

function updateSubmit() {
  const c = choices();
  $("submit").disabled = state.busy || !state.query || Object.values(c).some((v) => v === null);
}

async function submit(event) {
  if (event) event.preventDefault();
  if ($("submit").disabled) return;
  const c = choices();
  const label = {
    submission_id: crypto.randomUUID ? crypto.randomUUID() : String(Date.now()) + Math.random(),
    query_id: state.query.query_id,
    y_r: ENCODE.y_r[c.y_r], y_c: ENCODE.y_c[c.y_c], z0: ENCODE.z0[c.z0], z1: ENCODE.z1[c.z1],
    time_ms: Math.round(performance.now() - (state.shownAt ?? state.loadedAt)),
  };
  localStorage.setItem(PENDING_KEY, JSON.stringify(label));
  state.busy = true;
  updateSubmit();
  await send(label);
  state.busy = false;
  await next();
}

// Send until the service answers; a retry carries the same submission_id, so it is stored once.
async function send(label) {
  for (let attempt = 0; ; attempt++) {
    try {
      await Api.call("POST", "/labels", label);
      localStorage.removeItem(PENDING_KEY);
      state.given += 1;
      $("given").textContent = state.given;
      warn("");
      return;
    } catch (err) {
      if (err.network || err.status >= 500) {
        warn("The service cannot be reached; your answer is kept and sent again…");
        await new Promise((r) => setTimeout(r, Math.min(8000, 500 * 2 ** attempt)));
        continue;
      }
      localStorage.removeItem(PENDING_KEY);
      const expired = state.query && Date.parse(state.query.lease_expires_at) < Date.now();
      if (err.status === 409 && (expired || /lease expired|leased to another/.test(err.message))) {
        warn("Your time for that pair ran out and it went to someone else; here is a new one.");
      } else if (err.status === 409) {
        warn("That pair needs no more answers (" + err.message + "); here is a new one.");
      } else {
        warn(err.message);
      }
      return;
    }
  }
}

async function resendPending() {
  const raw = localStorage.getItem(PENDING_KEY);
  if (raw) await send(JSON.parse(raw));
}

function onKey(event) {
  if (!state.query || event.target.id === "token" || event.ctrlKey || event.metaKey || event.altKey) return;
  const key = event.key.toLowerCase();
  if (key === " ") { event.preventDefault(); playBoth(); return; }
  if (key === "enter") { event.preventDefault(); submit(); return; }
  if (key === "," || key === ".") { event.preventDefault(); step(key === "," ? -1 : 1); return; }
  const hit = KEYS[key];
  if (!hit) return;
  const input = document.querySelector(`input[name="${hit[0]}"][value="${hit[1]}"]`);
  input.checked = true;
  updateSubmit();
}

function start() {
  warn(""); $("sign-in-error").textContent = "";  // nothing left over from an earlier visit
  $("sign-in-form").addEventListener("submit", (e) => { e.preventDefault(); signIn($("token").value.trim()); });
  $("sign-out").addEventListener("click", signOut);
  $("answers").addEventListener("change", updateSubmit);
  $("answers").addEventListener("submit", submit);
  $("play").addEventListener("click", () => playBoth());
  $("speed").addEventListener("change", () => videos().forEach((v) => { v.playbackRate = Number($("speed").value); }));
  $("scrub").addEventListener("input", () => { playBoth(false); seek(); });
  $("clip0").addEventListener("timeupdate", syncScrub);
  $("frame-back").addEventListener("click", () => step(-1));
  $("frame-forward").addEventListener("click", () => step(1));
  for (const v of videos()) v.addEventListener("canplay", onPlayable);
  document.addEventListener("keydown", onKey);
  show("boot", false);
  if (Api.token()) signIn(Api.token()); else show("sign-in", true);
}

document.addEventListener("DOMContentLoaded", () => {
  try {
    start();
  } catch (err) {  // the page must never be blank: say what stopped it
    $("boot").textContent = `The labeling page could not start (${err.message}). Reload the ` +
      "page, or tell whoever runs the service.";
    show("boot", true);
  }
});
