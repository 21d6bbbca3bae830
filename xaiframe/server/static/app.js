// xaiframe live page: draws the run folder's stream (Server-Sent Events of JSON items) in SVG and canvas.
// Every text taken from the data is set with textContent / setAttribute: names are never parsed as HTML.
"use strict";
(function () {
  const SVGNS = "http://www.w3.org/2000/svg";
  // Okabe-Ito
  const ROLE = {
    agent: { stroke: "#0072B2", fill: "#0072B2" }, force: { stroke: "#D55E00", fill: "#D55E00" },
    overlay: { stroke: "#CC79A7", fill: "#CC79A7" }, water: { stroke: "none", fill: "#EAF3FA" },
    land: { stroke: "#8C7F66", fill: "#CFC6B4" }, berth: { stroke: "#009E73", fill: "#009E73" },
    path: { stroke: "#56B4E9", fill: "none" }, guide: { stroke: "#999999", fill: "none" },
    pivot: { stroke: "#333333", fill: "#333333" }, label: { stroke: "#222222", fill: "#222222" },
  };
  const LANE_COLOURS = ["#0072B2", "#E69F00", "#009E73", "#CC79A7", "#56B4E9", "#D55E00", "#000000"];

  const $ = (id) => document.getElementById(id);
  const params = new URLSearchParams(location.search);
  const token = params.get("token");
  const withToken = (u) => (token ? u + (u.includes("?") ? "&" : "?") + "token=" + encodeURIComponent(token) : u);

  const dbg = (window.__xai = {
    items: 0, batches: 0, updates: 0, renders: 0, shown: [], errors: [], firstItemAt: null, lastBatchAt: 0,
    renderMs: [], receivedAt: {}, renderedAt: {},
  });
  window.addEventListener("error", (e) => dbg.errors.push(String(e.message)));

  const S = {
    meta: null, steps: [], recs: {}, fb: {}, epFirst: {}, epLast: {}, cur: -1, playing: false, follow: false,
    followSet: false, acc: 0, lastT: 0, finished: false, dirtyTimeline: true, status: null, lastDataAt: 0,
    allFeatures: false, showCf: true, ui: {}, lastRendered: -2,
  };

  // ------------------------------------------------------------------ helpers
  function el(tag, cls, text) {
    const e = document.createElement(tag);
    if (cls) e.className = cls;
    if (text !== undefined && text !== null) e.textContent = String(text);
    return e;
  }
  function svg(tag, attrs) {
    const e = document.createElementNS(SVGNS, tag);
    for (const k in attrs) if (attrs[k] !== undefined && attrs[k] !== null) e.setAttribute(k, String(attrs[k]));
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
  function connect() {
    const es = new EventSource(withToken("/api/stream"));
    es.addEventListener("open", () => setConn("connected"));
    es.addEventListener("error", () => setConn(es.readyState === 2 ? "disconnected" : "reconnecting…"));
    es.addEventListener("items", (ev) => {
      let arr;
      try { arr = JSON.parse(ev.data); } catch (e) { dbg.errors.push("bad stream data"); return; }
      const now = performance.now();
      if (dbg.firstItemAt === null) dbg.firstItemAt = now;
      dbg.batches += 1; dbg.lastBatchAt = now;
      for (const it of arr) { dbg.items += 1; handle(it, now); }
      S.lastDataAt = Date.now();
    });
  }
  function setConn(text) { $("conn").textContent = text; }

  function handle(it, now) {
    switch (it.type) {
      case "meta": onMeta(it); break;
      case "reset": onReset(); break;
      case "step": onStep(it, now); break;
      case "rec": onRec(it); break;
      case "fallback": (S.fb[it.m] = S.fb[it.m] || {})[it.i] = it; break;
      case "status": onStatus(it); break;
    }
  }

  function onReset() {
    S.steps = []; S.recs = {}; S.fb = {}; S.epFirst = {}; S.epLast = {}; S.cur = -1; S.lastRendered = -2;
    S.dirtyTimeline = true; S.finished = false;
    if (S.meta) onMeta(S.meta);
  }

  function onStep(it, now) {
    S.steps[it.i] = it;
    if (!(it.e in S.epFirst)) S.epFirst[it.e] = it.i;
    S.epLast[it.e] = Math.max(S.epLast[it.e] ?? -1, it.i);
    it.traces = {};
    for (const sh of it.shapes || []) if (sh.type === "trace") it.traces[sh.id] = sh;
    dbg.receivedAt[it.i] = Date.now();
    $("slider").max = String(Math.max(0, S.steps.length - 1));
    S.dirtyTimeline = true;
  }

  function onRec(it) {
    const list = (S.recs[it.m] = S.recs[it.m] || []);
    if (!list.length || list[list.length - 1].i <= it.i) list.push(it);
    else { // out of order (rare): keep the list sorted by step index
      let k = list.length;
      while (k > 0 && list[k - 1].i > it.i) k--;
      list.splice(k, 0, it);
    }
    S.dirtyTimeline = true;
    if (it.i === S.cur || it.ready <= S.cur) S.lastRendered = -2; // the shown step may change
  }

  function onStatus(it) {
    S.status = it;
    S.finished = !!it.finished;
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

  // one shape of the documented vocabulary (xaiframe.core.environment.EnvSpec) into group g
  function drawShape(g, sh, overlay, k) {
    const role = ROLE[overlay ? "overlay" : sh.role] || ROLE.label;
    const stroke = overlay ? role.stroke : sh.stroke || role.stroke;
    let fill = overlay ? "none" : sh.fill || role.fill;
    const common = {
      stroke: stroke, "stroke-width": sh.width !== undefined ? sh.width : 2, "vector-effect": "non-scaling-stroke",
      "stroke-dasharray": sh.dash || overlay ? "6 4" : null, opacity: sh.opacity, "stroke-linecap": "round",
      "stroke-linejoin": "round",
    };
    const kk = k || 1;
    let e = null;
    switch (sh.type) {
      case "line":
        e = svg("line", Object.assign({ x1: sh.x1, y1: -sh.y1, x2: sh.x2, y2: -sh.y2 }, common)); break;
      case "polyline":
        e = svg("polyline", Object.assign({ points: sh.points.map((p) => p[0] + "," + -p[1]).join(" "), fill: "none" },
                                          common)); break;
      case "polygon":
        e = svg("polygon", Object.assign({ points: sh.points.map((p) => p[0] + "," + -p[1]).join(" "), fill: fill },
                                         common)); break;
      case "circle":
        if (sh.role === "guide" || sh.role === "path") fill = sh.fill || "none";
        e = svg("circle", Object.assign({ cx: sh.cx, cy: -sh.cy, r: sh.r, fill: fill }, common)); break;
      case "arrow": {
        const dx = sh.x2 - sh.x1, dy = sh.y2 - sh.y1, len = Math.hypot(dx, dy);
        const grp = svg("g", {});
        grp.appendChild(svg("line", Object.assign({ x1: sh.x1, y1: -sh.y1, x2: sh.x2, y2: -sh.y2 }, common)));
        if (len > 0) {
          const hl = Math.min(len * 0.45, (sh.head || 0) || 12 * kk), hw = hl * 0.55;
          const ux = dx / len, uy = dy / len;
          const bx = sh.x2 - ux * hl, by = sh.y2 - uy * hl;
          const pts = [[sh.x2, sh.y2], [bx - uy * hw, by + ux * hw], [bx + uy * hw, by - ux * hw]];
          grp.appendChild(svg("polygon", { points: pts.map((p) => p[0] + "," + -p[1]).join(" "), fill: stroke,
                                           stroke: "none", opacity: sh.opacity }));
        }
        e = grp; break;
      }
      case "text": {
        if (overlay === "closeup") return;
        e = svg("text", { x: sh.x, y: -sh.y, fill: overlay ? role.fill : sh.fill || role.fill,
                          "font-size": (sh.size || 12) * kk, "text-anchor": sh.anchor || "start" });
        e.textContent = sh.text;
        break;
      }
      default: return; // traces are drawn by drawTraces
    }
    g.appendChild(e);
  }

  // world units per CSS pixel of an svg (for text sizes and arrow heads)
  function pxScale(svgEl, vb) {
    const r = svgEl.getBoundingClientRect();
    if (!r.width || !r.height) return vb[2] / 400;
    return Math.max(vb[2] / r.width, vb[3] / r.height);
  }

  function drawTraces(g, j) {
    const cur = S.steps[j];
    if (!cur) return;
    const first = S.epFirst[cur.e];
    for (const id in cur.traces) {
      const t = cur.traces[id];
      const lo = t.max_points ? Math.max(first, j - t.max_points + 1) : first;
      const pts = [];
      for (let k = lo; k <= j; k++) {
        const p = S.steps[k] && S.steps[k].traces[id];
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

  // ------------------------------------------------------------------ which explanation is shown at step j
  function latestRec(m, j) {
    const list = S.recs[m];
    if (!list || !list.length || !S.steps[j]) return null;
    const e = S.steps[j].e;
    let lo = 0, hi = list.length - 1, at = -1;
    while (lo <= hi) { const mid = (lo + hi) >> 1; if (list[mid].i <= j) { at = mid; lo = mid + 1; } else hi = mid - 1; }
    const last = S.epLast[e];
    for (let k = at; k >= 0 && k > at - 64; k--) {
      const r = list[k];
      if (r.e !== e) return null;
      if (r.ready <= j || (j === last && S.finished)) return r;
    }
    return null;
  }

  // ------------------------------------------------------------------ render one step
  function render(j) {
    const t0 = performance.now();
    const st = S.steps[j];
    if (!st || !S.meta) return;
    const meta = S.meta;
    $("episode").textContent = String(st.e);
    $("step").textContent = String(st.s);
    $("simtime").textContent = st.t === null ? "–" : st.t.toFixed(2);
    $("position").textContent = (j + 1) + " / " + S.steps.length;
    const slider = $("slider");
    if (document.activeElement !== slider || S.playing || S.follow) slider.value = String(j);
    S.ui.actionCells.forEach((td, k) => { td.textContent = fmt(st.a[k]); });
    S.ui.stateCells.forEach((td, k) => { td.textContent = fmt(st.x[k]); });

    let overlay = null, overlayX = null;
    for (const m of meta.methods) {
      const r = latestRec(m.name, j);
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
      const fb = r.trusted === false && S.fb[r.m] ? S.fb[r.m][r.i] : null;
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
  function st_at(r, key, k) { const s = S.steps[r.i]; return s ? s[key][k] : null; }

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

  // ------------------------------------------------------------------ the timeline (canvas)
  let tlBase = null;
  function drawTimelineBase() {
    const c = $("timeline");
    const w = Math.max(200, Math.floor(c.clientWidth)), h = 120;
    const dpr = window.devicePixelRatio || 1;
    if (c.width !== Math.floor(w * dpr)) { c.width = Math.floor(w * dpr); c.height = Math.floor(h * dpr); }
    tlBase = tlBase || document.createElement("canvas");
    tlBase.width = c.width; tlBase.height = c.height;
    const g = tlBase.getContext("2d");
    g.setTransform(dpr, 0, 0, dpr, 0, 0);
    g.clearRect(0, 0, w, h);
    g.fillStyle = "#ffffff"; g.fillRect(0, 0, w, h);
    if (!S.meta) return;
    const methods = S.meta.methods.map((m) => m.name);
    const n = Math.max(S.steps.length, 2);
    const left = 90, right = w - 6, lanes = Math.max(1, methods.length), laneH = (h - 4) / lanes;
    const X = (i) => left + (right - left) * (i / (n - 1));
    const live = S.meta.live;
    const period = live ? live.period_s : S.meta.control_period_s;
    const lmin = Math.log10(1e-5), lmax = Math.log10(Math.max(10 * period, 1e-3));
    g.font = "12px system-ui, sans-serif";
    methods.forEach((m, k) => {
      const y0 = 2 + k * laneH, y1 = y0 + laneH - 3;
      g.fillStyle = k % 2 ? "#f6f6f6" : "#fbfbfb"; g.fillRect(left, y0, right - left, laneH - 2);
      g.fillStyle = "#222"; g.textBaseline = "middle"; g.fillText(m, 4, y0 + laneH / 2);
      const Y = (s) => y1 - (y1 - y0 - 6) * ((Math.log10(Math.max(s, 1e-5)) - lmin) / (lmax - lmin));
      // one control period
      g.strokeStyle = "#999"; g.setLineDash([2, 3]); g.beginPath();
      g.moveTo(left, Y(period)); g.lineTo(right, Y(period)); g.stroke(); g.setLineDash([]);
      const list = S.recs[m] || [];
      g.strokeStyle = LANE_COLOURS[k % LANE_COLOURS.length]; g.lineWidth = 1.5; g.beginPath();
      let started = false;
      for (const r of list) {
        const v = r.stale !== null && r.stale !== undefined ? r.stale : r.lat;
        if (v === null || v === undefined) continue;
        const x = X(r.i), y = Y(v);
        if (!started) { g.moveTo(x, y); started = true; } else g.lineTo(x, y);
      }
      g.stroke();
      g.fillStyle = "#D55E00";
      for (const r of list) if (r.trusted === false) g.fillRect(X(r.i) - 1, y0, Math.max(2, (right - left) / n), 7);
      g.fillStyle = "#000";
      for (const r of list) if (!r.ok) g.fillRect(X(r.i) - 1, y1 - 4, 3, 4);
    });
    tlBase.meta = { left, right, n };
  }
  function drawTimeline(j) {
    const c = $("timeline");
    const g = c.getContext("2d");
    if (S.dirtyTimeline || !tlBase) { drawTimelineBase(); S.dirtyTimeline = false; S.tlAt = performance.now(); }
    g.setTransform(1, 0, 0, 1, 0, 0);
    g.clearRect(0, 0, c.width, c.height);
    g.drawImage(tlBase, 0, 0);
    if (!tlBase.meta || j < 0) return;
    const dpr = window.devicePixelRatio || 1;
    const { left, right, n } = tlBase.meta;
    const x = (left + (right - left) * (j / (n - 1))) * dpr;
    g.strokeStyle = "#000"; g.lineWidth = 2 * dpr; g.beginPath(); g.moveTo(x, 0); g.lineTo(x, c.height); g.stroke();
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
    if (!S.steps.length) return;
    S.cur = Math.max(0, Math.min(S.steps.length - 1, j));
  }

  function frame(now) {
    const dt = S.lastT ? Math.min(0.25, (now - S.lastT) / 1000) : 0;
    S.lastT = now;
    const n = S.steps.length;
    if (n) {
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
          S.acc -= adv;
          if (S.cur + adv <= n - 1) S.cur += adv;
          else { S.cur = n - 1; if (S.finished) setPlaying(false); }
        }
      }
      if (S.cur !== S.lastRendered) render(S.cur);
      if (S.dirtyTimeline && (!S.tlAt || now - S.tlAt > 250)) drawTimeline(S.cur);
      else if (S.cur !== S.tlCur) drawTimeline(S.cur);
      S.tlCur = S.cur;
    }
    requestAnimationFrame(frame);
  }

  function togglePlay() {
    if (S.follow) { setFollow(false); setPlaying(false); return; }
    if (!S.playing && S.cur >= S.steps.length - 1 && S.finished) S.cur = 0;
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
      if (!tlBase || !tlBase.meta) return;
      const r = e.target.getBoundingClientRect();
      const { left, right, n } = tlBase.meta;
      setFollow(false);
      seek(Math.round(((e.clientX - r.left) - left) / (right - left) * (n - 1)));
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

  wire();
  connect();
  requestAnimationFrame(frame);
})();
