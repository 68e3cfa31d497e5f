// usdfog draw: the page. The server holds the truth (patterns, their samples, settings); the page
// draws it on the two images, sends what the user draws, and shows the fit.

import { api, events, imageUrl, loadImage, ApiError } from "./api.js";
import { Viewer, isTyping } from "./viewer.js";

const $ = (sel) => document.querySelector(sel);
const COLORS = { glow: "#ffb347", fog: "#4fc3f7", ray: "#e879f9" };
const NEED = { glow: { scene: 2, target: 2 }, fog: { scene: 2, target: 2 }, ray: { scene: 1, target: 2 } };
const STEPS = {
  glow: { scene: ["the glow's centre", "its edge"], target: ["the glow's centre", "its edge"] },
  fog: { scene: ["the fog line's start", "its end"], target: ["the fog line's start", "its end"] },
  ray: { scene: ["where the ray ends"], target: ["the ray's start", "its end"] },
};

let S = null;                         // the server's state (GET /api/state)
let tool = "select";
let draft = null;                     // { kind, scene: [], target: [], light }
let selected = null;                  // a pattern name
const loaded = {};                    // image name -> version shown
const timings = { navigationStart: 0 };
const fmt = (v, d = 1) => Number(v).toFixed(d);
const num = (v, p = 4) => (v == null ? "–" : Number(v).toPrecision(p));

// -- views -------------------------------------------------------------------------------------------

const views = {
  scene: new Viewer($("#canvas-scene"), "scene", { onClick, onMove, drawOverlay, onPress, onDrag, onRelease }),
  target: new Viewer($("#canvas-target"), "target", { onClick, onMove, drawOverlay, onPress, onDrag, onRelease }),
};

function onMove(view, p) {
  const el = $(`#cursor-${view.side}`);
  if (!p) { el.textContent = "–"; return; }
  const [w, h] = view.size;
  const out = p[0] < 0 || p[1] < 0 || p[0] > w || p[1] > h;
  el.textContent = `x ${fmt(p[0])}  y ${fmt(p[1])}${out ? "  (outside)" : ""}`;
  if (draft) redraw();
}

function redraw() { views.scene.draw(); views.target.draw(); }

function patternGeometry(p, side) {
  // [start, end] on this side (ray on the scene: from the light's projected position)
  if (side === "target") return [p.target[0], p.target[1]];
  if (p.kind === "ray") return [p.scene_start, p.scene[0]];
  return [p.scene[0], p.scene[1]];
}

function drawOverlay(ctx, view) {
  if (!S) return;
  const side = view.side;
  const L = (pt) => view.toLocal(pt[0], pt[1]);
  if (side === "scene") {
    for (const light of S.lights) {
      if (!light.pixel) continue;
      const [x, y] = L(light.pixel);
      ctx.save();
      ctx.strokeStyle = "#fff"; ctx.fillStyle = "rgba(255,255,255,0.18)"; ctx.lineWidth = 1.5;
      ctx.beginPath(); ctx.moveTo(x, y - 7); ctx.lineTo(x + 7, y); ctx.lineTo(x, y + 7); ctx.lineTo(x - 7, y); ctx.closePath();
      ctx.fill(); ctx.stroke();
      label(ctx, light.path.split("/").pop(), x + 9, y + 20, "#ddd");
      ctx.restore();
    }
  }
  for (const p of S.patterns) drawPattern(ctx, view, p, p.name === selected);
  if (draft) drawDraft(ctx, view);
}

