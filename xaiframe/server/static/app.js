// xaiframe live page: draws the run folder's stream (Server-Sent Events of JSON items) in SVG and canvas.
// Every text taken from the data is set with textContent / setAttribute: names are never parsed as HTML.
// What it holds is bounded (store.js): a short run whole; of a long one the last steps from the stream,
// blocks of steps asked for where the page is (/api/window) and the run downsampled for the timeline.
"use strict";
(function () {
  const { ROLE, svg, drawShape, pxScale } = XaiScene;
  const BLOCK = XaiStore.BLOCK;
  const SMALL_RUN = (XaiStore.BLOCK * XaiStore.MAX_BLOCKS) / 2; // steps: a run this short is streamed whole
  const HISTORY_BUCKETS = 1000; // the timeline's spans of steps

  const $ = (id) => document.getElementById(id);
  const params = new URLSearchParams(location.search);
  const token = params.get("token");
  const withToken = (u) => (token ? u + (u.includes("?") ? "&" : "?") + "token=" + encodeURIComponent(token) : u);

  const dbg = (window.__xai = {
    items: 0, batches: 0, updates: 0, renders: 0, shown: [], errors: [], firstItemAt: null, lastBatchAt: 0,
    renderMs: [], receivedAt: {}, renderedAt: {}, windows: 0, histories: 0,
  });
  window.addEventListener("error", (e) => dbg.errors.push(String(e.message)));

  const S = {
    meta: null, store: new XaiStore(), fetching: new Set(), carryTo: null, histAt: -Infinity, histBusy: false,
    cur: -1, playing: false, follow: false,
    followSet: false, acc: 0, lastT: 0, finished: false, dirtyTimeline: true, status: null, lastDataAt: 0,
    allFeatures: false, showCf: true, ui: {}, lastRendered: -2,
  };
  const timeline = new XaiTimeline($("timeline"));

  // ------------------------------------------------------------------ helpers
  function el(tag, cls, text) {
    const e = document.createElement(tag);
    if (cls) e.className = cls;
    if (text !== undefined && text !== null) e.textContent = String(text);
    return e;
  }
  function fmt(v) {
    if (v === null || v === undefined || !isFinite(v)) return "–";
    return String(Number(Number(v).toPrecision(4)));
  }
  function fmtDur(s) {
    if (s === null || s === undefined || !isFinite(s)) return "–";
    if (s < 1e-3) return (s * 1e6).toFixed(0) + " µs";
    if (s < 1) return (s * 1e3).toPrecision(3) + " ms";
    return s.toPrecision(3) + " s";
  }
  const pct = (v) => (v === null || v === undefined || !isFinite(v) ? "–" : (100 * v).toFixed(1) + " %");
  const unitOf = (units, k) => (units && units[k] && units[k] !== "-" ? units[k] : "");

  // ------------------------------------------------------------------ the stream
  // a short run (or one not started) streams whole, as written; a long one from its last block on (a finished
  // one from its end: the page starts at step 0 and asks for the blocks it shows)
  async function start() {
    let st = null;
    try { st = await (await fetch(withToken("/api/status"))).json(); } catch (e) { dbg.errors.push("status: " + e); }
    const whole = !st || st.steps <= SMALL_RUN;
    S.store.fromStart = whole;
    connect(whole ? "/api/stream" : "/api/stream?tail=" + (st.finished ? 0 : BLOCK) + "&block=" + BLOCK);
  }

  function connect(url) {
    const es = new EventSource(withToken(url));
    es.addEventListener("open", () => setConn("connected"));
    es.addEventListener("error", () => setConn(es.readyState === 2 ? "disconnected" : "reconnecting…"));
    es.addEventListener("items", (ev) => {
      let arr;
      try { arr = JSON.parse(ev.data); } catch (e) { dbg.errors.push("bad stream data"); return; }
      const now = performance.now();
      if (dbg.firstItemAt === null) dbg.firstItemAt = now;
      dbg.batches += 1; dbg.lastBatchAt = now;
      for (const it of arr) { dbg.items += 1; handle(it, now); }
      S.carryTo = null; // a tail's records come in its own message
      S.lastDataAt = Date.now();
    });
  }
  function setConn(text) { $("conn").textContent = text; }

  function handle(it, now) {
    switch (it.type) {
      case "meta": onMeta(it); break;
      case "reset": onReset(); break;
      case "tail": S.carryTo = it.from; break;
      case "step": onStep(it, now); break;
      case "rec": onRec(it); break;
      case "fallback": S.store.addFallback(it); break;
      case "status": onStatus(it); break;
    }
  }

  function onReset() {
    S.store.reset(); S.store.fromStart = true; // what follows a reset is the new run from its first step
    S.cur = -1; S.lastRendered = -2;
    S.dirtyTimeline = true; S.finished = false;
    if (S.meta) onMeta(S.meta);
  }

  function onStep(it, now) {
    S.store.addStep(it, true);
    dbg.receivedAt[it.i] = Date.now();
    if (it.i % 1000 === 0) prune(it.i);
    setSteps();
    S.dirtyTimeline = true;
  }
  function setSteps() { $("slider").max = String(Math.max(0, S.store.n - 1)); }
  // the page's own measurements stay bounded too
  function prune(i) {
    for (const o of [dbg.receivedAt, dbg.renderedAt]) for (const k in o) if (k < i - 20000) delete o[k];
  }

  function onRec(it) {
    if (S.carryTo !== null && it.i < S.carryTo) S.store.addCarry(S.carryTo, it);
    else if (!S.store.addRec(it)) return; // a step the page does not hold: it comes with its block when needed
    S.dirtyTimeline = true;
    if (it.i === S.cur || it.ready <= S.cur) S.lastRendered = -2; // the shown step may change
  }

  function onStatus(it) {
    S.status = it;
    S.finished = !!it.finished;
    if (it.steps > S.store.n) { S.store.n = it.steps; setSteps(); S.dirtyTimeline = true; }
    const p = $("problems");
    if (it.problems && it.problems.length) { p.hidden = false; p.textContent = "⚠ " + it.problems.join(" · "); }
    else p.hidden = true;
    if (!S.followSet && it.has_meta) { // the first status after the backlog: a run still going is followed
      S.followSet = true;
      setFollow(!S.finished);
      if (S.finished && S.cur > 0) S.cur = 0;
    }
    updateMode();
  }

  function updateMode() {
    const m = $("mode");
    const live = S.meta && S.meta.live;
    m.className = "badge";
    if (S.finished) { m.textContent = (live ? "live run · " : "") + "finished · replay"; m.classList.add("finished"); }
    else if (S.meta) { m.textContent = live ? "live" : "being written"; m.classList.add("live"); }
    const st = S.status;
    if (st && st.indexed !== undefined && st.indexed < 1) m.textContent += " · reading " + Math.floor(100 * st.indexed) + " %";
  }

  // ------------------------------------------------------------------ meta: build the page
  function onMeta(meta) {
    S.meta = meta;
    $("env").textContent = meta.env + " · " + meta.agent;
    document.title = "xaiframe · " + meta.env;
    buildTables(meta);
    buildScene(meta);
    buildMethods(meta);
    updateMode();
    S.lastRendered = -2; S.dirtyTimeline = true;
  }

  function buildTables(meta) {
    const mk = (boxId, caption, names, units) => {
      const box = $(boxId);
      box.replaceChildren();
      box.appendChild(el("div", "caption", caption));
      const grid = el("div", "grid");
      box.appendChild(grid);
      return names.map((n, k) => {
        const cell = el("div", "cell");
        cell.appendChild(el("span", "name", unitOf(units, k) ? n + " [" + units[k] + "]" : n));
        const v = el("span", "val", "–");
        v.dataset.index = String(k);
        cell.appendChild(v);
        grid.appendChild(cell);
        return v;
      });
    };
    S.ui.actionCells = mk("actions", "agent's action", meta.action_names, meta.action_units);
    S.ui.stateCells = mk("state", "state", meta.feature_names, meta.feature_units);
  }

  function buildScene(meta) {
    const sc = $("scene");
    sc.replaceChildren();
    const scene = meta.scene;
    const cu = $("closeup");
    cu.replaceChildren();
    const legend = $("legend");
    legend.replaceChildren();
    if (scene) {
      const [x, y, w, h] = scene.viewBox;
      // world y is up: the view box is flipped by drawing in (x, -y)
      sc.setAttribute("viewBox", [x, -(y + h), w, h].join(" "));
      sc.setAttribute("preserveAspectRatio", "xMidYMid meet");
      if (scene.background) {
        const bg = ROLE[scene.background] ? ROLE[scene.background].fill : scene.background;
        sc.appendChild(svg("rect", { x: x, y: -(y + h), width: w, height: h, fill: bg }));
      }
      const gs = svg("g", {}); sc.appendChild(gs);
      const k0 = pxScale(sc, scene.viewBox);
      for (const sh of scene.shapes) drawShape(gs, sh, false, k0);
      S.ui.dyn = svg("g", {}); sc.appendChild(S.ui.dyn);
      S.ui.ovl = svg("g", {}); sc.appendChild(S.ui.ovl);
      if (scene.closeup) {
        cu.classList.remove("hidden");
        cu.setAttribute("preserveAspectRatio", "xMidYMid meet");
        const gs2 = svg("g", {}); cu.appendChild(gs2);
        for (const sh of scene.shapes) if (sh.type !== "text") drawShape(gs2, sh, false, scene.closeup.size / 200);
        S.ui.cuDyn = svg("g", {}); cu.appendChild(S.ui.cuDyn);
        S.ui.cuOvl = svg("g", {}); cu.appendChild(S.ui.cuOvl);
      } else cu.classList.add("hidden");
      for (const [role, text] of scene.legend || []) {
        const item = el("span");
        const sw = el("span", "sw");
        sw.style.background = (ROLE[role] || ROLE.label).stroke;
        item.appendChild(sw); item.appendChild(document.createTextNode(text));
        legend.appendChild(item);
      }
    } else {
      // generic fallback: each state feature as a marker within its valid range
      cu.classList.add("hidden");
      const n = meta.feature_names.length;
      sc.setAttribute("viewBox", "0 0 100 " + (n * 10 + 6));
      sc.setAttribute("preserveAspectRatio", "xMidYMid meet");
      S.ui.bars = [];
      meta.feature_names.forEach((f, k) => {
        const y = 8 + k * 10;
        sc.appendChild(svg("line", { x1: 20, y1: y, x2: 95, y2: y, stroke: "#dddddd", "stroke-width": 3,
                                      "stroke-linecap": "round" }));
        const t = svg("text", { x: 1, y: y + 1.2, "font-size": 3.4, fill: "#333" });
        t.textContent = f;
        sc.appendChild(t);
        const m = svg("circle", { cx: 20, cy: y, r: 2.2, fill: ROLE.agent.fill });
        const o = svg("rect", { x: 18, y: y - 1.8, width: 3.6, height: 3.6, fill: "none", stroke: ROLE.overlay.stroke,
                                "stroke-width": 0.8, transform: "", visibility: "hidden" });
        const v = svg("text", { x: 20, y: y - 3, "font-size": 2.8, fill: "#333", "text-anchor": "middle" });
        sc.appendChild(m); sc.appendChild(o); sc.appendChild(v);
        S.ui.bars.push({ m, o, v });
      });
      const lo = svg("text", { x: 20, y: n * 10 + 5, "font-size": 2.8, fill: "#777", "text-anchor": "middle" });
      lo.textContent = "low";
      const hi = svg("text", { x: 95, y: n * 10 + 5, "font-size": 2.8, fill: "#777", "text-anchor": "middle" });
      hi.textContent = "high";
      sc.appendChild(lo); sc.appendChild(hi);
      const item = el("span", null, "state within its valid range (this environment has no scene)");
      legend.appendChild(item);
    }
  }

  function drawTraces(g, j) {
    const cur = S.store.step(j);
    if (!cur) return;
    for (const id in cur.traces) {
      const t = cur.traces[id];
      const lo = S.store.episodeStart(j, t.max_points ? t.max_points - 1 : BLOCK * XaiStore.MAX_BLOCKS);
      const pts = [];
      for (let k = lo; k <= j; k++) {
        const s = S.store.step(k), p = s && s.traces[id];
        if (p) pts.push(p.x + "," + -p.y);
      }
      if (pts.length > 1) {
        const role = ROLE[t.role] || ROLE.path;
        g.appendChild(svg("polyline", { points: pts.join(" "), fill: "none", stroke: t.stroke || role.stroke,
                                        "stroke-width": t.width || 2, opacity: t.opacity,
                                        "vector-effect": "non-scaling-stroke", "stroke-linejoin": "round" }));
      }
    }
  }

  function buildMethods(meta) {
    const box = $("methods");
    box.replaceChildren();
    S.ui.cards = {};
    const groups = meta.groups.map((g) => g[0]);
    for (const m of meta.methods) {
      const card = el("article", "card");
      card.dataset.method = m.name;
      const head = el("div", "card-head");
      head.appendChild(el("span", "mname", m.name));
      head.appendChild(el("span", "kind", m.kind + (m.surrogate ? " · surrogate" : "")));
      card.appendChild(head);
      const age = el("div", "age", "no explanation yet");
      const trust = el("div", "trust none", "");
      card.appendChild(age); card.appendChild(trust);
      const ui = { card, age, trust, kind: m.kind, name: m.name, surrogate: m.surrogate, last: null };
      if (m.fit_error) card.appendChild(el("div", "error", "not fitted: " + m.fit_error));
      if (m.kind === "attribution") {
        ui.groupBars = makeBars(card, groups);
        ui.featBars = makeBars(card, meta.feature_names);
        ui.featBars.box.classList.add("hidden");
        ui.note = el("div", "note", "");
        card.appendChild(ui.note);
        ui.rules = el("ol", "rules hidden");
        ui.fns = el("div", "fns hidden");
        card.appendChild(ui.rules); card.appendChild(ui.fns);
      } else {
        ui.sentence = el("p", "sentence", "");
        ui.engineered = el("p", "engineered", "");
        ui.cfTable = el("table", "cf");
        card.appendChild(ui.sentence); card.appendChild(ui.engineered); card.appendChild(ui.cfTable);
      }
      ui.error = el("div", "error hidden", "");
      card.appendChild(ui.error);
      box.appendChild(card);
      S.ui.cards[m.name] = ui;
    }
    const tl = $("timeline-legend");
    tl.replaceChildren();
    const live = !!meta.live;
    const parts = [(live ? "staleness" : "latency") + " per method (log scale, dotted line: one control period)",
                   "▮ untrusted step (the label text is in the method's card)", "| the shown step"];
    for (const p of parts) tl.appendChild(el("span", null, p));
  }

  function makeBars(card, names) {
    const box = el("div", "bars");
    const rows = names.map((n) => {
      const label = el("span", "bar-label", n);
      label.title = n;
      const track = el("span", "bar-track");
      const fill = el("span", "bar-fill");
      track.appendChild(fill);
      const value = el("span", "bar-value", "–");
      box.appendChild(label); box.appendChild(track); box.appendChild(value);
      return { fill, value };
    });
    card.appendChild(box);
    return { box, rows };
  }

  // ------------------------------------------------------------------ the blocks the page asks for
  // step j's block (and the neighbour it is near) held, else asked for; false while j's block is missing
  function ensure(j) {
    const b = Math.floor(j / BLOCK), store = S.store;
    const want = [b];
    if (b > 0 && j - b * BLOCK < 64) want.push(b - 1); // the explanation shown may be from the block before
    if ((b + 1) * BLOCK < store.n && (b + 1) * BLOCK - j < 100) want.push(b + 1); // playing on
    let ready = true;
    for (const k of want) if (!store.has(k)) { fetchBlock(k); if (k === b) ready = false; }
    store.pinned = [b - 1, b, b + 1, Math.floor((store.n - 1) / BLOCK)]; // and the live edge
    store.evict();
    return ready;
  }

  async function fetchBlock(b) {
    if (S.fetching.has(b)) return;
    S.fetching.add(b);
    try {
      const r = await fetch(withToken("/api/window?from=" + b * BLOCK + "&to=" + (b + 1) * BLOCK));
      const items = await r.json();
      dbg.items += items.length; dbg.windows += 1;
      S.store.addWindow(b, items);
      S.lastRendered = -2; S.dirtyTimeline = true;
    } catch (e) { dbg.errors.push("window " + b + ": " + e); }
    finally { S.fetching.delete(b); }
  }

  // the run downsampled, asked for again when it grew by 1 % (at most every 2 s) or finished
  async function refreshHistory() {
    const store = S.store, h = store.history, now = performance.now();
    if (S.histBusy || (store.fromStart && !store.dropped) || now - S.histAt < 2000) return;
    if (h && h.n === store.n && (!S.finished || h.finished)) return;
    if (h && store.n - h.n < Math.max(20, 0.01 * store.n) && !S.finished) return;
    S.histBusy = true; S.histAt = now;
    try {
      const got = await (await fetch(withToken("/api/history?buckets=" + HISTORY_BUCKETS))).json();
      got.finished = S.finished;
      store.history = got; dbg.histories += 1; S.dirtyTimeline = true;
    } catch (e) { dbg.errors.push("history: " + e); }
    finally { S.histBusy = false; }
  }

  // ------------------------------------------------------------------ render one step
  function render(j) {
    const t0 = performance.now();
    if (!ensure(j)) return; // asked for: rendered when it is here
    const st = S.store.step(j);
    if (!st || !S.meta) return;
    const meta = S.meta;
    $("episode").textContent = String(st.e);
    $("step").textContent = String(st.s);
    $("simtime").textContent = st.t === null ? "–" : st.t.toFixed(2);
    $("position").textContent = (j + 1) + " / " + S.store.n;
    const slider = $("slider");
    if (document.activeElement !== slider || S.playing || S.follow) slider.value = String(j);
    S.ui.actionCells.forEach((td, k) => { td.textContent = fmt(st.a[k]); });
    S.ui.stateCells.forEach((td, k) => { td.textContent = fmt(st.x[k]); });

    let overlay = null, overlayX = null;
    for (const m of meta.methods) {
      const r = S.store.latestRec(m.name, j, S.finished);
      renderCard(S.ui.cards[m.name], r, j, st);
      if (r && r.ok && r.kind === "counterfactual" && r.found && S.showCf && !overlay) {
        overlay = r.overlay || null; overlayX = r.cf_x || null;
      }
    }
    // scene
    if (meta.scene) {
      const vb = meta.scene.viewBox;
      const k = pxScale($("scene"), vb);
      S.ui.dyn.replaceChildren(); S.ui.ovl.replaceChildren();
      drawTraces(S.ui.dyn, j);
      for (const sh of st.shapes || []) drawShape(S.ui.dyn, sh, false, k);
      if (overlay) for (const sh of overlay) drawShape(S.ui.ovl, sh, true, k);
      const cu = meta.scene.closeup;
      if (cu && st.traces[cu.trace]) {
        const c = st.traces[cu.trace], size = cu.size;
        const box = $("closeup");
        box.setAttribute("viewBox", [c.x - size / 2, -c.y - size / 2, size, size].join(" "));
        const k2 = pxScale(box, [0, 0, size, size]);
        S.ui.cuDyn.replaceChildren(); S.ui.cuOvl.replaceChildren();
        drawTraces(S.ui.cuDyn, j);
        for (const sh of st.shapes || []) if (sh.type !== "text") drawShape(S.ui.cuDyn, sh, false, k2);
        if (overlay) for (const sh of overlay) if (sh.type !== "text") drawShape(S.ui.cuOvl, sh, true, k2);
      }
    } else if (S.ui.bars) {
      meta.feature_names.forEach((f, k) => {
        const lo = meta.state_low[k], hi = meta.state_high[k];
        const pos = (v) => 20 + 75 * Math.min(1.05, Math.max(-0.05, hi > lo ? (v - lo) / (hi - lo) : 0.5));
        const b = S.ui.bars[k];
        b.m.setAttribute("cx", String(pos(st.x[k])));
        b.v.setAttribute("x", String(pos(st.x[k])));
        b.v.textContent = fmt(st.x[k]);
        if (overlayX && overlayX[k] !== null) {
          b.o.setAttribute("x", String(pos(overlayX[k]) - 1.8));
          b.o.setAttribute("visibility", "visible");
        } else b.o.setAttribute("visibility", "hidden");
      });
    }
    dbg.renders += 1;
    if (S.lastShown !== j) { // a new step on screen (re-renders of the same step are not updates)
      S.lastShown = j;
      dbg.updates += 1;
      dbg.shown.push(j);
      if (!(j in dbg.renderedAt)) dbg.renderedAt[j] = Date.now();
      if (dbg.shown.length > 20000) dbg.shown.splice(0, 10000);
    }
    S.lastRendered = j;
    const dt = performance.now() - t0;
    dbg.renderMs.push(dt);
    if (dbg.renderMs.length > 2000) dbg.renderMs.splice(0, 1000);
  }

  function renderCard(ui, r, j, st) {
    if (!ui) return;
    const meta = S.meta;
    if (!r) {
      ui.age.textContent = "no explanation yet at this step";
      ui.trust.className = "trust none"; ui.trust.textContent = "";
      ui.card.classList.remove("untrusted");
      ui.last = null;
      setBars(ui, null, false, false);
      return;
    }
    const live = meta.live;
    const behind = j - r.i;
    const period = live ? live.period_s : meta.control_period_s;
    const stale = r.stale !== null && r.stale !== undefined ? r.stale : r.lat;
    const age = live ? Math.max(stale || 0, behind * period) : behind * period + (r.lat || 0);
    const parts = ["explains step " + r.s, behind === 0 ? "this step" : behind + (behind === 1 ? " step" : " steps") + " old",
                   "age " + fmtDur(age), "latency " + fmtDur(r.lat)];
    if (live && r.skip) parts.push(r.skip + " skipped");
    ui.age.textContent = parts.join(" · ");
    ui.age.classList.toggle("old", age > 2 * period);
    ui.age.dataset.step = String(r.s);
    if (r === ui.last && ui.lastAll === S.allFeatures) return; // the same explanation: nothing else changes
    ui.last = r; ui.lastAll = S.allFeatures;
    // trust: the label says it in words, not only in colour
    if (r.trusted === false) {
      ui.trust.className = "trust untrusted";
      ui.trust.textContent = "⚠ " + (r.label || "UNTRUSTED");
      ui.trust.title = r.reason || "";
      ui.card.classList.add("untrusted");
    } else if (r.trusted === true) {
      ui.trust.className = "trust trusted"; ui.trust.textContent = "✓ trusted at this step";
      ui.card.classList.remove("untrusted");
    } else {
      ui.trust.className = "trust none"; ui.trust.textContent = ""; ui.card.classList.remove("untrusted");
    }
    ui.error.classList.toggle("hidden", r.ok);
    ui.error.textContent = r.ok ? "" : "explanation failed: " + r.err;
    if (!r.ok) { setBars(ui, null, false, false); return; }
    if (r.kind === "attribution") {
      const fb = r.trusted === false ? S.store.fallback(r.m, r.i) : null;
      const src = fb || r;
      setBars(ui, src, r.trusted === false && !fb, !!fb);
      ui.note.textContent = fb ? "bars: the fallback " + fb.fb + " (the surrogate is not trusted here)"
        : r.trusted === false ? ui.name + "'s own story, not trusted at this step" : "";
      if (r.rules) {
        ui.rules.classList.remove("hidden"); ui.fns.classList.remove("hidden");
        ui.rules.replaceChildren();
        const lines = [];
        for (const ch of r.rules.chains) {
          if (ch.output) ui.rules.appendChild(el("li", "out", ch.output + "'s tree"));
          for (const p of ch.path) {
            const li = el("li", p.left ? "left" : "right");
            const u = p.unit ? " " + p.unit : "";
            li.appendChild(document.createTextNode(p.f + " ≤ " + fmt(p.thr) + u + "?  " + p.f + " = " + fmt(p.v) + u + " → "));
            li.appendChild(el("span", "side", p.left ? "yes" : "no"));
            ui.rules.appendChild(li);
          }
          lines.push("leaf " + (ch.leaf === null ? "?" : ch.leaf) + (ch.functions.length ? ":" : ""));
          for (const f of ch.functions) lines.push("  " + f);
        }
        ui.fns.textContent = lines.join("\n");
      } else { ui.rules.classList.add("hidden"); ui.fns.classList.add("hidden"); }
    } else {
      ui.sentence.textContent = r.sentence || "";
      ui.engineered.textContent = r.engineered ? "In its search features: " + r.engineered : "";
      ui.cfTable.replaceChildren();
      if (r.found && r.cf_x) {
        const hdr = el("tr");
        for (const h of ["", "actual", "counterfactual", "Δ"]) hdr.appendChild(el("th", null, h));
        ui.cfTable.appendChild(hdr);
        const rows = [];
        meta.feature_names.forEach((f, k) => rows.push([f, unitOf(meta.feature_units, k), r.cf_x[k], st_at(r, "x", k),
          meta.state_high[k] - meta.state_low[k]]));
        meta.action_names.forEach((a, k) => rows.push([a, unitOf(meta.action_units, k), r.cf_a[k], st_at(r, "a", k),
          meta.action_high[k] - meta.action_low[k]]));
        let same = 0;
        for (const [name, unit, cf, actual, span] of rows) {
          const d = cf !== null && actual !== null ? cf - actual : null;
          const changed = d !== null && Math.abs(d) > 1e-6 * (span > 0 ? span : 1);
          if (!changed && rows.length > 6) { same += 1; continue; } // long lists: only what changes
          const tr = el("tr", changed ? "changed" : "");
          tr.appendChild(el("td", null, unit ? name + " [" + unit + "]" : name));
          tr.appendChild(el("td", null, fmt(actual)));
          tr.appendChild(el("td", null, fmt(cf)));
          tr.appendChild(el("td", null, changed ? (d > 0 ? "+" : "") + fmt(d) : "·"));
          ui.cfTable.appendChild(tr);
        }
        if (same) {
          const tr = el("tr", "same");
          const td = el("td", null, same + " other features and actions unchanged");
          td.colSpan = 4;
          tr.appendChild(td);
          ui.cfTable.appendChild(tr);
        }
      }
      const flags = r.found ? [r.valid ? "valid" : "not valid", r.feasible ? "feasible" : "not feasible"] : [];
      if (flags.length) ui.cfTable.appendChild(el("caption", null, flags.join(" · ")));
    }
  }
  // the state/action the record explained (its own step's trajectory row)
  function st_at(r, key, k) { const s = S.store.step(r.i); return s ? s[key][k] : null; }

  function setBars(ui, src, doubtful, fallback) {
    if (!ui.groupBars) return;
    const show = S.allFeatures ? ui.featBars : ui.groupBars;
    const hide = S.allFeatures ? ui.groupBars : ui.featBars;
    hide.box.classList.add("hidden"); show.box.classList.remove("hidden");
    const vals = src ? (S.allFeatures ? src.features : src.groups) : null;
    show.rows.forEach((row, k) => {
      const v = vals ? vals[k] : null;
      row.fill.style.width = v === null || v === undefined ? "0%" : Math.max(0, Math.min(100, 100 * v)).toFixed(1) + "%";
      row.fill.className = "bar-fill" + (doubtful ? " doubtful" : fallback ? " fallback" : "");
      row.value.textContent = pct(v);
    });
  }

  // ------------------------------------------------------------------ playback
  function setPlaying(p) {
    S.playing = p;
    $("play").textContent = p ? "❚❚ pause" : "▶ play";
    S.acc = 0;
  }
  function setFollow(f) {
    S.follow = f;
    $("follow").checked = f;
    if (f) setPlaying(false);
  }
  function seek(j) {
    if (!S.store.n) return;
    S.cur = Math.max(0, Math.min(S.store.n - 1, j));
    ensure(S.cur);
  }

  function frame(now) {
    const dt = S.lastT ? Math.min(0.25, (now - S.lastT) / 1000) : 0;
    S.lastT = now;
    const n = S.store.n;
    const reading = S.status && S.status.indexed < 1; // the server is still reading the run: its end is not known
    if (n && !(S.follow && reading)) {
      if (S.cur < 0) S.cur = S.follow ? n - 1 : 0;
      if (S.follow) {
        const gap = n - 1 - S.cur;
        if (gap > 30) S.cur = n - 1;       // far behind (a page opened late): jump
        else if (gap > 0) S.cur += 1;      // otherwise every step is shown, one per frame
      } else if (S.playing && S.meta) {
        const period = S.meta.control_period_s;
        S.acc += dt * Number($("speed").value) / period;
        const adv = Math.floor(S.acc);
        if (adv > 0) {
          const to = Math.min(S.cur + adv, n - 1);
          if (!ensure(to)) S.acc = Math.min(S.acc, 1); // its block is on its way: wait for it
          else {
            S.acc -= adv;
            S.cur = to;
            if (to === n - 1 && S.finished) setPlaying(false);
          }
        }
      }
      if (S.cur !== S.lastRendered) render(S.cur);
      refreshHistory();
      if (S.dirtyTimeline && (!S.tlAt || now - S.tlAt > 250)) drawTimeline(S.cur);
      else if (S.cur !== S.tlCur) drawTimeline(S.cur);
      S.tlCur = S.cur;
    }
    requestAnimationFrame(frame);
  }

  function togglePlay() {
    if (S.follow) { setFollow(false); setPlaying(false); return; }
    if (!S.playing && S.cur >= S.store.n - 1 && S.finished) S.cur = 0;
    setPlaying(!S.playing);
  }
  function step(d) { setFollow(false); setPlaying(false); seek(S.cur + d); }

  function wire() {
    $("play").addEventListener("click", togglePlay);
    $("back").addEventListener("click", () => step(-1));
    $("fwd").addEventListener("click", () => step(1));
    $("slider").addEventListener("input", (e) => { setFollow(false); seek(Number(e.target.value)); });
    $("follow").addEventListener("change", (e) => setFollow(e.target.checked));
    $("allfeat").addEventListener("change", (e) => { S.allFeatures = e.target.checked; S.lastRendered = -2; });
    $("showcf").addEventListener("change", (e) => { S.showCf = e.target.checked; S.lastRendered = -2; });
    $("timeline").addEventListener("click", (e) => {
      const j = timeline.stepAt(e.clientX - e.target.getBoundingClientRect().left);
      if (j === null) return;
      setFollow(false);
      seek(j);
    });
    document.addEventListener("keydown", (e) => {
      if (e.target && e.target.tagName === "SELECT") return;
      if (e.key === " " || e.code === "Space") { e.preventDefault(); togglePlay(); }
      else if (e.key === "ArrowLeft") { e.preventDefault(); step(-1); }
      else if (e.key === "ArrowRight") { e.preventDefault(); step(1); }
      else if (e.key === "Home") { e.preventDefault(); step(-S.cur); }
      else if (e.key === "End") { e.preventDefault(); setFollow(true); }
    });
    document.addEventListener("keyup", (e) => { if (e.key === " ") e.preventDefault(); });
    window.addEventListener("resize", () => {
      S.dirtyTimeline = true; S.lastRendered = -2;
      if (S.meta) buildScene(S.meta);
    });
  }

  // what the page shows, read back from the DOM (for tests and tools)
  dbg.snapshot = function () {
    const out = { cur: S.cur, episode: $("episode").textContent, step: $("step").textContent,
                  action: (S.ui.actionCells || []).map((c) => c.textContent),
                  state: (S.ui.stateCells || []).map((c) => c.textContent), methods: {} };
    for (const name in S.ui.cards || {}) {
      const ui = S.ui.cards[name];
      const bars = ui.groupBars ? (S.allFeatures ? ui.featBars : ui.groupBars).rows.map((r) => r.value.textContent) : [];
      out.methods[name] = { age: ui.age.textContent, explains: ui.age.dataset.step || null, trust: ui.trust.textContent,
                            bars, sentence: ui.sentence ? ui.sentence.textContent : null,
                            rules: ui.rules ? ui.rules.children.length : 0 };
    }
    return out;
  };
  dbg.seek = (j) => { setFollow(false); setPlaying(false); seek(j); };
  dbg.held = () => S.store.stats(); // what the page holds (bounded: store.js)

  function drawTimeline(j) {
    timeline.draw(S, j, S.dirtyTimeline);
    if (S.dirtyTimeline) { S.dirtyTimeline = false; S.tlAt = performance.now(); }
  }

  wire();
  start();
  requestAnimationFrame(frame);
})();
