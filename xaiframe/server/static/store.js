// xaiframe live page: what the page holds of a run. A bounded window of blocks of steps (with their
// explanations) around what is shown, and the run downsampled (the server's history) for the timeline; a
// day-long run is never held whole. Plain data, no DOM: the same file runs in node for the tests.
"use strict";
(function (root) {
  const BLOCK = 250; // steps per block: what one window request asks for (/api/window)
  const MAX_BLOCKS = 12; // blocks held at most (3000 steps); the least recently used beyond that are dropped
  const LOOKBACK = 64; // records looked at, newest first, for the explanation shown at a step

  function Store() { this.reset(); }

  Store.BLOCK = BLOCK;
  Store.MAX_BLOCKS = MAX_BLOCKS;

  Store.prototype.reset = function () {
    this.blocks = new Map(); // block index -> {steps: [], recs: {m: [rec, ...] sorted by i}, fb: {m: {i: it}},
    //                          carry: {m: [recs before the block]}, complete, used}
    this.n = 0; // steps the run has (as far as the page knows)
    this.tick = 0;
    this.history = null;
    this.fromStart = false; // the stream is the whole run from step 0: every block it fills is complete
    this.dropped = 0; // blocks dropped so far (0: the page holds everything it was sent)
    this.pinned = []; // blocks never dropped: where the page is (set by the page)
  };

  Store.prototype.block = function (b, create) {
    let blk = this.blocks.get(b);
    if (!blk && create) {
      blk = { steps: [], recs: {}, fb: {}, carry: {}, complete: false, count: 0, used: ++this.tick };
      this.blocks.set(b, blk);
      this.evict([b]);
    }
    return blk || null;
  };

  // a step item from the stream (fromStream) or a window; a block the stream starts at its first step is whole
  Store.prototype.addStep = function (it, fromStream) {
    const b = Math.floor(it.i / BLOCK);
    const blk = this.block(b, true);
    if (fromStream && !blk.count && (this.fromStart || it.i % BLOCK === 0)) blk.complete = true;
    if (!blk.steps[it.i - b * BLOCK]) blk.count += 1;
    blk.steps[it.i - b * BLOCK] = it;
    it.traces = {};
    for (const sh of it.shapes || []) if (sh.type === "trace") it.traces[sh.id] = sh;
    if (it.i + 1 > this.n) this.n = it.i + 1;
    return blk;
  };

  function insertSorted(list, it) {
    let k = list.length;
    while (k > 0 && list[k - 1].i > it.i) k--;
    if (k > 0 && list[k - 1].i === it.i && list[k - 1].m === it.m) list[k - 1] = it; // the same record again
    else list.splice(k, 0, it);
  }

  // a record; one for a step whose block is not held is dropped (a window brings it when that block is needed)
  Store.prototype.addRec = function (it) {
    const blk = this.block(Math.floor(it.i / BLOCK), false);
    if (!blk) return false;
    insertSorted((blk.recs[it.m] = blk.recs[it.m] || []), it);
    return true;
  };

  // a record of a step before step i0 that comes with the block of i0 (shown until that block has its own)
  Store.prototype.addCarry = function (i0, it) {
    const blk = this.block(Math.floor(i0 / BLOCK), true);
    insertSorted((blk.carry[it.m] = blk.carry[it.m] || []), it);
  };

  Store.prototype.addFallback = function (it) {
    const blk = this.block(Math.floor(it.i / BLOCK), false);
    if (blk) (blk.fb[it.m] = blk.fb[it.m] || {})[it.i] = it;
  };

  // the items of /api/window for block b: its steps, their records, and the records just before it
  Store.prototype.addWindow = function (b, items) {
    const blk = this.block(b, true);
    const lo = b * BLOCK;
    for (const it of items) if (it.type === "step") this.addStep(it, false);
    for (const it of items) {
      if (it.type === "rec" && it.i < lo) this.addCarry(lo, it);
      else if (it.type === "rec") this.addRec(it);
      else if (it.type === "fallback") this.addFallback(it);
    }
    blk.complete = true;
    blk.used = ++this.tick;
  };

  Store.prototype.step = function (j) {
    const blk = this.blocks.get(Math.floor(j / BLOCK));
    return blk ? blk.steps[j - Math.floor(j / BLOCK) * BLOCK] || null : null;
  };

  // block b held whole (up to the run's end as far as it is known); touching it keeps it from being dropped
  Store.prototype.has = function (b) {
    const blk = this.blocks.get(b);
    if (!blk) return false;
    blk.used = ++this.tick;
    const want = Math.min(BLOCK, this.n - b * BLOCK);
    return blk.complete || blk.count >= want;
  };

  // records of method m at or before step j, newest first, across held blocks (then the block's carry-in)
  Store.prototype.recsBefore = function* (m, j) {
    let b = Math.floor(j / BLOCK);
    let seen = 0;
    while (b >= 0 && seen < LOOKBACK) {
      const blk = this.blocks.get(b);
      if (!blk) return;
      const list = blk.recs[m] || [];
      for (let k = list.length - 1; k >= 0 && seen < LOOKBACK; k--) {
        if (list[k].i > j) continue;
        seen += 1;
        yield list[k];
      }
      const prev = this.blocks.get(b - 1);
      if (!prev || !prev.complete) {
        const carry = blk.carry[m] || [];
        for (let k = carry.length - 1; k >= 0 && seen < LOOKBACK; k--) { seen += 1; yield carry[k]; }
        return;
      }
      b -= 1;
    }
  };

  // the explanation shown at step j: the newest record of its episode that was ready by then (a finished
  // run's last step of an episode shows the newest one there is)
  Store.prototype.latestRec = function (m, j, finished) {
    const st = this.step(j);
    if (!st) return null;
    const next = this.step(j + 1);
    const last = j + 1 >= this.n || (next !== null && next.e !== st.e);
    for (const r of this.recsBefore(m, j)) {
      if (r.e !== st.e) return null;
      if (r.ready <= j || (last && finished)) return r;
    }
    return null;
  };

  Store.prototype.fallback = function (m, i) {
    const blk = this.blocks.get(Math.floor(i / BLOCK));
    return blk && blk.fb[m] ? blk.fb[m][i] || null : null;
  };

  // the first held step of step j's episode, looking back at most `limit` steps
  Store.prototype.episodeStart = function (j, limit) {
    const st = this.step(j);
    let k = j;
    while (st && k > 0 && j - k < limit) {
      const p = this.step(k - 1);
      if (!p || p.e !== st.e) break;
      k -= 1;
    }
    return k;
  };

  // drop the least recently used blocks beyond MAX_BLOCKS, never the pinned ones nor those in `keep`
  Store.prototype.evict = function (keep) {
    if (this.blocks.size <= MAX_BLOCKS) return 0;
    const spare = (b) => !this.pinned.includes(b) && !(keep || []).includes(b);
    const order = [...this.blocks.entries()].filter(([b]) => spare(b)).sort((x, y) => x[1].used - y[1].used);
    let dropped = 0;
    while (this.blocks.size > MAX_BLOCKS && order.length) { this.blocks.delete(order.shift()[0]); dropped += 1; }
    this.dropped += dropped;
    return dropped;
  };

  // held records of method m (for the timeline's newest part, beyond the history's snapshot)
  Store.prototype.recsFrom = function (m, i0) {
    const out = [];
    for (const [b, blk] of [...this.blocks.entries()].sort((x, y) => x[0] - y[0])) {
      if ((b + 1) * BLOCK <= i0) continue;
      for (const r of blk.recs[m] || []) if (r.i >= i0) out.push(r);
    }
    return out;
  };

  Store.prototype.stats = function () {
    let steps = 0, recs = 0;
    for (const blk of this.blocks.values()) {
      steps += blk.count;
      for (const m in blk.recs) recs += blk.recs[m].length;
      for (const m in blk.carry) recs += blk.carry[m].length;
    }
    return { blocks: this.blocks.size, steps, recs, n: this.n };
  };

  root.XaiStore = Store;
  if (typeof module !== "undefined" && module.exports) module.exports = Store;
})(typeof window !== "undefined" ? window : globalThis);