function drawPattern(ctx, view, p, isSelected) {
  const side = view.side;
  const [a, b] = patternGeometry(p, side);
  if (!a || !b) return;
  const color = COLORS[p.kind];
  const L = (pt) => view.toLocal(pt[0], pt[1]);
  const [ax, ay] = L(a), [bx, by] = L(b);
  ctx.save();
  ctx.strokeStyle = color; ctx.lineWidth = isSelected ? 2.5 : 1.5;
  ctx.globalAlpha = isSelected || !selected ? 1 : 0.75;
  shadow(ctx);
  if (p.kind === "glow") {
    const r = Math.hypot(bx - ax, by - ay);
    for (let k = 1; k <= p.rings; k++) {
      ctx.beginPath(); ctx.arc(ax, ay, (r * k) / p.rings, 0, 2 * Math.PI); ctx.stroke();
    }
    line(ctx, ax, ay, bx, by, [4, 3]);
  } else {
    line(ctx, ax, ay, bx, by);
    arrow(ctx, ax, ay, bx, by);
  }
  handle(ctx, ax, ay, color, p.kind === "ray" && side === "scene" ? "light" : "start");
  handle(ctx, bx, by, color, "end");
  // The samples the fit reads: filled where kept, a red cross where dropped (outside an image).
  const pts = p.dragging ? [] : p.sample_points[side], kept = p.sample_points.kept;
  ctx.shadowBlur = 0;
  for (let i = 0; i < pts.length; i++) {
    const [x, y] = L(pts[i]);
    if (kept[i]) {
      ctx.fillStyle = color; ctx.beginPath(); ctx.arc(x, y, isSelected ? 2.6 : 2, 0, 2 * Math.PI); ctx.fill();
    } else {
      ctx.strokeStyle = "#ff4d4d"; ctx.lineWidth = 1.2;
      ctx.beginPath(); ctx.moveTo(x - 3, y - 3); ctx.lineTo(x + 3, y + 3); ctx.moveTo(x + 3, y - 3); ctx.lineTo(x - 3, y + 3); ctx.stroke();
    }
  }
  label(ctx, p.name, ax + 8, ay - 8, color);
  ctx.restore();
}

function drawDraft(ctx, view) {
  const side = view.side;
  const pts = draft[side].slice();
  let start = null;
  if (draft.kind === "ray" && side === "scene") {
    start = lightPixel(draft.light);
    if (start) pts.unshift(start);
  }
  const need = NEED[draft.kind][side] + (start ? 1 : 0);
  const cursor = view.cursor && pts.length < need ? view.cursor : null;
  const all = cursor ? [...pts, cursor] : pts;
  const L = (pt) => view.toLocal(pt[0], pt[1]);
  ctx.save();
  ctx.strokeStyle = "#fff"; ctx.lineWidth = 1.5; ctx.setLineDash([5, 4]);
  shadow(ctx);
  if (all.length >= 2) {
    const [ax, ay] = L(all[0]), [bx, by] = L(all[1]);
    if (draft.kind === "glow") {
      ctx.beginPath(); ctx.arc(ax, ay, Math.hypot(bx - ax, by - ay), 0, 2 * Math.PI); ctx.stroke();
    }
    line(ctx, ax, ay, bx, by, [5, 4]);
  }
  for (const p of pts) { const [x, y] = L(p); handle(ctx, x, y, "#fff", "start"); }
  ctx.restore();
}

function shadow(ctx) { ctx.shadowColor = "rgba(0,0,0,0.8)"; ctx.shadowBlur = 3; }
function line(ctx, ax, ay, bx, by, dash) {
  ctx.setLineDash(dash || []); ctx.beginPath(); ctx.moveTo(ax, ay); ctx.lineTo(bx, by); ctx.stroke(); ctx.setLineDash([]);
}
function arrow(ctx, ax, ay, bx, by) {
  const t = Math.atan2(by - ay, bx - ax), s = 9;
  ctx.beginPath();
  ctx.moveTo(bx - s * Math.cos(t - 0.4), by - s * Math.sin(t - 0.4)); ctx.lineTo(bx, by);
  ctx.lineTo(bx - s * Math.cos(t + 0.4), by - s * Math.sin(t + 0.4)); ctx.stroke();
}
function handle(ctx, x, y, color, kind) {
  ctx.save(); ctx.setLineDash([]); ctx.lineWidth = 1.5; ctx.strokeStyle = color; ctx.fillStyle = "rgba(0,0,0,0.55)";
  ctx.beginPath();
  if (kind === "end") ctx.rect(x - 4, y - 4, 8, 8); else ctx.arc(x, y, 4.5, 0, 2 * Math.PI);
  ctx.fill(); ctx.stroke(); ctx.restore();
}
function label(ctx, text, x, y, color) {
  ctx.save(); ctx.shadowBlur = 0; ctx.font = "12px system-ui, sans-serif";
  const w = ctx.measureText(text).width;
  ctx.fillStyle = "rgba(10,11,14,0.75)"; ctx.fillRect(x - 3, y - 11, w + 6, 15);
  ctx.fillStyle = color; ctx.fillText(text, x, y); ctx.restore();
}

