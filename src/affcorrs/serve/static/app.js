// affcorrs browser UI: paint part masks on a support, save it to the library, transfer to targets.
// Plain JavaScript, no libraries, nothing from the network but this server (/v1 API).
"use strict";

const COLORS = ["#ff3b30", "#1e90ff", "#34c759", "#ffcc00", "#af52de", "#ff9500", "#00c7be", "#ff2d55"];
const SKILLS = ["none", "grasp", "contain"];
const $ = (id) => document.getElementById(id);
const AUTO = "@auto";  // the support picker's "best supports (auto)" (no support name starts with @)

const state = {
  image: null,          // HTMLImageElement of the support (natural size = mask size)
  imageDataUrl: null,   // what is sent as the support image
  parts: [],            // {name, skill, color, canvas}
  active: 0,
  drawing: false,
  last: null,
  polygon: [],
};

async function api(method, path, body) {
  const opts = { method, headers: {} };
  if (body !== undefined) {
    opts.headers["Content-Type"] = "application/json";
    opts.body = JSON.stringify(body);
  }
  const r = await fetch(path, opts);
  let data = null;
  try { data = await r.json(); } catch (e) { data = { error: `HTTP ${r.status}` }; }
  if (!r.ok) {
    const msg = (data && data.error) || `HTTP ${r.status}`;
    throw new Error(data && data.hint ? `${msg} (fix: ${data.hint})` : msg);
  }
  return data;
}

function setStatus(el, text, kind) {
  el.textContent = text;
  el.className = "status" + (kind ? " " + kind : "");
}

// ------------------------------------------------------------------ library lists
async function refreshLibrary(select) {
  const data = await api("GET", "/v1/supports");
  for (const id of ["library-select", "target-support"]) {
    const el = $(id);
    const keep = select || el.value;
    el.innerHTML = '<option value="">—</option>';
    if (id === "target-support") {
      const o = document.createElement("option");
      o.value = AUTO;
      o.textContent = "best supports (auto)";
      el.appendChild(o);
    }
    for (const s of data.supports) {
      const o = document.createElement("option");
      o.value = s.name;
      o.textContent = `${s.name}${s.class ? " (" + s.class + ")" : ""}: ${Object.keys(s.parts).join(", ")}`;
      el.appendChild(o);
    }
    if (keep) el.value = keep;
  }
  autoOptions();
}

function autoOptions() {
  $("auto-options").hidden = $("target-support").value !== AUTO;
}

async function health() {
  try {
    const h = await api("GET", "/healthz");
    $("health").textContent = `backbone ${h.backbone}` + (h.busy ? ` · busy (${h.busy})` : " · ready");
  } catch (e) {
    $("health").textContent = "server unreachable";
  }
}

// ------------------------------------------------------------------ support canvas
function loadImage(src) {
  return new Promise((resolve, reject) => {
    const img = new Image();
    img.onload = () => resolve(img);
    img.onerror = () => reject(new Error("the image could not be read"));
    img.src = src;
  });
}

function fileToDataUrl(file) {
  return new Promise((resolve, reject) => {
    const r = new FileReader();
    r.onload = () => resolve(r.result);
    r.onerror = () => reject(new Error(`cannot read ${file.name}`));
    r.readAsDataURL(file);
  });
}

function newMaskCanvas() {
  const c = document.createElement("canvas");
  c.width = state.image.naturalWidth;
  c.height = state.image.naturalHeight;
  return c;
}

function addPart(name, skill) {
  if (!state.image) return;
  const color = COLORS[state.parts.length % COLORS.length];
  state.parts.push({ name, skill: skill || (SKILLS.includes(name) ? name : "none"), color, canvas: newMaskCanvas() });
  state.active = state.parts.length - 1;
  renderParts();
  render();
}

function setSupportImage(img, dataUrl) {
  state.image = img;
  state.imageDataUrl = dataUrl;
  state.parts = [];
  state.polygon = [];
  const c = $("support-canvas");
  c.width = img.naturalWidth;
  c.height = img.naturalHeight;
  const w = Math.min(720, Math.max(384, img.naturalWidth));
  c.style.width = `${w}px`;
  c.style.height = `${(w * img.naturalHeight) / img.naturalWidth}px`;
}

