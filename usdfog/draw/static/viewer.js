// One image on a canvas, at any zoom: wheel zooms about the cursor, middle or right drag (or
// Space + drag) pans, 0 fits the image to the pane. Image pixels: x right, y down, origin at the
// top-left corner of the top-left pixel, as usdfog's pattern coordinates.

export class Viewer {
  constructor(canvas, side, { onClick, onMove, drawOverlay, onPress, onDrag, onRelease }) {
    this.canvas = canvas;
    this.side = side;
    this.ctx = canvas.getContext("2d");
    this.image = null;          // an HTMLImageElement or null
    this.size = [1, 1];         // the image's logical size in pixels (what coordinates refer to)
    this.zoom = 1;              // screen pixels per image pixel
    this.offset = [0, 0];       // screen position of image pixel (0, 0), in CSS pixels
    this.cursor = null;         // image coordinates under the cursor, or null
    this.fitted = false;        // whether the view still follows the pane's size
    this.onClick = onClick;
    this.onMove = onMove;
    this.drawOverlay = drawOverlay;
    this.onPress = onPress;       // (view, point) -> true when it takes the drag (moving a handle)
    this.onDrag = onDrag;
    this.onRelease = onRelease;
    this._drag = null;
    this._space = false;
    this._bind();
    new ResizeObserver(() => this.resize()).observe(canvas.parentElement);
  }

  setImage(image, size) {
    const first = !this.image || this.size[0] !== size[0] || this.size[1] !== size[1];
    this.image = image;
    this.size = size;
    if (first) this.fit();
    this.draw();
  }

  setSize(size) {
    const changed = this.size[0] !== size[0] || this.size[1] !== size[1];
    this.size = size;
    if (changed) this.fit();
  }

  resize() {
    const dpr = window.devicePixelRatio || 1;
    const { clientWidth: w, clientHeight: h } = this.canvas;
    this.canvas.width = Math.max(1, Math.round(w * dpr));
    this.canvas.height = Math.max(1, Math.round(h * dpr));
    if (this.fitted) this.fit();
    else this.draw();
  }

  fit() {
    const { clientWidth: w, clientHeight: h } = this.canvas;
    const margin = 16;
    this.zoom = Math.max(1e-3, Math.min((w - 2 * margin) / this.size[0], (h - 2 * margin) / this.size[1]));
    this.offset = [(w - this.size[0] * this.zoom) / 2, (h - this.size[1] * this.zoom) / 2];
    this.fitted = true;
    this.draw();
  }

  zoomAt(factor, sx, sy) {
    const zoom = Math.min(256, Math.max(0.05, this.zoom * factor));
    const [ix, iy] = this.toImageLocal(sx, sy);
    this.zoom = zoom;
    this.offset = [sx - ix * zoom, sy - iy * zoom];
    this.fitted = false;
    this.draw();
  }

  // canvas-local CSS pixels <-> image pixels
  toImageLocal(sx, sy) {
    return [(sx - this.offset[0]) / this.zoom, (sy - this.offset[1]) / this.zoom];
  }
  toLocal(x, y) {
    return [this.offset[0] + x * this.zoom, this.offset[1] + y * this.zoom];
  }
  // page (client) coordinates <-> image pixels
  toImage(clientX, clientY) {
    const r = this.canvas.getBoundingClientRect();
    return this.toImageLocal(clientX - r.left, clientY - r.top);
  }
  toScreen(x, y) {
    const r = this.canvas.getBoundingClientRect();
    const [sx, sy] = this.toLocal(x, y);
    return [r.left + sx, r.top + sy];
  }

  _bind() {
    const c = this.canvas;
    c.addEventListener("contextmenu", (e) => e.preventDefault());
    c.addEventListener("wheel", (e) => {
      e.preventDefault();
      const r = c.getBoundingClientRect();
      this.zoomAt(Math.pow(1.0015, -e.deltaY), e.clientX - r.left, e.clientY - r.top);
    }, { passive: false });
    c.addEventListener("pointerdown", (e) => {
      c.setPointerCapture(e.pointerId);
      const pan = e.button === 1 || e.button === 2 || (e.button === 0 && this._space);
      this._drag = { x: e.clientX, y: e.clientY, offset: [...this.offset], pan, moved: false, button: e.button };
      if (!pan && e.button === 0 && this.onPress?.(this, this.toImage(e.clientX, e.clientY))) this._drag.edit = true;
    });
    c.addEventListener("pointermove", (e) => {
      const [x, y] = this.toImage(e.clientX, e.clientY);
      this.cursor = [x, y];
      if (this._drag) {
        const dx = e.clientX - this._drag.x, dy = e.clientY - this._drag.y;
        if (Math.hypot(dx, dy) > 3) this._drag.moved = true;
        if (this._drag.pan) {
          this.offset = [this._drag.offset[0] + dx, this._drag.offset[1] + dy];
          this.fitted = false;
        } else if (this._drag.edit && this._drag.moved) {
          this.onDrag?.(this, [x, y]);
        }
      }
      this.onMove?.(this, this.cursor);
      this.draw();
    });
    c.addEventListener("pointerup", (e) => {
      const drag = this._drag;
      this._drag = null;
      if (drag && drag.edit) {
        this.onRelease?.(this, this.toImage(e.clientX, e.clientY), drag.moved);
        return;
      }
      if (drag && !drag.pan && !drag.moved && drag.button === 0) {
        this.onClick?.(this, this.toImage(e.clientX, e.clientY), e);
      }
    });
    c.addEventListener("pointerleave", () => {
      this.cursor = null;
      this.onMove?.(this, null);
      this.draw();
    });
    window.addEventListener("keydown", (e) => { if (e.code === "Space" && !isTyping(e)) this._space = true; });
    window.addEventListener("keyup", (e) => { if (e.code === "Space") this._space = false; });
  }

  draw() {
    const ctx = this.ctx;
    const dpr = window.devicePixelRatio || 1;
    ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
    ctx.clearRect(0, 0, this.canvas.width, this.canvas.height);
    const [x0, y0] = this.toLocal(0, 0);
    const [w, h] = [this.size[0] * this.zoom, this.size[1] * this.zoom];
    ctx.fillStyle = "#101114";
    ctx.fillRect(x0, y0, w, h);
    if (this.image) {
      // Pixels stay crisp when zoomed in; a half-size preview is smoothed.
      ctx.imageSmoothingEnabled = this.image.naturalWidth < this.size[0] || this.zoom < 1;
      ctx.drawImage(this.image, x0, y0, w, h);
    }
    ctx.strokeStyle = "#3a3d45";
    ctx.lineWidth = 1;
    ctx.strokeRect(x0 - 0.5, y0 - 0.5, w + 1, h + 1);
    this.drawOverlay?.(ctx, this);
  }
}

export function isTyping(e) {
  const t = e.target;
  return t && (t.tagName === "INPUT" || t.tagName === "SELECT" || t.tagName === "TEXTAREA" || t.isContentEditable);
}