function lightPixel(path) {
  const l = S.lights.find((l) => l.path === path);
  return l && l.pixel;
}

// -- tools ---------------------------------------------------------------------------------------------

function setTool(name) {
  if (name === "ray" && !rayLights().length) { toast("no light with a position in front of the camera: a ray line needs one", true); return; }
  tool = name;
  draft = name === "select" ? null : { kind: name, scene: [], target: [], light: name === "ray" ? $("#ray-light").value : null };
  for (const b of document.querySelectorAll("button[data-tool]")) b.classList.toggle("active", b.dataset.tool === name);
  $("#ray-light").hidden = name !== "ray";
  document.body.dataset.mode = name;
  hint();
  redraw();
}

function rayLights() { return S ? S.lights.filter((l) => l.kind === "sphere" && l.pixel) : []; }

function hint() {
  const el = $("#hint");
  if (!draft) { el.textContent = "G glow · F fog · R ray · click a pattern to select it, drag its handles to move them · wheel zooms · right-drag pans"; return; }
  const parts = [];
  for (const side of ["scene", "target"]) {
    const i = draft[side].length;
    if (i < NEED[draft.kind][side]) parts.push(`${side}: click ${STEPS[draft.kind][side][i]}`);
  }
  el.textContent = `${draft.kind} line — ${parts.join(" · ")} · Esc cancels`;
}

async function onClick(view, p, e) {
  if (!S) return;
  const side = view.side;
  if (!draft) { select(hitTest(view, p)); return; }
  if (draft[side].length >= NEED[draft.kind][side]) { toast(`${side} points done: now the other image`); return; }
  const [w, h] = view.size;
  if (p[0] < 0 || p[1] < 0 || p[0] > w || p[1] > h) { toast("outside the image: the fit would refuse that point", true); return; }
  draft[side].push([round(p[0]), round(p[1])]);
  hint();
  redraw();
  if (draft.scene.length === NEED[draft.kind].scene && draft.target.length === NEED[draft.kind].target) {
    const body = { kind: draft.kind, scene: draft.scene, target: draft.target };
    if (draft.kind === "ray") body.light = draft.light;
    draft = { kind: draft.kind, scene: [], target: [], light: draft.light };
    try {
      const made = await api("POST", "/api/patterns", body);
      await refresh();
      select(made.name);
      toast(`added ${made.name}: ${made.sample_points.kept.filter(Boolean).length} samples kept`);
    } catch (err) { toast(err.message, true); }
    hint();
    redraw();
  }
}

const round = (v) => Math.round(v * 100) / 100;

// Moving a point: press on a pattern's handle (no tool active), drag, release; Save writes it.
let editing = null;                   // { name, side, index }
function onPress(view, p) {
  if (draft || !S) return false;
  const [sx, sy] = view.toLocal(p[0], p[1]);
  const order = [...S.patterns].sort((a, b) => (b.name === selected) - (a.name === selected));
  for (const pat of order) {
    if (pat.locked) continue;
    const points = pat[view.side];
    for (let i = 0; i < points.length; i++) {
      const [qx, qy] = view.toLocal(points[i][0], points[i][1]);
      if (Math.hypot(qx - sx, qy - sy) <= 7) {
        editing = { name: pat.name, side: view.side, index: i };
        select(pat.name);
        return true;
      }
    }
  }
  return false;
}

function clampTo(view, p) {
  return [round(Math.min(view.size[0], Math.max(0, p[0]))), round(Math.min(view.size[1], Math.max(0, p[1])))];
}