function renderParts() {
  const ul = $("part-list");
  ul.innerHTML = "";
  state.parts.forEach((p, i) => {
    const li = document.createElement("li");
    li.innerHTML = `<input type="radio" name="active-part" ${i === state.active ? "checked" : ""}>
      <span class="swatch" style="background:${p.color}"></span>
      <input class="part-name" size="9">
      <select class="part-skill">${SKILLS.map((s) => `<option ${s === p.skill ? "selected" : ""}>${s}</option>`).join("")}</select>
      <button type="button" class="remove-part" title="remove part">×</button>`;
    li.querySelector(".part-name").value = p.name;
    li.querySelector("input[type=radio]").onchange = () => { state.active = i; };
    li.querySelector(".part-name").oninput = (e) => { p.name = e.target.value.trim(); };
    li.querySelector(".part-skill").onchange = (e) => { p.skill = e.target.value; };
    li.querySelector(".remove-part").onclick = () => {
      state.parts.splice(i, 1);
      state.active = Math.max(0, Math.min(state.active, state.parts.length - 1));
      renderParts();
      render();
    };
    ul.appendChild(li);
  });
}

function render() {
  const c = $("support-canvas");
  const ctx = c.getContext("2d");
  ctx.clearRect(0, 0, c.width, c.height);
  if (!state.image) return;
  ctx.drawImage(state.image, 0, 0);
  const tint = document.createElement("canvas");
  tint.width = c.width;
  tint.height = c.height;
  const t = tint.getContext("2d");
  for (const p of state.parts) {
    t.globalCompositeOperation = "source-over";
    t.clearRect(0, 0, c.width, c.height);
    t.drawImage(p.canvas, 0, 0);
    t.globalCompositeOperation = "source-in";
    t.fillStyle = p.color;
    t.fillRect(0, 0, c.width, c.height);
    ctx.globalAlpha = 0.55;
    ctx.drawImage(tint, 0, 0);
    ctx.globalAlpha = 1;
  }
  if (state.polygon.length) {
    ctx.strokeStyle = "#fff";
    ctx.lineWidth = Math.max(1, c.width / 300);
    ctx.beginPath();
    state.polygon.forEach(([x, y], i) => (i ? ctx.lineTo(x, y) : ctx.moveTo(x, y)));
    ctx.stroke();
    for (const [x, y] of state.polygon) ctx.fillRect(x - 1, y - 1, 3, 3);
  }
}

function canvasPoint(e) {
  const c = $("support-canvas");
  const r = c.getBoundingClientRect();
  return [((e.clientX - r.left) * c.width) / r.width, ((e.clientY - r.top) * c.height) / r.height];
}

function tool() {
  return document.querySelector("input[name=tool]:checked").value;
}

function stroke(from, to) {
  const p = state.parts[state.active];
  if (!p) return;
  const ctx = p.canvas.getContext("2d");
  ctx.globalCompositeOperation = tool() === "eraser" ? "destination-out" : "source-over";
  ctx.strokeStyle = "#fff";
  ctx.fillStyle = "#fff";
  ctx.lineWidth = Number($("brush-size").value);
  ctx.lineCap = "round";
  ctx.lineJoin = "round";
  ctx.beginPath();
  ctx.moveTo(from[0], from[1]);
  ctx.lineTo(to[0], to[1]);
  ctx.stroke();
  render();
}

function closePolygon() {
  const p = state.parts[state.active];
  if (!p || state.polygon.length < 3) { state.polygon = []; render(); return; }
  const ctx = p.canvas.getContext("2d");
  ctx.globalCompositeOperation = "source-over";
  ctx.fillStyle = "#fff";
  ctx.beginPath();
  state.polygon.forEach(([x, y], i) => (i ? ctx.lineTo(x, y) : ctx.moveTo(x, y)));
  ctx.closePath();
  ctx.fill();
  state.polygon = [];
  render();
}

