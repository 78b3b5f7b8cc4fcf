// torchrl-annopref labelling page: plain JS, no build step.
"use strict";
(function () {
  const params = new URLSearchParams(location.search);
  const token = params.get("token");
  let labeller = sessionStorage.getItem("annopref-labeller");  // one per tab: undo is per tab
  if (!labeller) {
    const a = new Uint8Array(8); crypto.getRandomValues(a);
    labeller = "tab-" + Array.from(a, (b) => b.toString(16).padStart(2, "0")).join("");
    sessionStorage.setItem("annopref-labeller", labeller);
  }
  const $ = (id) => document.getElementById(id);
  const state = { q: null, t: 0, playing: false, marks: [[], []], proposals: null, toggles: 0, frames: [[], []],
                  busy: false, timer: null, poll: null, lastTick: 0 };
  window.annopref = state;  // for debugging and tests

  function withToken(url) {
    return token ? url + (url.includes("?") ? "&" : "?") + "token=" + encodeURIComponent(token) : url;
  }
  // A state-changing request must be JSON (the app answers 415 otherwise): a form on another
  // site cannot send that, and a script there cannot without a CORS preflight the app never grants.
  async function api(method, url, body) {
    const headers = { "X-Labeller": labeller };
    if (token) headers["Authorization"] = "Bearer " + token;
    if (method !== "GET" && body === undefined) body = {};
    if (body !== undefined) headers["Content-Type"] = "application/json";
    const r = await fetch(url, { method, headers, body: body === undefined ? undefined : JSON.stringify(body) });
    let data = null;
    try { data = await r.json(); } catch (e) { data = null; }
    return { status: r.status, ok: r.ok, data };
  }
  function say(text, kind) { const m = $("message"); m.textContent = text; m.className = kind || ""; }
  function showStatus(s, index) {
    if (!s) return;
    const answered = s.labelled + s.skipped;
    const head = state.q ? `Query ${index || answered + 1} of ${s.total}` : `${answered} of ${s.total} answered`;
    $("progress").textContent = `${head} · ${s.labelled} labelled · ${s.skipped} skipped · ${s.pending} pending`;
  }

  // ---- a query on screen --------------------------------------------------------------
  function show(q, restore) {
    stop();
    state.q = q; state.t = 0;
    const T = q.length;
    // The model's proposed marks start as marks; the person keeps, removes or adds (each flip is counted).
    state.proposals = q.proposals || null; state.toggles = 0;
    state.marks = state.proposals ? [state.proposals[0].slice(), state.proposals[1].slice()]
                                  : [new Array(T).fill(false), new Array(T).fill(false)];
    if (restore) { state.marks = [restore.explanation_0.slice(), restore.explanation_1.slice()]; }
    $("checked-none").checked = !!(restore && restore.annotated && !restore.explanation_0.some(Boolean)
                                   && !restore.explanation_1.some(Boolean));
    state.frames = [new Array(T).fill(null), new Array(T).fill(null)];
    for (const seg of [0, 1]) {
      const tl = $("timeline-" + seg);
      tl.innerHTML = "";
      for (let t = 0; t < T; t++) {
        const c = document.createElement("div");
        c.className = "cell missing"; c.dataset.t = t; c.title = "step " + t;
        tl.appendChild(c);
      }
      $("img-" + seg).removeAttribute("src");
    }
    $("scrub").max = T - 1; $("scrub").value = 0;
    $("pair").hidden = false; $("empty").hidden = true;
    loadFrames(q.frames_ready);
    render();
  }
  function frameUrl(seg, t) { return withToken(`api/queries/${state.q.id}/frames/${seg}/${t}.jpg`); }
  function loadFrames(ready) {
    const q = state.q;
    for (let t = 0; t < ready; t++) {
      for (const seg of [0, 1]) {
        if (state.frames[seg][t]) continue;
        const img = new Image();
        img.onload = () => { if (state.q === q) { $("timeline-" + seg).children[t].classList.remove("missing"); render(); } };
        img.src = frameUrl(seg, t);
        state.frames[seg][t] = img;
      }
    }
    const T = q.length;
    for (const seg of [0, 1]) $("loading-" + seg).textContent = ready < T ? `rendering ${ready}/${T}…` : "";
    clearTimeout(state.poll);
    if (ready < T && !q.render_error) {
      state.poll = setTimeout(async () => {
        if (state.q !== q) return;
        const r = await api("GET", `api/queries/${q.id}`);
        if (r.ok && state.q === q) { q.render_error = r.data.render_error; loadFrames(r.data.frames_ready); }
      }, 250);
    }
    if (q.render_error) say(q.render_error, "error");
  }
  function render() {
    if (!state.q) return;
    const T = state.q.length, t = state.t;
    for (const seg of [0, 1]) {
      const f = state.frames[seg][t];
      const img = $("img-" + seg);
      if (f && f.complete && f.naturalWidth && img.getAttribute("src") !== f.src) img.src = f.src;
      const cells = $("timeline-" + seg).children;
      for (let i = 0; i < cells.length; i++) {
        cells[i].classList.toggle("marked", state.marks[seg][i]);
        cells[i].classList.toggle("proposed", !!(state.proposals && state.proposals[seg][i]));
        cells[i].classList.toggle("now", i === t);
      }
      const marked = state.marks[seg].map((m, i) => (m ? i : -1)).filter((i) => i >= 0);
      const proposed = state.proposals ? state.proposals[seg].filter(Boolean).length : 0;
      $("marks-" + seg).textContent = (marked.length ? `marked: ${spans(marked)}` : "no step marked")
        + (proposed ? ` · ${proposed} proposed by the model (dashed)` : "");
    }
    $("scrub").value = t;
    $("step").textContent = `step ${t + 1} / ${T}`;
    $("play").textContent = state.playing ? "❚❚ Pause" : "▶ Play";
  }
  function spans(idx) {
    const out = []; let a = idx[0], b = idx[0];
    for (const i of idx.slice(1)) { if (i === b + 1) { b = i; } else { out.push(a === b ? `${a}` : `${a}–${b}`); a = b = i; } }
    out.push(a === b ? `${a}` : `${a}–${b}`);
    return out.join(", ");
  }

  // ---- playback -----------------------------------------------------------------------
  function play() {
    if (!state.q) return;
    if (state.t >= state.q.length - 1) state.t = 0;
    state.playing = true; state.lastTick = performance.now();
    const period = 1000 / (state.q.fps || 20);
    const tick = (now) => {
      if (!state.playing) return;
      if (now - state.lastTick >= period) {
        state.lastTick = now;
        if (state.t < state.q.length - 1) state.t++;
        else if ($("loop").checked) state.t = 0;
        else { state.playing = false; }
        render();
      }
      state.timer = requestAnimationFrame(tick);
    };
    state.timer = requestAnimationFrame(tick);
    render();
  }
  function stop() { state.playing = false; if (state.timer) cancelAnimationFrame(state.timer); state.timer = null; render(); }
  function seek(t) { if (!state.q) return; state.t = Math.max(0, Math.min(state.q.length - 1, t)); render(); }

  // ---- marking: click toggles, drag paints ----------------------------------------------
  let paint = null;  // {seg, value}
  function setMark(seg, t, value) {  // every flip of a step is a toggle: the label's cost in clicks
    if (state.marks[seg][t] !== value) { state.marks[seg][t] = value; state.toggles++; }
  }
  function cellAt(seg, x, y) {
    const el = document.elementFromPoint(x, y);
    if (el && el.classList.contains("cell") && el.parentElement.dataset.seg === String(seg)) return +el.dataset.t;
    const tl = $("timeline-" + seg).getBoundingClientRect();  // dragging past the ends: clamp
    if (!state.q) return null;
    const f = (x - tl.left) / tl.width;
    return Math.max(0, Math.min(state.q.length - 1, Math.floor(f * state.q.length)));
  }
  for (const seg of [0, 1]) {
    const tl = $("timeline-" + seg);
    tl.addEventListener("pointerdown", (ev) => {
      if (!state.q || ev.button !== 0) return;
      const t = cellAt(seg, ev.clientX, ev.clientY);
      if (t === null) return;
      ev.preventDefault();
      tl.setPointerCapture(ev.pointerId);
      stop();
      paint = { seg, value: !state.marks[seg][t], from: t };
      setMark(seg, t, paint.value); seek(t);
    });
    tl.addEventListener("pointermove", (ev) => {
      if (!paint || paint.seg !== seg) return;
      const t = cellAt(seg, ev.clientX, ev.clientY);
      if (t === null) return;
      const [a, b] = t < paint.from ? [t, paint.from] : [paint.from, t];
      for (let i = a; i <= b; i++) setMark(seg, i, paint.value);
      seek(t);
    });
    const end = () => { paint = null; };
    tl.addEventListener("pointerup", end);
    tl.addEventListener("pointercancel", end);
  }

  // ---- answering ----------------------------------------------------------------------
  async function answer(choice) {
    if (!state.q || state.busy) return;
    state.busy = true; setButtons(false);
    const q = state.q;
    const body = { preference: choice, toggles: state.toggles, proposals_shown: !!state.proposals };
    if (choice !== "skip") {
      body.explanation_0 = state.marks[0]; body.explanation_1 = state.marks[1];
      if ($("checked-none").checked) body.annotated = true;
    }
    say("saving…");
    const r = await api("POST", `api/queries/${q.id}/label`, body);
    state.busy = false; setButtons(true);
    if (r.status === 201 || r.status === 200) {  // 200: this very answer was already stored (a retry)
      const n = r.data.label.explanation_0.filter(Boolean).length + r.data.label.explanation_1.filter(Boolean).length;
      say(`saved: ${choice}${choice === "skip" ? "" : `, ${n} step${n === 1 ? "" : "s"} marked`}`, "ok");
      await next(q.id);
    } else if (r.status === 409) {
      say("this query was already answered (another tab?); showing the next one", "error");
      await next(q.id);
    } else if (r.status === 410) {  // the run wants no more answers to it: nothing was stored
      say(`not saved: ${r.data && r.data.error ? r.data.error.message : "the run needs no more labels"}`, "error");
      await next(q.id);
    } else {
      say(`not saved (${r.status}): ${r.data && r.data.error ? r.data.error.message : "error"}`, "error");
    }
  }
  async function undo() {
    if (state.busy) return;
    state.busy = true;
    const r = await api("POST", "api/undo");
    state.busy = false;
    if (!r.ok) { say(`nothing undone: ${r.data && r.data.error ? r.data.error.message : r.status}`, "error"); return; }
    const u = r.data.undone;
    const q = await api("GET", `api/queries/${u.query_id}`);
    if (q.ok) { show(q.data, u); showStatus(r.data.status, q.data.index); }
    say(`undone: ${u.choice}; answer again`, "ok");
  }
  function setButtons(on) { for (const b of document.querySelectorAll("button.choice")) b.disabled = !on; }
  async function next(after) {
    const r = await api("GET", "api/next" + (after ? "?after=" + after : ""));
    if (!r.ok) { say(`could not load queries (${r.status}): ${r.data && r.data.error ? r.data.error.message : ""}`, "error"); return; }
    if (!r.data.query) {
      stop(); state.q = null; clearTimeout(state.poll);
      $("pair").hidden = true; $("empty").hidden = false;
      const finished = !!(r.data.status && r.data.status.finished);
      $("empty-waiting").hidden = finished; $("empty-finished").hidden = !finished;
      showStatus(r.data.status);
      state.poll = setTimeout(() => { if (!state.q) next(); }, 3000);
      return;
    }
    show(r.data.query);
    showStatus(r.data.status, r.data.query.index);
  }

  // ---- wiring ---------------------------------------------------------------------------
  for (const b of document.querySelectorAll("button.choice")) b.addEventListener("click", () => answer(b.dataset.choice));
  $("play").addEventListener("click", () => (state.playing ? stop() : play()));
  $("scrub").addEventListener("input", (ev) => { stop(); seek(+ev.target.value); });
  $("clear").addEventListener("click", () => {
    state.marks.forEach((m, seg) => m.forEach((_, t) => setMark(seg, t, false))); render();
  });
  $("undo").addEventListener("click", undo);
  $("undo-empty").addEventListener("click", undo);
  document.addEventListener("keydown", (ev) => {
    if (ev.target instanceof HTMLInputElement && ev.target.type !== "checkbox" && ev.target.type !== "range") return;
    if (ev.altKey || ev.metaKey) return;
    const k = ev.key;
    if (ev.ctrlKey) { if (k === "z") { ev.preventDefault(); undo(); } return; }
    const act = {
      ArrowLeft: () => answer("left"), a: () => answer("left"),
      ArrowRight: () => answer("right"), d: () => answer("right"),
      ArrowDown: () => answer("equal"), e: () => answer("equal"), "=": () => answer("equal"),
      s: () => answer("skip"), u: () => undo(),
      " ": () => (state.playing ? stop() : play()),
      ",": () => { stop(); seek(state.t - 1); }, ".": () => { stop(); seek(state.t + 1); },
      "1": () => { if (state.q) { setMark(0, state.t, !state.marks[0][state.t]); render(); } },
      "2": () => { if (state.q) { setMark(1, state.t, !state.marks[1][state.t]); render(); } },
      c: () => $("clear").click(),
    }[k.length === 1 ? k.toLowerCase() : k];
    if (act) { ev.preventDefault(); act(); }
  });
  next();
})();