function onDrag(view, p) {
  const pat = editing && S.patterns.find((q) => q.name === editing.name);
  if (!pat) return;
  pat[editing.side][editing.index] = clampTo(view, p);
  pat.dragging = true;
  redraw();
}

async function onRelease(view, p, moved) {
  const edit = editing;
  editing = null;
  const pat = edit && S.patterns.find((q) => q.name === edit.name);
  if (!pat || !moved) return;
  pat[edit.side][edit.index] = clampTo(view, p);
  try {
    await api("PUT", `/api/patterns/${encodeURIComponent(edit.name)}`, { [edit.side]: pat[edit.side] });
  } catch (err) { toast(err.message, true); }
  await refresh();
}

function hitTest(view, p) {
  let best = null, bestD = 10;     // screen pixels
  const [sx, sy] = view.toLocal(p[0], p[1]);
  for (const pat of S.patterns) {
    const [a, b] = patternGeometry(pat, view.side);
    if (!a || !b) continue;
    const pts = [a, b, ...pat.sample_points[view.side]];
    for (const q of pts) {
      const [qx, qy] = view.toLocal(q[0], q[1]);
      const d = Math.hypot(qx - sx, qy - sy);
      if (d < bestD) { bestD = d; best = pat.name; }
    }
  }
  return best;
}

function select(name) {
  selected = name;
  for (const li of document.querySelectorAll("#patterns li")) li.classList.toggle("selected", li.dataset.name === name);
  redraw();
}

async function deleteSelected() {
  if (!selected) return;
  const name = selected;
  try {
    await api("DELETE", `/api/patterns/${encodeURIComponent(name)}`);
    selected = null;
    await refresh();
    toast(`deleted ${name} (Save writes it)`);
  } catch (err) { toast(err.message, true); }
}

// -- panels --------------------------------------------------------------------------------------------

function renderPanels() {
  $("#save").classList.toggle("dirty", S.dirty);
  // Not while the user types in the side panel: a refresh (an image arriving) would eat the edit.
  const focus = document.activeElement;
  if (focus && focus.tagName === "INPUT" && $("#side").contains(focus)) return;
  const list = $("#patterns");
  list.replaceChildren();
  for (const p of S.patterns) {
    const kept = p.sample_points.kept.filter(Boolean).length, all = p.sample_points.kept.length;
    const li = el("li", { class: `pattern${p.name === selected ? " selected" : ""}`, "data-name": p.name });
    const head = el("div", { class: "row" });
    head.append(el("span", { class: "swatch", style: `background:${COLORS[p.kind]}` }));
    const name = el("input", { class: "name", value: p.name, title: "Rename (Enter)", spellcheck: "false" });
    name.disabled = p.locked;
    name.addEventListener("change", () => edit(p.name, { name: name.value }, name, p.name));
    head.append(name, el("span", { class: "kind" }, p.kind + (p.light ? ` · ${p.light.split("/").pop()}` : "")));
    const del = el("button", { class: "del", title: "Delete (Del)" }, "✕");
    del.disabled = p.locked;
    del.addEventListener("click", (e) => { e.stopPropagation(); selected = p.name; deleteSelected(); });
    head.append(del);
    const row = el("div", { class: "row small" });
    const fields = p.kind === "glow" ? ["rings", "samples", "weight"] : ["samples", "weight"];
    for (const f of fields) {
      const input = el("input", { type: "number", class: f, min: f === "weight" ? "0" : "1", step: f === "weight" ? "0.1" : "1", value: String(p[f]) });
      if (f !== "weight") input.max = String(S.limits[f]);   // the server's limits (usdfog.limits)
      input.disabled = p.locked;
      input.addEventListener("change", () => edit(p.name, { [f]: Number(input.value) }, input, p[f]));
      row.append(el("label", {}, f, input));
    }
    const meta = el("div", { class: "row small meta" },
      `${kept} of ${all} samples kept${all - kept ? `, ${all - kept} dropped (outside an image)` : ""}` +
      `${p.locked ? " · from another layer" : p.saved ? "" : " · unsaved"}`);
    li.append(head, row, meta);
    li.addEventListener("click", (e) => { if (e.target.tagName !== "INPUT") select(p.name); });
    list.append(li);
  }
  if (!S.patterns.length) list.append(el("li", { class: "empty" }, "No patterns yet: press G, F or R and click on both images."));

  const lights = $("#lights");
  lights.replaceChildren();
  const fitted = S.settings.lights;
  for (const l of S.lights) {
    const box = el("input", { type: "checkbox", title: "Fit this light" });
    box.checked = !fitted.length || fitted.includes(l.path);
    box.addEventListener("change", () => {
      const on = S.lights.filter((m) => (m.path === l.path ? box.checked : !fitted.length || fitted.includes(m.path))).map((m) => m.path);
      settings({ lights: on.length === S.lights.length ? [] : on });
    });
    const where = l.kind === "distant" ? "distant" : l.pixel ? `(${fmt(l.pixel[0])}, ${fmt(l.pixel[1])})${l.in_frame ? "" : " outside the frame"}` : "behind the camera";
    lights.append(el("li", {}, el("label", {}, box, el("span", { class: "path", title: l.path }, l.path), el("span", { class: "where" }, where))));
  }
  const sel = $("#ray-light");
  const keep = sel.value;
  sel.replaceChildren(...rayLights().map((l) => el("option", { value: l.path }, l.path.split("/").pop())));
  if (keep && [...sel.options].some((o) => o.value === keep)) sel.value = keep;

  $("#colorspace").value = S.settings.target_colorspace;
  $("#colorspace").placeholder = S.target.colorspace;
  $("#alpha").value = S.settings.alpha;
  $("#beta").value = S.settings.beta;
  $("#scene-info").textContent = `${S.scene.size[0]}×${S.scene.size[1]}${S.scene.resolution_saved ? "" : " (default; Save pins it)"} · ${S.camera}`;
  $("#target-info").textContent = `${S.target.size[0]}×${S.target.size[1]} · ${S.target.path.split("/").pop()}`;
  $("#writes").textContent = `Save writes ${S.writes}`;
  $("#save").classList.toggle("dirty", S.dirty);
}

