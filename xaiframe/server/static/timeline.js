// xaiframe live page: the timeline canvas. Latency (offline) or staleness (live) per method on a log scale,
// untrusted and failed steps marked, the shown step as a line. The whole run comes downsampled (the server's
// history: per span of steps the records, the largest and smallest value, untrusted and failed ones); what
// the page holds beyond the history's last step is drawn record by record, and a run the page holds whole
// (a short one) is drawn from its records alone.
"use strict";
(function (root) {
  const LANE_COLOURS = ["#0072B2", "#E69F00", "#009E73", "#CC79A7", "#56B4E9", "#D55E00", "#000000"];

  function Timeline(canvas) { this.c = canvas; this.base = null; this.geom = null; }

  // draw the run (S: the page's state: meta, store) onto the cached base image
  Timeline.prototype.drawBase = function (S) {
    const c = this.c;
    const w = Math.max(200, Math.floor(c.clientWidth)), h = 120;
    const dpr = root.devicePixelRatio || 1;
    if (c.width !== Math.floor(w * dpr)) { c.width = Math.floor(w * dpr); c.height = Math.floor(h * dpr); }
    const base = (this.base = this.base || root.document.createElement("canvas"));
    base.width = c.width; base.height = c.height;
    const g = base.getContext("2d");
    g.setTransform(dpr, 0, 0, dpr, 0, 0);
    g.clearRect(0, 0, w, h);
    g.fillStyle = "#ffffff"; g.fillRect(0, 0, w, h);
    if (!S.meta) return;
    const store = S.store;
    const methods = S.meta.methods.map((m) => m.name);
    const n = Math.max(store.n, 2);
    const left = 90, right = w - 6, lanes = Math.max(1, methods.length), laneH = (h - 4) / lanes;
    const X = (i) => left + (right - left) * (i / (n - 1));
    const live = S.meta.live;
    const period = live ? live.period_s : S.meta.control_period_s;
    const lmin = Math.log10(1e-5), lmax = Math.log10(Math.max(10 * period, 1e-3));
    const whole = store.fromStart && !store.dropped; // every record is held: no history needed
    const hist = whole ? null : store.history;
    const from = hist ? hist.n : 0;
    g.font = "12px system-ui, sans-serif";
    methods.forEach((m, k) => {
      const y0 = 2 + k * laneH, y1 = y0 + laneH - 3;
      g.fillStyle = k % 2 ? "#f6f6f6" : "#fbfbfb"; g.fillRect(left, y0, right - left, laneH - 2);
      g.fillStyle = "#222"; g.textBaseline = "middle"; g.fillText(m, 4, y0 + laneH / 2);
      const Y = (s) => y1 - (y1 - y0 - 6) * ((Math.log10(Math.max(s, 1e-5)) - lmin) / (lmax - lmin));
      g.strokeStyle = "#999"; g.setLineDash([2, 3]); g.beginPath(); // one control period
      g.moveTo(left, Y(period)); g.lineTo(right, Y(period)); g.stroke(); g.setLineDash([]);
      const colour = LANE_COLOURS[k % LANE_COLOURS.length];
      const hm = hist && hist.methods ? hist.methods[m] : null;
      const pts = [], untrusted = [], failed = [];
      if (hm) {
        const B = hist.buckets, span = hist.n / B;
        for (let q = 0; q < B; q++) {
          if (!hm.count[q]) continue;
          const xa = X(q * span), xb = X((q + 1) * span);
          if (hm.max[q] !== null) {
            pts.push([(xa + xb) / 2, Y(hm.max[q])]);
            if (hm.min[q] !== null && hm.min[q] < hm.max[q]) {
              g.fillStyle = colour + "33"; g.fillRect(xa, Y(hm.max[q]), Math.max(1, xb - xa), Y(hm.min[q]) - Y(hm.max[q]));
            }
          }
          if (hm.untrusted[q]) untrusted.push([xa, xb - xa]);
          if (hm.errors[q]) failed.push(xa);
        }
      }
      for (const r of store.recsFrom(m, from)) {
        const v = r.stale !== null && r.stale !== undefined ? r.stale : r.lat;
        if (v !== null && v !== undefined) pts.push([X(r.i), Y(v)]);
        if (r.trusted === false) untrusted.push([X(r.i), (right - left) / n]);
        if (!r.ok) failed.push(X(r.i));
      }
      g.strokeStyle = colour; g.lineWidth = 1.5; g.beginPath();
      pts.forEach(([x, y], q) => (q ? g.lineTo(x, y) : g.moveTo(x, y)));
      g.stroke();
      g.fillStyle = "#D55E00";
      for (const [x, wd] of untrusted) g.fillRect(x - 1, y0, Math.max(2, wd), 7);
      g.fillStyle = "#000";
      for (const x of failed) g.fillRect(x - 1, y1 - 4, 3, 4);
    });
    this.geom = { left, right, n };
  };

  // the base image and the line of step j
  Timeline.prototype.draw = function (S, j, dirty) {
    const c = this.c, g = c.getContext("2d");
    if (dirty || !this.base) this.drawBase(S);
    g.setTransform(1, 0, 0, 1, 0, 0);
    g.clearRect(0, 0, c.width, c.height);
    g.drawImage(this.base, 0, 0);
    if (!this.geom || j < 0) return;
    const dpr = root.devicePixelRatio || 1;
    const { left, right, n } = this.geom;
    const x = (left + (right - left) * (j / (n - 1))) * dpr;
    g.strokeStyle = "#000"; g.lineWidth = 2 * dpr; g.beginPath(); g.moveTo(x, 0); g.lineTo(x, c.height); g.stroke();
  };

  // the step at a click's x (CSS pixels from the canvas' left edge), or null
  Timeline.prototype.stepAt = function (x) {
    if (!this.geom) return null;
    const { left, right, n } = this.geom;
    return Math.round((x - left) / (right - left) * (n - 1));
  };

  root.XaiTimeline = Timeline;
})(typeof window !== "undefined" ? window : globalThis);
