// The review page. Everything user-supplied (clip ids, subjects, notes) reaches the page through
// textContent or attributes set from code, never innerHTML, so a note cannot inject markup.
"use strict";

const state = { clips: [], flags: [], subjects: [], progress: { reviewed: 0, total: 0 }, current: null, pendingNote: null };
const $ = (id) => document.getElementById(id);

function el(tag, props = {}, children = []) {
  const node = document.createElement(tag);
  for (const [k, v] of Object.entries(props)) {
    if (k === "class") node.className = v; else if (k === "text") node.textContent = v; else node.setAttribute(k, v);
  }
  for (const c of children) node.append(c);
  return node;
}

function fileUrl(relative) {
  return "/files/" + relative.split("/").map(encodeURIComponent).join("/");
}

// The crop video and the separate sound track move together: the video's controls drive both.
function keepSoundInStep() {
  const player = $("player"), sound = $("sound");
  const follow = () => { if (sound.src && Math.abs(sound.currentTime - player.currentTime) > 0.05) sound.currentTime = player.currentTime; };
  player.addEventListener("play", () => { if (sound.src) { follow(); sound.play().catch(() => {}); } });
  player.addEventListener("pause", () => sound.pause());
  player.addEventListener("seeked", follow);
  player.addEventListener("ratechange", () => { sound.playbackRate = player.playbackRate; });
  player.addEventListener("volumechange", () => { sound.volume = player.volume; sound.muted = player.muted; });
}