// a 0/255 PNG of a part: painted (alpha > 127) -> white, else black
function maskPng(p) {
  const c = document.createElement("canvas");
  c.width = p.canvas.width;
  c.height = p.canvas.height;
  const src = p.canvas.getContext("2d").getImageData(0, 0, c.width, c.height);
  const out = c.getContext("2d").createImageData(c.width, c.height);
  for (let i = 0; i < src.data.length; i += 4) {
    const v = src.data[i + 3] > 127 ? 255 : 0;
    out.data[i] = out.data[i + 1] = out.data[i + 2] = v;
    out.data[i + 3] = 255;
  }
  c.getContext("2d").putImageData(out, 0, 0);
  return c.toDataURL("image/png");
}

async function saveSupport() {
  const status = $("save-status");
  try {
    if (!state.image) throw new Error("open or upload a support image first");
    if (!state.parts.length) throw new Error("add a part and paint it");
    const name = $("support-name").value.trim();
    const body = { name, image: state.imageDataUrl, parts: {}, skills: {},
                   replace: $("support-replace").checked };
    const cls = $("support-class").value.trim();
    if (cls) body["class"] = cls;
    for (const p of state.parts) {
      body.parts[p.name] = maskPng(p);
      body.skills[p.name] = p.skill;
    }
    setStatus(status, "saving…");
    const s = await api("POST", "/v1/supports", body);
    await refreshLibrary();
    $("library-select").value = s.name;
    $("target-support").value = s.name;
    setStatus(status, `saved ${s.name} (${Object.keys(s.parts).join(", ")})`, "ok");
  } catch (e) {
    setStatus(status, e.message, "error");
  }
}

async function openSupport() {
  const status = $("save-status");
  const name = $("library-select").value;
  if (!name) return;
  try {
    const info = await api("GET", `/v1/supports/${encodeURIComponent(name)}`);
    const img = await loadImage(`/v1/supports/${encodeURIComponent(name)}/image`);
    const c = document.createElement("canvas");
    c.width = img.naturalWidth;
    c.height = img.naturalHeight;
    c.getContext("2d").drawImage(img, 0, 0);
    setSupportImage(img, c.toDataURL("image/png"));
    for (const [part, skill] of Object.entries(info.parts)) {
      addPart(part, skill || "none");
      const m = await loadImage(`/v1/supports/${encodeURIComponent(name)}/parts/${encodeURIComponent(part)}`);
      // white mask pixels -> opaque, black -> transparent
      const pc = state.parts[state.parts.length - 1].canvas;
      const ctx = pc.getContext("2d");
      ctx.drawImage(m, 0, 0);
      const d = ctx.getImageData(0, 0, pc.width, pc.height);
      for (let i = 0; i < d.data.length; i += 4) d.data[i + 3] = d.data[i] > 127 ? 255 : 0;
      ctx.putImageData(d, 0, 0);
    }
    $("support-name").value = name;
    $("support-class").value = info["class"] || "";
    $("target-support").value = name;
    renderParts();
    render();
    setStatus(status, `opened ${name}`, "ok");
  } catch (e) {
    setStatus(status, e.message, "error");
  }
}

// ------------------------------------------------------------------ transfer
function figure(src, caption, cls) {
  const f = document.createElement("figure");
  f.innerHTML = `<img class="${cls}"><figcaption></figcaption>`;
  f.querySelector("img").src = src;
  f.querySelector("img").alt = caption;
  f.querySelector("figcaption").textContent = caption;
  return f;
}

function thumbUrl(name, view) {
  return `/v1/supports/${encodeURIComponent(name)}/thumbnail?size=96&view=${encodeURIComponent(view)}`;
}

// per part: found / not found, with the evidence in the tooltip
function partStatus(parts) {
  const ul = document.createElement("ul");
  ul.className = "part-status";
  for (const [part, p] of Object.entries(parts)) {
    const li = document.createElement("li");
    li.dataset.part = part;
    const b = document.createElement("span");
    b.className = p.present ? "found" : "not-found";
    b.textContent = p.present ? "found" : "not found";
    li.append(`${part}: `, b, p.present ? ` (${(100 * p.fraction).toFixed(1)}% of the target)` : "");
    const ev = p.presence;
    if (ev) {
      li.title = (ev.rule === "memory" && ev.probability != null
        ? `memory rule: probability ${ev.probability.toFixed(2)} (present at ${ev.threshold.toFixed(2)}), ` : "") +
        `best score ${ev.best_score.toFixed(3)} vs background ${ev.background_energy.toFixed(3)}, ` +
        `${ev.mask_pixels} px` + (ev.kept ? ", mask kept" : "") + (ev.reason ? ` — ${ev.reason}` : "");
    }
    ul.appendChild(li);
  }
  return ul;
}

