// xaiframe live page: an environment's scene in SVG, from the documented shape vocabulary
// (xaiframe.core.environment.EnvSpec: line, polyline, polygon, circle, arrow, text; traces are drawn by the
// page from the steps it holds). Colours by role (Okabe-Ito); every text is set as text, never as HTML.
"use strict";
(function (root) {
  const SVGNS = "http://www.w3.org/2000/svg";
  // Okabe-Ito
  const ROLE = {
    agent: { stroke: "#0072B2", fill: "#0072B2" }, force: { stroke: "#D55E00", fill: "#D55E00" },
    overlay: { stroke: "#CC79A7", fill: "#CC79A7" }, water: { stroke: "none", fill: "#EAF3FA" },
    land: { stroke: "#8C7F66", fill: "#CFC6B4" }, berth: { stroke: "#009E73", fill: "#009E73" },
    path: { stroke: "#56B4E9", fill: "none" }, guide: { stroke: "#999999", fill: "none" },
    pivot: { stroke: "#333333", fill: "#333333" }, label: { stroke: "#222222", fill: "#222222" },
  };

  function svg(tag, attrs) {
    const e = document.createElementNS(SVGNS, tag);
    for (const k in attrs) if (attrs[k] !== undefined && attrs[k] !== null) e.setAttribute(k, String(attrs[k]));
    return e;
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

  root.XaiScene = { ROLE, svg, drawShape, pxScale };
})(typeof window !== "undefined" ? window : globalThis);