async function load() {
  const response = await fetch("/api/clips", { cache: "no-store" });
  const data = await response.json();
  Object.assign(state, { clips: data.clips, flags: data.flags, subjects: data.subjects, progress: data.progress });
  $("reviewer").textContent = "reviewer: " + data.reviewer;
  fillSelect($("filter-flag"), data.flags);
  fillSelect($("filter-subject"), data.subjects);
  const wanted = decodeURIComponent(location.hash.replace(/^#clip=/, ""));
  const start = state.clips.find((c) => c.clip === wanted) || visible()[0] || null;
  select(start ? start.clip : null);
}

function fillSelect(select, values) {
  for (const v of values) select.append(el("option", { value: v, text: v }));
}

function visible() {
  const flag = $("filter-flag").value, subject = $("filter-subject").value, status = $("filter-status").value;
  return state.clips.filter((c) => {
    if (flag === "*" && c.flags.length === 0) return false;
    if (flag && flag !== "*" && !c.flags.includes(flag)) return false;
    if (subject && c.subject !== subject) return false;
    const verdict = c.decision ? c.decision.verdict : "unreviewed";
    return !status || status === verdict;
  });
}

function renderList() {
  const list = $("clip-list");
  list.replaceChildren();
  for (const c of visible()) {
    const badges = c.flags.map((f) => el("span", { class: "badge flag", text: f }));
    if (c.decision) badges.unshift(el("span", { class: "badge " + c.decision.verdict, text: c.decision.verdict }));
    const item = el("li", { "data-clip": c.clip }, [
      el("div", { class: "id", text: c.clip }),
      el("div", { class: "meta", text: `suspicion ${c.suspicion.toFixed(2)}` + (c.subject ? ` · ${c.subject}` : "") }),
      el("div", {}, badges),
    ]);
    if (state.current && c.clip === state.current.clip) item.classList.add("current");
    item.addEventListener("click", () => select(c.clip));
    list.append(item);
  }
  const p = state.progress;
  $("progress-text").textContent = `${p.reviewed} / ${p.total} reviewed`;
  $("progress-bar").style.width = p.total ? `${(100 * p.reviewed) / p.total}%` : "0";
}

function select(clipId) {
  state.current = state.clips.find((c) => c.clip === clipId) || null;
  state.pendingNote = null;
  if (state.current) history.replaceState(null, "", "#clip=" + encodeURIComponent(clipId));
  renderCurrent();
  renderList();
  const item = document.querySelector(`#clip-list li.current`);
  if (item) item.scrollIntoView({ block: "nearest" });
}

function renderCurrent() {
  const c = state.current;
  $("clip-title").textContent = c ? c.clip : "no clip";
  $("clip-facts").textContent = c
    ? `subject ${c.subject || "?"} · suspicion ${c.suspicion.toFixed(2)} · flags: ${c.flags.join(", ") || "none"}` : "";
  const verdict = c && c.decision ? c.decision.verdict : "";
  $("verdict").dataset.verdict = verdict;
  $("verdict").textContent = c ? (verdict ? `${verdict}ed by ${c.decision.reviewer}` : "unreviewed") : "";
  $("note").value = c && c.decision ? c.decision.note : "";
  $("saved-note").textContent = c && c.decision ? c.decision.note : "";
  $("saved-note-box").hidden = !(c && c.decision && c.decision.note);
  const grid = $("metrics");
  grid.replaceChildren();
  if (c) {
    for (const [name, value] of Object.entries(c.metrics)) {
      if (value === null || typeof value === "object") continue;
      const shown = typeof value === "number" ? Number(value.toPrecision(4)).toString() : String(value);
      const cell = el("div", { class: c.flags.includes(name) ? "metric flagged" : "metric" },
        [el("span", { class: "name", text: name }), el("span", { class: "value", text: shown })]);
      grid.append(cell);
    }
  }
  for (const key of ["sheet", "plot"]) {
    const img = $(key);
    if (c && c[key]) img.src = fileUrl(c[key]); else img.removeAttribute("src");
  }
  const player = $("player"), sound = $("sound");
  player.pause();
  sound.pause();
  const video = c && (c.video || c.crop_video);
  $("player-box").hidden = !video;
  if (video) player.src = fileUrl(video); else player.removeAttribute("src");
  // Without an overlay video the crop plays with the clip's sound beside it, kept in step.
  if (video && !c.video && c.audio) sound.src = fileUrl(c.audio); else sound.removeAttribute("src");
  $("player-caption").textContent = c && c.video
    ? "overlay video, with the clip's sound: check the lips against the speech"
    : (c && c.audio ? "the crop, with the clip's sound (no overlay video: render.full_video = false): check the lips against the speech"
                    : "the crop (no sound, no overlay video)");
  const frames = (c && c.frames) || [];
  $("frames").replaceChildren(...frames.map((f, i) => el("a", { href: fileUrl(f), target: "_blank", rel: "noopener", text: `${i + 1}` })));
  $("frames-box").hidden = frames.length === 0;
  $("status").textContent = "";
}

async function decide(verdict, note) {
  const c = state.current;
  if (!c) return;
  const text = note !== undefined ? note : (state.pendingNote !== null ? state.pendingNote : (c.decision ? c.decision.note : ""));
  const response = await fetch("/api/decisions", {
    method: "POST", headers: { "Content-Type": "application/json" },
    body: JSON.stringify({ clip: c.clip, verdict, note: text }),
  });
  const data = await response.json();
  if (!response.ok) { $("status").textContent = "not saved: " + data.error; return; }
  c.decision = data.decision;
  state.progress = data.progress;
  state.pendingNote = null;
  renderCurrent();
  renderList();
  $("status").textContent = "saved";
}

function saveNote() {
  const c = state.current;
  if (!c) return;
  const text = $("note").value;
  if (c.decision) { decide(c.decision.verdict, text); return; }
  state.pendingNote = text;
  $("status").textContent = "note kept: choose accept or reject to save it";
}

function move(step, onlyUnreviewed = false) {
  const clips = visible();
  if (!clips.length) return;
  let i = clips.findIndex((c) => state.current && c.clip === state.current.clip);
  for (let n = 0; n < clips.length; n++) {
    i = (i + step + clips.length) % clips.length;
    if (!onlyUnreviewed || !clips[i].decision) { select(clips[i].clip); return; }
  }
}

function onKey(event) {
  if (event.target === $("note")) {
    if (event.key === "Enter") { event.preventDefault(); saveNote(); $("note").blur(); }
    else if (event.key === "Escape") { $("note").blur(); }
    return;
  }
  if (event.ctrlKey || event.metaKey || event.altKey || event.target.tagName === "SELECT") return;
  const actions = {
    a: () => decide("accept"), r: () => decide("reject"), n: () => $("note").focus(),
    j: () => move(1), ArrowDown: () => move(1), k: () => move(-1), ArrowUp: () => move(-1), u: () => move(1, true),
  };
  if (actions[event.key]) { event.preventDefault(); actions[event.key](); }
}

document.addEventListener("DOMContentLoaded", () => {
  $("accept").addEventListener("click", () => decide("accept"));
  $("reject").addEventListener("click", () => decide("reject"));
  $("save-note").addEventListener("click", saveNote);
  for (const id of ["filter-flag", "filter-subject", "filter-status"]) $(id).addEventListener("change", renderList);
  document.addEventListener("keydown", onKey);
  keepSoundInStep();
  load();
});