// per part: the supports the memory fused, as thumbnails with their scores and weights
function bestSupports(r) {
  const box = document.createElement("div");
  box.className = "best-supports";
  const h = document.createElement("b");
  h.textContent = "best supports";
  box.appendChild(h);
  for (const [part, hits] of Object.entries(r.supports || {})) {
    const row = document.createElement("div");
    row.className = "part-row";
    row.dataset.part = part;
    const name = document.createElement("b");
    name.textContent = part + (r.parts[part] && !r.parts[part].present ? " (not found)" : "");
    row.appendChild(name);
    for (const hit of hits) {
      const f = document.createElement("figure");
      f.className = "support-hit";
      f.innerHTML = '<img class="support-thumb"><figcaption></figcaption>';
      const img = f.querySelector("img");
      img.src = thumbUrl(hit.support, hit.view);
      img.alt = `${hit.support}${hit.view === "mirror" ? " (mirrored)" : ""}`;
      f.dataset.support = hit.support;
      f.dataset.view = hit.view;
      const cap = f.querySelector("figcaption");
      const n = document.createElement("span");
      n.className = "hit-name";
      n.textContent = hit.support + (hit.view === "mirror" ? " (mirrored)" : "");
      const sc = document.createElement("span");
      sc.className = "hit-score";
      sc.textContent = `score ${hit.score.toFixed(3)}`;
      const w = document.createElement("span");
      w.className = "hit-weight";
      w.textContent = `weight ${hit.weight.toFixed(2)}`;
      cap.append(n, sc, w);
      row.appendChild(f);
    }
    box.appendChild(row);
  }
  return box;
}

function transferBody(support, target) {
  const body = { support, target, scores: true, overlay: true };
  if (support !== AUTO) return body;
  const k = Number($("auto-top-k").value);
  if (!Number.isInteger(k) || k < 1 || k > 1000) throw new Error("top-k must be a whole number from 1 to 1000");
  return { ...body, support: "auto", top_k: k, fusion: $("auto-fusion").value,
           views: $("auto-mirror").checked ? "both" : "original", rerank: $("auto-rerank").value };
}