async function edit(name, change, input, previous) {
  input.blur();                       // so that the refresh below rebuilds the list
  try {
    const p = await api("PUT", `/api/patterns/${encodeURIComponent(name)}`, change);
    if (selected === name) selected = p.name;
    await refresh();
  } catch (err) {
    toast(err.message, true);
    input.value = previous;
  }
}

async function settings(change) {
  document.activeElement?.blur?.();
  try { await api("PUT", "/api/settings", change); await refresh(); } catch (err) { toast(err.message, true); await refresh(); }
}

function el(tag, attrs = {}, ...children) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) e.setAttribute(k, v);
  if ("value" in attrs) e.value = attrs.value;
  e.append(...children);
  return e;
}

let toastTimer = null;
function toast(message, isError = false) {
  const t = $("#status");
  t.textContent = message;
  t.classList.toggle("error", isError);
  clearTimeout(toastTimer);
  toastTimer = setTimeout(() => { t.textContent = ""; t.classList.remove("error"); }, isError ? 9000 : 4000);
}

// -- state and images ------------------------------------------------------------------------------------

async function refresh() {
  S = await api("GET", "/api/state");
  views.scene.setSize(S.scene.size);
  views.target.setSize(S.target.size);
  renderPanels();
  if (S.render_error) { $("#scene-quality").textContent = "render failed"; toast(S.render_error, true); }
  // The patterns, settings and target show at once; the scene image comes when it is rendered.
  await Promise.all([loadScene(), loadTarget()]);
  showFit(S.fit);
  redraw();
  window.usdfog.state = S;
}

