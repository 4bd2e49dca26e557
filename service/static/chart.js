/* A small strip chart of the tracking errors over mission time: x_e and y_e (mm) on top,
   theta_e (rad) below, the newest WINDOW_S seconds. No dependencies. */
"use strict";

(function () {
  const WINDOW_S = 30;
  const SERIES = [
    { key: "xe", label: "xₑ", color: "#2563eb", panel: 0 },
    { key: "ye", label: "yₑ", color: "#ea580c", panel: 0 },
    { key: "thetae", label: "θₑ", color: "#7c3aed", panel: 1 },
  ];

  function niceMax(v, floor) {
    v = Math.max(v, floor);
    const p = Math.pow(10, Math.floor(Math.log10(v)));
    for (const m of [1, 2, 5, 10]) if (m * p >= v) return m * p;
    return 10 * p;
  }

  class ErrorChart {
    constructor(canvas) {
      this.canvas = canvas;
      this.ctx = canvas.getContext("2d");
      this.points = []; // [t, xe, ye, thetae]
      this._dirty = true;
      new ResizeObserver(() => this._resize()).observe(canvas);
      this._resize();
      const loop = () => { if (this._dirty) { this._dirty = false; this.draw(); } requestAnimationFrame(loop); };
      requestAnimationFrame(loop);
    }

    _resize() {
      const r = this.canvas.getBoundingClientRect();
      this.dpr = window.devicePixelRatio || 1;
      this.w = Math.max(r.width, 1); this.h = Math.max(r.height, 1);
      this.canvas.width = Math.round(this.w * this.dpr);
      this.canvas.height = Math.round(this.h * this.dpr);
      this._dirty = true;
    }

    reset() { this.points = []; this._dirty = true; }

    push(t, xe, ye, thetae) {
      if (![t, xe, ye, thetae].every(Number.isFinite)) return;
      const last = this.points[this.points.length - 1];
      if (last && t < last[0]) this.points = []; // a new run
      this.points.push([t, xe, ye, thetae]);
      const t0 = t - WINDOW_S;
      let i = 0;
      while (i < this.points.length && this.points[i][0] < t0) i++;
      if (i > 0) this.points.splice(0, i);
      this._dirty = true;
    }

    draw() {
      const g = this.ctx, W = this.w, H = this.h;
      g.setTransform(this.dpr, 0, 0, this.dpr, 0, 0);
      g.clearRect(0, 0, W, H);
      const left = 44, right = 8, top = 16, gap = 14, bottom = 18;
      const ph = (H - top - bottom - gap) / 2;
      const panels = [{ y: top, unit: "mm", floor: 5 }, { y: top + ph + gap, unit: "rad", floor: 0.05 }];
      const pts = this.points;
      const tEnd = pts.length ? Math.max(pts[pts.length - 1][0], WINDOW_S) : WINDOW_S;
      const tStart = tEnd - WINDOW_S;
      const tx = (t) => left + (t - tStart) / WINDOW_S * (W - left - right);
      g.font = "10px system-ui, sans-serif";
      panels.forEach((p, k) => {
        let m = 0;
        for (const q of pts) {
          if (k === 0) m = Math.max(m, Math.abs(q[1]), Math.abs(q[2]));
          else m = Math.max(m, Math.abs(q[3]));
        }
        p.max = niceMax(m * 1.1, p.floor);
        const ty = (v) => p.y + ph / 2 - v / p.max * ph / 2;
        p.ty = ty;
        g.fillStyle = "#f7f9fc"; g.fillRect(left, p.y, W - left - right, ph);
        g.strokeStyle = "#d9dfe7"; g.lineWidth = 1;
        g.beginPath(); g.moveTo(left, ty(0) + 0.5); g.lineTo(W - right, ty(0) + 0.5); g.stroke();
        g.fillStyle = "#738091"; g.textAlign = "right"; g.textBaseline = "middle";
        const fmt = (v) => (p.unit === "rad" ? v.toFixed(v < 0.1 ? 3 : 2) : String(v));
        g.fillText(`+${fmt(p.max)}`, left - 4, p.y + 5);
        g.fillText("0", left - 4, ty(0));
        g.fillText(`−${fmt(p.max)}`, left - 4, p.y + ph - 5);
        g.save(); g.translate(9, p.y + ph / 2); g.rotate(-Math.PI / 2); g.textAlign = "center";
        g.fillText(p.unit, 0, 0); g.restore();
      });
      // time ticks
      g.fillStyle = "#738091"; g.textAlign = "center"; g.textBaseline = "top";
      for (let t = Math.ceil(tStart / 5) * 5; t <= tEnd; t += 5) {
        if (t < 0) continue;
        g.textAlign = tx(t) > W - right - 14 ? "right" : "center";
        g.fillText(`${t} s`, Math.min(tx(t), W - right), H - bottom + 4);
      }
      // series
      for (const s of SERIES) {
        const p = panels[s.panel], idx = s.key === "xe" ? 1 : s.key === "ye" ? 2 : 3;
        g.strokeStyle = s.color; g.lineWidth = 1.6; g.lineJoin = "round";
        g.beginPath();
        pts.forEach((q, i) => {
          const v = Math.max(-p.max, Math.min(p.max, q[idx]));
          const x = tx(q[0]), y = p.ty(v);
          i ? g.lineTo(x, y) : g.moveTo(x, y);
        });
        g.stroke();
      }
      // legend
      g.textAlign = "left"; g.textBaseline = "middle"; g.font = "600 11px system-ui, sans-serif";
      let lx = left + 4;
      for (const s of SERIES) {
        const ly = s.panel === 0 ? top - 8 : top + ph + gap - 7;
        if (s.panel === 1) lx = left + 4;
        g.fillStyle = s.color; g.fillRect(lx, ly - 1, 12, 3);
        g.fillText(s.label, lx + 15, ly);
        lx += 46;
      }
      if (!pts.length) {
        g.fillStyle = "#98a2b3"; g.textAlign = "center"; g.font = "12px system-ui, sans-serif";
        g.fillText("tracking errors appear while a mission runs", left + (W - left - right) / 2, top + ph / 2 - 12);
      }
    }
  }

  window.ErrorChart = ErrorChart;
})();