async function runTransfer() {
  const status = $("transfer-status");
  const files = Array.from($("target-files").files);
  const support = $("target-support").value;
  if (!support) { setStatus(status, "choose a support (save one first)", "error"); return; }
  if (!files.length) { setStatus(status, "choose one or more target images", "error"); return; }
  try { transferBody(support, ""); } catch (e) { setStatus(status, e.message, "error"); return; }
  const prog = $("progress");
  prog.hidden = false;
  prog.max = files.length;
  prog.value = 0;
  $("run-transfer").disabled = true;
  setStatus(status, "");
  let failed = 0;
  for (const [i, file] of files.entries()) {
    $("progress-text").textContent = `${i + 1} / ${files.length}: ${file.name}…`;
    const card = document.createElement("div");
    card.className = "result";
    card.innerHTML = `<div><b class="result-name"></b> <span class="muted"></span></div>`;
    card.querySelector(".result-name").textContent = file.name;
    card.querySelector(".muted").textContent = support === AUTO ? "best supports (auto)" : `support ${support}`;
    $("results").prepend(card);
    try {
      const target = await fileToDataUrl(file);
      const r = await api("POST", "/v1/transfer", transferBody(support, target));
      const images = document.createElement("div");
      images.className = "images";
      const overlayFig = figure("data:image/png;base64," + r.overlay_png, "transferred parts", "result-overlay");
      // the overlay is the target with its legend panel beside it: the target at the heatmaps' scale
      const overlayImg = overlayFig.querySelector("img");
      overlayImg.onload = () => { overlayImg.style.width = `${256 * overlayImg.naturalWidth / r.size[1]}px`; };
      images.appendChild(overlayFig);
      const links = document.createElement("div");
      links.className = "downloads";
      const stem = file.name.replace(/\.[^.]+$/, "");
      for (const [part, p] of Object.entries(r.parts)) {
        images.appendChild(figure("data:image/png;base64," + p.heatmap_png,
          p.present ? `${part} score (max ${p.score_max.toFixed(3)}), ${(100 * p.fraction).toFixed(1)}%`
                    : `${part}: not found (score max ${p.score_max.toFixed(3)})`, "result-heatmap"));
        const a = document.createElement("a");
        a.href = "data:image/png;base64," + p.mask_png;
        a.download = `${stem}_${part}.png`;
        a.className = "download-mask";
        a.textContent = `download ${part} mask`;
        links.appendChild(a);
      }
      card.appendChild(partStatus(r.parts));
      if (r.supports) card.appendChild(bestSupports(r));
      for (const w of r.warnings || []) {
        const d = document.createElement("div");
        d.className = "muted warning";
        d.textContent = w;
        card.appendChild(d);
      }
      card.appendChild(images);
      card.appendChild(links);
    } catch (e) {
      failed += 1;
      const err = document.createElement("div");
      err.className = "status error";
      err.textContent = e.message;
      card.appendChild(err);
    }
    prog.value = i + 1;
  }
  $("progress-text").textContent = `done: ${files.length - failed} of ${files.length}`;
  $("run-transfer").disabled = false;
  setStatus(status, failed ? `${failed} target(s) failed` : "", failed ? "error" : "ok");
  health(); // the header says "ready" again now, not at the next poll
}

// ------------------------------------------------------------------ wiring
function init() {
  const c = $("support-canvas");
  c.addEventListener("pointerdown", (e) => {
    if (!state.image) return;
    const pt = canvasPoint(e);
    if (tool() === "polygon") { state.polygon.push(pt); render(); return; }
    state.drawing = true;
    state.last = pt;
    c.setPointerCapture(e.pointerId);
    stroke(pt, pt);
  });
  c.addEventListener("pointermove", (e) => {
    if (!state.drawing) return;
    const pt = canvasPoint(e);
    stroke(state.last, pt);
    state.last = pt;
  });
  const end = () => { state.drawing = false; };
  c.addEventListener("pointerup", end);
  c.addEventListener("pointercancel", end);
  c.addEventListener("dblclick", () => { if (tool() === "polygon") closePolygon(); });
  $("polygon-close").onclick = closePolygon;
  $("clear-part").onclick = () => {
    const p = state.parts[state.active];
    if (p) { p.canvas.getContext("2d").clearRect(0, 0, p.canvas.width, p.canvas.height); render(); }
  };
  $("brush-size").oninput = (e) => { $("brush-size-value").textContent = e.target.value; };
  $("add-part").onclick = () => {
    const name = $("new-part-name").value.trim() || `part${state.parts.length + 1}`;
    addPart(name);
    $("new-part-name").value = "";
  };
  $("support-file").onchange = async (e) => {
    const f = e.target.files[0];
    if (!f) return;
    try {
      const url = await fileToDataUrl(f);
      setSupportImage(await loadImage(url), url);
      addPart("grasp", "grasp");
      $("support-name").value = $("support-name").value || f.name.replace(/\.[^.]+$/, "").replace(/[^A-Za-z0-9_.-]/g, "_");
      setStatus($("save-status"), `loaded ${f.name} (${state.image.naturalWidth}x${state.image.naturalHeight})`, "ok");
    } catch (err) {
      setStatus($("save-status"), err.message, "error");
    }
  };
  $("open-support").onclick = openSupport;
  $("save-support").onclick = saveSupport;
  $("run-transfer").onclick = runTransfer;
  $("target-support").onchange = autoOptions;
  refreshLibrary().catch((e) => setStatus($("save-status"), e.message, "error"));
  health();
  setInterval(health, 5000);
  document.body.dataset.ready = "1";
}

init();