async function loadScene() {
  const wants = [["scene_fine", "scene", "fine"], ["scene_preview", "scene", "preview"]];
  for (const [key, name, quality] of wants) {
    const v = S.images[key];
    if (v === undefined) continue;
    if (loaded.scene && loaded.scene.key === "scene_fine" && key === "scene_preview") break;
    if (!loaded.scene || loaded.scene.version !== v) {
      const img = await loadImage(imageUrl(name, v, quality));
      loaded.scene = { key, version: v };
      views.scene.setImage(img, S.scene.size);
      $("#scene-quality").textContent = quality === "fine" ? "fine" : "quick preview";
      if (!timings.firstScene) timings.firstScene = performance.now();
      if (quality === "fine" && !timings.fineScene) timings.fineScene = performance.now();
    }
    break;
  }
}

async function loadTarget() {
  if (!loaded.target || loaded.target !== S.target.colorspace) {
    const img = await loadImage(imageUrl("target", S.target.colorspace));
    loaded.target = S.target.colorspace;
    views.target.setImage(img, S.target.size);
  }
}

// -- fit -----------------------------------------------------------------------------------------------------

async function startFit() {
  try {
    timings.fitStart = performance.now();
    timings.fitShown = 0;
    const f = await api("POST", "/api/fit");
    showFit(f);
  } catch (err) { toast(err.message, true); }
}

let shownFit = null;
async function showFit(f) {
  if (!f) return;
  const busy = ["queued", "running", "rendering"].includes(f.state);
  $("#fit").disabled = busy;
  $("#stop").hidden = !busy;
  const prog = $("#fit-progress");
  prog.hidden = !busy;
  const line = $("#fit-line");
  if (f.state === "idle") { line.textContent = "Not fitted yet."; return; }
  if (busy) {
    line.textContent = f.state === "rendering" ? "Fitted; rendering the after image…" :
      f.state === "queued" ? "Waiting for the renderer…" :
      `Fitting: ${f.evaluations || 0} evaluations${f.objective != null ? `, objective ${num(f.objective)}` : ""}`;
    return;
  }
  if (f.state === "error") { line.textContent = f.error; line.classList.add("error"); return; }
  line.classList.remove("error");
  const s = f.summary;
  line.replaceChildren(el("span", { class: `badge ${s.status}` }, s.status), ` ${s.evaluations} evaluations, ${fmt(s.seconds, 2)} s`);
  const results = $("#fit-results");
  results.replaceChildren();
  results.append(el("div", { class: "small" }, `objective ${num(s.objective.initial)} → ${num(s.objective.final)} (threshold ${num(s.objective.threshold, 3)})`));
  results.append(el("div", { class: "small" }, s.message));
  const table = el("table", { class: "values" });
  for (const [name, value] of Object.entries(s.parameters)) {
    table.append(el("tr", {}, el("td", {}, name), el("td", {}, Array.isArray(value) ? value.map((v) => num(v)).join(", ") : num(value, 5))));
  }
  results.append(el("h3", {}, "Fitted"), table);
  const held = Object.entries(s.undetermined);
  if (held.length) {
    const ul = el("ul", { class: "held" });
    for (const [name, h] of held) {
      ul.append(el("li", {}, el("b", {}, name), ` held at ${num(h.value)} (${h.kept === "stage" ? "the stage's value" : "where the fit left it"}): the patterns do not determine it` + (h.with.length ? `; it trades against ${h.with.join(", ")}` : "")));
    }
    results.append(el("h3", {}, "Undetermined"), ul);
  }
  for (const w of s.warnings) results.append(el("div", { class: "small warn" }, w));
  if (f.state === "done" && shownFit !== f.number) {
    shownFit = f.number;
    await showCompare(true);
  } else if (f.state === "done" && S && S.images.after !== shownAfter) {
    await showCompare(false);      // the finer after image
  }
}

let shownAfter = null;
async function showCompare(open = false) {
  shownAfter = S && S.images.after;
  const [before, after, target] = await Promise.all([
    loadImage(imageUrl("before", S.images.before)), loadImage(imageUrl("after", shownAfter)),
    loadImage(imageUrl("target", S.target.colorspace))]);
  $("#img-before").src = before.src;
  $("#img-after").src = after.src;
  $("#img-target").src = target.src;
  $("#wipe-a").src = after.src;
  $("#wipe-b").src = $("#wipe-mode").value === "before" ? before.src : target.src;
  $("#compare-btn").disabled = false;
  if (open) setCompare(true);
  if (timings.fitStart && !timings.fitShown) timings.fitShown = performance.now();
  window.usdfog.timings.fit = timings.fitShown ? timings.fitShown - timings.fitStart : null;
}

