// The live page's own scripts (xaiframe/server/static) run in node against a real server, with a minimal DOM.
//
//   node --expose-gc tests/page_harness.js URL STATIC_DIR SCENARIO.js
//
// URL is the page's (http://127.0.0.1:PORT/...); the page's scripts are loaded in the order index.html names
// them, their fetch and EventSource go to the server (node's fetch, an EventSource over node's http), and
// requestAnimationFrame is a 16 ms timer. SCENARIO.js is the body of an async function of (xai, h): xai is
// the page's window.__xai, h has wait(fn, seconds), sleep(ms), heap() (MB used after a garbage collection),
// elapsed() (seconds since the page started) and text(id). What it returns is printed as JSON. Only the
// server on 127.0.0.1 is reached.
"use strict";
const fs = require("fs");
const http = require("http");
const path = require("path");
const vm = require("vm");

const [url, staticDir, scenarioPath] = process.argv.slice(2);
const base = new URL(url);
const t0 = Date.now();

// ------------------------------------------------------------------ a minimal DOM
class ClassList {
  constructor(el) { this.el = el; }
  get set() { return new Set(this.el.className.split(/\s+/).filter(Boolean)); }
  add(...c) { const s = this.set; c.forEach((x) => s.add(x)); this.el.className = [...s].join(" "); }
  remove(...c) { const s = this.set; c.forEach((x) => s.delete(x)); this.el.className = [...s].join(" "); }
  toggle(c, on) { if (on === undefined ? !this.set.has(c) : on) this.add(c); else this.remove(c); }
  contains(c) { return this.set.has(c); }
}

function context2d() {
  return new Proxy({}, { get: (t, k) => (k in t ? t[k] : () => {}), set: (t, k, v) => { t[k] = v; return true; } });
}

class Element {
  constructor(tag) {
    this.tagName = String(tag).toUpperCase();
    this.children = [];
    this.attrs = {};
    this.className = "";
    this.classList = new ClassList(this);
    this.dataset = {};
    this.style = {};
    this.listeners = {};
    this._text = "";
    this.hidden = false;
    this.value = "";
    this.checked = false;
    this.width = 0; this.height = 0; this.clientWidth = 1000;
  }
  get textContent() { return this._text + this.children.map((c) => c.textContent).join(""); }
  set textContent(v) { this._text = String(v); this.children = []; }
  appendChild(c) { this.children.push(c); return c; }
  replaceChildren(...c) { this.children = c; this._text = ""; }
  setAttribute(k, v) { this.attrs[k] = String(v); }
  getAttribute(k) { return this.attrs[k] ?? null; }
  addEventListener(type, fn) { (this.listeners[type] = this.listeners[type] || []).push(fn); }
  dispatch(type, ev) { for (const fn of this.listeners[type] || []) fn(Object.assign({ target: this, preventDefault() {} }, ev)); }
  click() { if ("checked" in this) this.checked = !this.checked; this.dispatch("click"); this.dispatch("change"); }
  getBoundingClientRect() { return { left: 0, top: 0, width: 800, height: 400 }; }
  getContext() { return (this._ctx = this._ctx || context2d()); }
}
class TextNode { constructor(t) { this.textContent = String(t); } }

const byId = new Map();
const document = {
  title: "",
  activeElement: null,
  listeners: {},
  getElementById(id) {
    if (!byId.has(id)) {
      const el = new Element(id === "timeline" ? "canvas" : "div");
      if (id === "speed") el.value = "1";
      if (id === "showcf") el.checked = true;
      byId.set(id, el);
    }
    return byId.get(id);
  },
  createElement: (tag) => new Element(tag),
  createElementNS: (_ns, tag) => new Element(tag),
  createTextNode: (t) => new TextNode(t),
  addEventListener(type, fn) { (this.listeners[type] = this.listeners[type] || []).push(fn); },
};

// ------------------------------------------------------------------ EventSource over node's http
class EventSource {
  constructor(u) {
    this.url = new URL(u, base);
    this.readyState = 0;
    this.listeners = {};
    this.lastEventId = "";
    const req = http.get(this.url, { headers: { Accept: "text/event-stream" } }, (res) => {
      this.readyState = 1;
      this.emit("open", {});
      let buf = "";
      res.setEncoding("utf8");
      res.on("data", (chunk) => {
        buf += chunk;
        let k;
        while ((k = buf.indexOf("\n\n")) >= 0) { this.event(buf.slice(0, k)); buf = buf.slice(k + 2); }
      });
      res.on("end", () => { this.readyState = 2; this.emit("error", {}); });
    });
    req.on("error", () => { this.readyState = 2; this.emit("error", {}); });
    this.req = req;
  }
  addEventListener(type, fn) { (this.listeners[type] = this.listeners[type] || []).push(fn); }
  emit(type, ev) { for (const fn of this.listeners[type] || []) fn(ev); }
  event(block) {
    let type = "message", id = null;
    const data = [];
    for (const line of block.split("\n")) {
      if (!line || line.startsWith(":")) continue;
      const c = line.indexOf(":");
      const f = c < 0 ? line : line.slice(0, c), v = c < 0 ? "" : line.slice(c + 1).replace(/^ /, "");
      if (f === "event") type = v; else if (f === "data") data.push(v); else if (f === "id") id = v;
    }
    if (id !== null) this.lastEventId = id;
    if (data.length) this.emit(type, { data: data.join("\n"), lastEventId: this.lastEventId });
  }
  close() { this.req.destroy(); this.readyState = 2; }
}

// ------------------------------------------------------------------ the page's globals, then its scripts
const realFetch = globalThis.fetch;
Object.assign(globalThis, {
  window: globalThis, document, EventSource, devicePixelRatio: 1,
  location: { search: base.search, href: base.href },
  fetch: (u, o) => realFetch(new URL(u, base), o),
  requestAnimationFrame: (cb) => setTimeout(() => cb(performance.now()), 16),
});
globalThis.addEventListener = () => {};
const html = fs.readFileSync(path.join(staticDir, "index.html"), "utf8");
for (const m of html.matchAll(/<script src="\/static\/([\w.]+)"/g)) {
  vm.runInThisContext(fs.readFileSync(path.join(staticDir, m[1]), "utf8"), { filename: m[1] });
}

// ------------------------------------------------------------------ the scenario
const h = {
  sleep: (ms) => new Promise((r) => setTimeout(r, ms)),
  async wait(fn, seconds) {
    const end = Date.now() + 1000 * (seconds || 60);
    while (Date.now() < end) { if (fn()) return true; await h.sleep(10); }
    throw new Error("timed out waiting for " + fn + ": " + JSON.stringify(globalThis.__xai.snapshot()));
  },
  heap() { if (global.gc) global.gc(); return process.memoryUsage().heapUsed / 1e6; },
  maxRss() { // MB, this process's peak (VmHWM: getrusage's would count the python process node was forked from)
    const m = /VmHWM:\s+(\d+)/.exec(fs.readFileSync("/proc/self/status", "utf8"));
    return m ? Number(m[1]) / 1024 : null;
  },
  elapsed: () => (Date.now() - t0) / 1000,
  text: (id) => document.getElementById(id).textContent,
  el: (id) => document.getElementById(id),
};
const scenario = new (Object.getPrototypeOf(async function () {}).constructor)("xai", "h",
  fs.readFileSync(scenarioPath, "utf8"));
scenario(globalThis.__xai, h).then(
  (out) => { process.stdout.write(JSON.stringify(out) + "\n"); process.exit(0); },
  (err) => { process.stderr.write(String(err && err.stack || err) + "\n"); process.exit(1); },
);
