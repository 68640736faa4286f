// Draws the playground's particles on a canvas; counts frames so a test or a benchmark can read the browser's rate.
// While the "draw" tool is on, the stroke being painted is drawn over the particles (the server adds the body when
// the pointer is released); `n`, `xy` and `tailCom(k)` let a test follow the particles of the last body added.
window.mpmStudio = {
  frames: 0, fps: 0, com: null, n: 0, xy: null, _t0: performance.now(), _f0: 0,
  tool: {}, stroke: {},
  palette: [[200, 40, 40], [120, 150, 190], [30, 110, 230]],
  ramp: (() => { const r = []; for (let i = 0; i < 16; i++) { const t = i / 15;
    r.push([Math.round(40 + 200 * t), Math.round(60 + 150 * Math.sin(Math.PI * t)), Math.round(230 * (1 - t))]); }
    return r; })(),
  decode(b64) { const s = atob(b64); const a = new Uint8Array(s.length); for (let i = 0; i < s.length; i++) a[i] = s.charCodeAt(i); return a; },
  setTool(id, tool, radiusPx) {
    const c = document.getElementById(id); if (!c) return;
    this.tool[id] = { name: tool, r: radiusPx };
    if (c._mpmStroke) return;
    c._mpmStroke = true;
    c.addEventListener('pointerdown', (e) => { if (this.tool[id]?.name === 'draw') this.stroke[id] = [[e.offsetX, e.offsetY]]; });
    c.addEventListener('pointermove', (e) => { const s = this.stroke[id]; if (s && e.buttons) s.push([e.offsetX, e.offsetY]); });
    for (const ev of ['pointerup', 'pointerleave', 'pointercancel']) c.addEventListener(ev, () => { this.stroke[id] = null; });
  },
  _drawStroke(id, ctx) {
    const s = this.stroke[id], t = this.tool[id]; if (!s || !t || t.name !== 'draw') return;
    ctx.save(); ctx.strokeStyle = 'rgba(80, 80, 80, 0.35)'; ctx.fillStyle = 'rgba(80, 80, 80, 0.35)';
    ctx.lineWidth = 2 * t.r; ctx.lineCap = 'round'; ctx.lineJoin = 'round';
    ctx.beginPath(); ctx.moveTo(s[0][0], s[0][1]); for (const p of s) ctx.lineTo(p[0], p[1]);
    if (s.length === 1) { ctx.arc(s[0][0], s[0][1], t.r, 0, 2 * Math.PI); ctx.fill(); } else ctx.stroke();
    ctx.restore();
  },
  tailCom(k) {
    if (!this.xy || k <= 0 || k > this.n) return null;
    let sx = 0, sy = 0;
    for (let p = this.n - k; p < this.n; p++) { sx += this.xy[2 * p] / 65535; sy += this.xy[2 * p + 1] / 65535; }
    return [sx / k, sy / k];
  },
  draw(id, xyB64, colB64) {
    const c = document.getElementById(id); if (!c) return;
    const ctx = c.getContext('2d'), W = c.width, H = c.height;
    const xy = new Uint16Array(this.decode(xyB64).buffer), col = this.decode(colB64);
    const img = ctx.createImageData(W, H), d = img.data;
    for (let i = 0; i < d.length; i += 4) { d[i] = d[i + 1] = d[i + 2] = 255; d[i + 3] = 255; }
    let sx = 0, sy = 0; const n = Math.min(col.length, xy.length >> 1);
    for (let p = 0; p < n; p++) {
      const fx = xy[2 * p] / 65535, fy = xy[2 * p + 1] / 65535; sx += fx; sy += fy;
      const k = col[p], rgb = k < 3 ? this.palette[k] : this.ramp[Math.min(15, k - 3)];
      const px = Math.floor(fx * (W - 1)), py = Math.floor((1 - fy) * (H - 1));
      for (let dy = 0; dy < 3; dy++) for (let dx = 0; dx < 3; dx++) {
        const X = px + dx - 1, Y = py + dy - 1; if (X < 0 || Y < 0 || X >= W || Y >= H) continue;
        const o = 4 * (Y * W + X); d[o] = rgb[0]; d[o + 1] = rgb[1]; d[o + 2] = rgb[2]; }
    }
    ctx.putImageData(img, 0, 0);
    this._drawStroke(id, ctx);
    this.com = n ? [sx / n, sy / n] : null;
    this.n = n; this.xy = xy;
    this.frames++;
    const now = performance.now();
    if (now - this._t0 > 1000) { this.fps = 1000 * (this.frames - this._f0) / (now - this._t0); this._t0 = now; this._f0 = this.frames;
      const e = document.getElementById('mpm-fps'); if (e) e.textContent = this.fps.toFixed(1); }
  },
};