function setCompare(on) {
  $("#compare").hidden = !on;
  $("#views").hidden = on;
  $("#compare-btn").classList.toggle("active", on);
  if (!on) { views.scene.resize(); views.target.resize(); }
}

function wipe() {
  const v = Number($("#wipe").value);
  $("#wipe-b-wrap").style.clipPath = `inset(0 0 0 ${v}%)`;
  $("#wipe-line").style.left = `${v}%`;
}

// -- keys and wiring ---------------------------------------------------------------------------------------

async function save() {
  try {
    const r = await api("POST", "/api/save");
    await refresh();
    toast(r.written ? `saved ${r.written}` : "nothing to save");
  } catch (err) { toast(err.message, true); }
}

window.addEventListener("keydown", (e) => {
  if ((e.ctrlKey || e.metaKey) && e.key.toLowerCase() === "s") { e.preventDefault(); save(); return; }
  if (isTyping(e)) return;
  const k = e.key.toLowerCase();
  if (k === "g") setTool("glow");
  else if (k === "f") setTool("fog");
  else if (k === "r") setTool("ray");
  else if (k === "v") setTool("select");
  else if (k === "escape") {
    if (!$("#compare").hidden) setCompare(false);
    else if (draft && (draft.scene.length || draft.target.length)) { draft = { ...draft, scene: [], target: [] }; hint(); redraw(); }
    else setTool("select");
  } else if (k === "delete" || k === "backspace") { e.preventDefault(); deleteSelected(); }
  else if (k === "c" && !$("#compare-btn").disabled) setCompare($("#compare").hidden);
  else if (k === "0") { views.scene.fit(); views.target.fit(); }
  else if (k === "enter" && (e.ctrlKey || e.metaKey)) startFit();
});

for (const b of document.querySelectorAll("button[data-tool]")) b.addEventListener("click", () => setTool(b.dataset.tool));
$("#ray-light").addEventListener("change", () => { if (draft && draft.kind === "ray") { draft.light = $("#ray-light").value; redraw(); } });
$("#save").addEventListener("click", save);
$("#fit").addEventListener("click", startFit);
$("#stop").addEventListener("click", () => api("DELETE", "/api/fit").catch((err) => toast(err.message, true)));
$("#compare-btn").addEventListener("click", () => setCompare($("#compare").hidden));
$("#wipe").addEventListener("input", wipe);
$("#wipe-mode").addEventListener("change", () => showCompare(false));
$("#colorspace").addEventListener("change", () => settings({ target_colorspace: $("#colorspace").value }));
$("#alpha").addEventListener("change", () => settings({ alpha: Number($("#alpha").value) }));
$("#beta").addEventListener("change", () => settings({ beta: Number($("#beta").value) }));
window.addEventListener("beforeunload", (e) => { if (S && S.dirty) { e.preventDefault(); e.returnValue = ""; } });

// What scripts and tests read: the state, coordinate mapping, timings (ms since navigation).
window.usdfog = {
  state: null,
  timings,
  toScreen: (side, x, y) => views[side].toScreen(x, y),
  toImage: (side, cx, cy) => views[side].toImage(cx, cy),
  view: (side) => ({ zoom: views[side].zoom, offset: views[side].offset, size: views[side].size }),
  shown: (side) => Boolean(views[side].image),     // whether the side shows its image yet
  ready: false,
};

async function main() {
  try {
    await refresh();
  } catch (err) {
    toast(err instanceof ApiError ? err.message : String(err), true);
    return;
  }
  setTool("select");
  wipe();
  events({
    image: () => refresh().catch((err) => toast(err.message, true)),
    fit: (f) => { showFit(f); if (["done", "error"].includes(f.state)) refresh(); },
    state: () => refresh(),
    error: (e) => toast(e.error, true),
  });
  window.usdfog.ready = true;
}
main();
