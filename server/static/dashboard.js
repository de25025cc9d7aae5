// The tcsm dashboard: one map at a time, drawn from above, kept live by the map's event stream.
// Everything comes from the server's REST routes; a read token, when tokens are configured, is kept
// in this tab's session storage and sent as a Bearer header.
"use strict";

const $ = (id) => document.getElementById(id);
const state = {
  mapId: null, token: sessionStorage.getItem("tcsm-token") || "",
  top: null, image: null, names: {}, colours: {}, counts: {}, hidden: new Set(), layers: null, objects: [], agents: [], selected: null,
  view: { scale: 4, x: 0, y: 0 }, fitted: false, stream: null,
};
// For tests and the curious: how many live updates were drawn, when the page loaded, the last render time.
window.tcsmDashboard = { loadedAt: Date.now(), updates: 0, renders: 0, lastRenderMs: null, seq: null };

// ------------------------------------------------------------------ talking to the server
async function api(path) {
  const headers = state.token ? { Authorization: `Bearer ${state.token}` } : {};
  let response;
  try {
    response = await fetch(path, { headers });
  } catch (error) {  // no answer at all: the server is down or restarting
    state.down = true;
    throw new Error("the server does not answer (stopped or restarting?): trying again every 5 s");
  }
  if (state.down) { state.down = false; setTimeout(() => refresh({ objects: true }), 0); }  // it is back
  if (response.status === 401 || response.status === 403) {
    $("token-form").hidden = false;
    const detail = (await response.json()).detail;
    throw new Error(response.status === 401 ? `401: the server wants a read token: enter one above (${detail})`
      : `403: the token may not read this (${detail})`);
  }
  if (response.status === 404 && state.mapId && path.startsWith(`/v1/maps/${encodeURIComponent(state.mapId)}`)) {
    const gone = state.mapId;
    state.mapId = null;
    throw new Error(`map '${gone}' is gone (deleted): pick another`);
  }
  if (!response.ok) throw new Error(`${path}: ${response.status} ${(await response.text()).slice(0, 200)}`);
  return response.json();
}

const DTYPES = { bool: Uint8Array, uint8: Uint8Array, uint16: Uint16Array, int32: Int32Array, float32: Float32Array };
function wireArray(wire) {  // tcsm's JSON arrays: {dtype, shape, data: base64 little-endian}
  const bytes = Uint8Array.from(atob(wire.data), (c) => c.charCodeAt(0));
  return { shape: wire.shape, data: new DTYPES[wire.dtype](bytes.buffer) };
}

function status(text, error = false) {
  $("status").textContent = text;
  $("status").className = error ? "error" : "";
}

// ------------------------------------------------------------------ colours: the server's palette
// (tcsm.schemas.palette): the labels answer gives each class id its colour, the agents answer each
// agent its own; nothing here invents a colour but the grey of a class the page has no colour for.
const UNKNOWN_RGB = [128, 128, 128];
const TOP_K_NONE = -(2 ** 31);  // tcsm.schemas.api.TOP_K_NONE
// Voxels without a class (label 65535: most real recordings, which have no segmenter) are a class
// too: "geometry", grey shaded by the height of the column's top (dark low, light high).
const GEOMETRY = 65535, GEOMETRY_NAME = "geometry", GEOMETRY_RGB = [150, 150, 150];
function geometryShade(k) {  // the grey of a column whose top voxel (z index k) has no class
  const r = state.top.grid.resolution_m, low = Number($("z-min").value) || 0, high = Number($("z-max").value) || 2;
  const t = Math.min(1, Math.max(0, ((k + 0.5) * r - low) / Math.max(high - low, r)));
  const g = Math.round(70 + 150 * t);
  return [g, g, g];
}
function classColour(name) {
  if (name === GEOMETRY_NAME) return GEOMETRY_RGB;
  for (const [id, n] of Object.entries(state.names)) if (n === name) return state.colours[id] || UNKNOWN_RGB;
  return UNKNOWN_RGB;
}
const css = (rgb) => `rgb(${rgb[0]},${rgb[1]},${rgb[2]})`;

// ------------------------------------------------------------------ loading
async function loadMaps() {
  const list = await api("/v1/maps");
  const picker = $("map-picker");
  const ids = list.maps.map((m) => m.id);
  if (picker.options.length !== ids.length || ids.some((id, i) => picker.options[i].value !== id)) {
    picker.innerHTML = ids.map((id) => `<option value="${escape(id)}">${escape(id)}</option>`).join("");
  }
  const wanted = new URLSearchParams(location.search).get("map");
  if (!state.mapId && wanted && !ids.includes(wanted)) {  // say so; never show another map instead
    picker.value = "";
    state.top = null; draw();
    status(`no map '${wanted}' on this server` + (ids.length ? `; its maps: ${ids.join(", ")}` : "") +
      " (it will open when it exists)", true);
    return;
  }
  if (!state.mapId && ids.length) await selectMap(wanted || ids[0]);
  if (!ids.length) status("no maps yet: create one with POST /v1/maps");
}

async function selectMap(mapId) {
  state.mapId = mapId;
  state.hidden = new Set();
  const url = new URL(location.href);
  url.searchParams.set("map", mapId);  // a reload opens the same map
  history.replaceState(null, "", url);
  state.fitted = false;
  state.selected = null;
  $("map-picker").value = mapId;
  await refresh({ objects: true });
  listen();
}

let refreshing = null, again = false;
async function refresh(what = {}) {
  // One refresh at a time; changes that arrive meanwhile fold into one more.
  if (refreshing) { again = true; return refreshing; }
  refreshing = (async () => {
    try {
      const started = performance.now();
      const id = encodeURIComponent(state.mapId);
      // Hidden classes are left out by the server, so each column shows what lies below them.
      const z = `z_min_m=${$("z-min").value}&z_max_m=${$("z-max").value}&min_confidence=${$("min-confidence").value || 0}` +
        `&hide=${[...state.hidden].join(",")}`;
      const [top, info, labels, agents, health] = await Promise.all([
        api(`/v1/maps/${id}/topdown?${z}`), api(`/v1/maps/${id}`), api(`/v1/maps/${id}/labels`),
        api(`/v1/maps/${id}/agents`), api(`/v1/maps/${id}/health`)]);
      state.top = { grid: top.grid, labels: wireArray(top.labels), topK: wireArray(top.top_k), seq: top.seq };
      state.names = labels.labels;
      state.colours = labels.colours;
      state.counts = { ...info.per_class };
      const labelled = Object.values(info.per_class).reduce((a, b) => a + b, 0);
      if (info.voxels > labelled) state.counts[GEOMETRY_NAME] = info.voxels - labelled;
      state.agents = agents.agents;
      const wantObjects = what.objects || Date.now() - (state.objectsAt || 0) > 5000;  // objects are the costly query
      const layersOn = activeLayers().length > 0;
      await Promise.all([wantObjects ? loadObjects() : null, layersOn ? loadLayers() : (state.layers = null)]);
      paintImage();
      draw();
      legend(); agentList(); healthPanel(health);
      window.tcsmDashboard.seq = top.seq;
      window.tcsmDashboard.lastRenderMs = performance.now() - started;
      window.tcsmDashboard.renders += 1;
      status(`${state.mapId}: seq ${top.seq}, ${info.voxels.toLocaleString()} voxels`);
    } catch (error) {
      status(String(error.message || error), true);
    } finally {
      refreshing = null;
      if (again) { again = false; refresh(); }
    }
  })();
  return refreshing;
}

// The object list: by default what an agent considers an object (the page's data attributes carry
// tcsm.schemas.api's thresholds; the server leaves structure, wall, floor and ceiling, out unless
// asked); "every object" shows the whole inventory, structure included.
const PAGE = document.body.dataset;
const AGENT_VIEW = { minConfidence: Number(PAGE.minConfidence), minVoxels: Number(PAGE.minVoxels) };
async function loadObjects() {
  const all = $("all-objects").checked;
  const filter = all ? "?structure=true" : `?min_confidence=${AGENT_VIEW.minConfidence}&min_voxels=${AGENT_VIEW.minVoxels}`;
  const answer = await api(`/v1/maps/${encodeURIComponent(state.mapId)}/objects${filter}`);
  state.objects = answer.objects;
  state.objectsAt = Date.now();
  objectList();
}

function activeLayers() {
  return [...document.querySelectorAll("[data-layer]")].filter((b) => b.checked).map((b) => b.dataset.layer);
}
async function loadLayers() {
  const g = state.top.grid;
  if (!g.shape[0]) { state.layers = null; return; }
  const [x0, y0] = g.origin_W, r = g.resolution_m;
  const box = [x0 + r / 2, y0 + r / 2, x0 + (g.shape[0] - 0.5) * r, y0 + (g.shape[1] - 0.5) * r].join(",");
  const answer = await api(`/v1/maps/${encodeURIComponent(state.mapId)}/layers?box=${box}`);
  state.layers = { grid: answer.grid };
  for (const name of ["navigable", "obstacle", "wall", "frontier"]) state.layers[name] = wireArray(answer[name]);
}

// ------------------------------------------------------------------ drawing
const LAYER_RGBA = { navigable: [60, 200, 90, 90], obstacle: [230, 60, 60, 170], wall: [255, 255, 255, 200],
                     frontier: [255, 210, 0, 230] };

function paintImage() {  // the top-down labels (and the chosen layers) into an offscreen image, 1 px per column
  const { grid, labels } = state.top;
  const [nx, ny] = grid.shape;
  const canvas = state.image || (state.image = document.createElement("canvas"));
  canvas.width = Math.max(nx, 1); canvas.height = Math.max(ny, 1);
  if (!nx || !ny) return;
  const context = canvas.getContext("2d");
  const pixels = context.createImageData(nx, ny);
  const rgb = state.colours;
  const out = pixels.data, data = labels.data, topK = state.top.topK.data;
  for (let i = 0; i < nx; i++) {
    for (let j = 0; j < ny; j++) {
      const label = data[i * ny + j], k = topK[i * ny + j];
      if (k === TOP_K_NONE || state.hidden.has(label)) continue;
      const c = label === GEOMETRY ? geometryShade(k) : (rgb[label] || UNKNOWN_RGB);
      const p = ((ny - 1 - j) * nx + i) * 4;  // image rows run down, y runs up
      out[p] = c[0]; out[p + 1] = c[1]; out[p + 2] = c[2]; out[p + 3] = 255;
    }
  }
  if (state.layers) {
    const lg = state.layers.grid, r = grid.resolution_m;
    const di = Math.round((lg.origin_W[0] - grid.origin_W[0]) / r), dj = Math.round((lg.origin_W[1] - grid.origin_W[1]) / r);
    for (const name of activeLayers()) {
      const layer = state.layers[name], [lx, ly] = lg.shape, [cr, cg, cb, ca] = LAYER_RGBA[name], a = ca / 255;
      for (let i = 0; i < lx; i++) {
        for (let j = 0; j < ly; j++) {
          if (!layer.data[i * ly + j]) continue;
          const x = i + di, y = j + dj;
          if (x < 0 || y < 0 || x >= nx || y >= ny) continue;
          const p = ((ny - 1 - y) * nx + x) * 4;
          out[p] = out[p] * (1 - a) + cr * a; out[p + 1] = out[p + 1] * (1 - a) + cg * a;
          out[p + 2] = out[p + 2] * (1 - a) + cb * a; out[p + 3] = 255;
        }
      }
    }
  }
  context.putImageData(pixels, 0, 0);
}

function toScreen(x, y) {  // world metres to canvas pixels
  const g = state.top.grid, v = state.view;
  const px = (x - g.origin_W[0]) / g.resolution_m, py = g.shape[1] - (y - g.origin_W[1]) / g.resolution_m;
  return [v.x + px * v.scale, v.y + py * v.scale];
}

function fit() {
  const canvas = $("map-canvas"), g = state.top && state.top.grid;
  if (!g || !g.shape[0]) return;
  const scale = Math.min(canvas.width / g.shape[0], canvas.height / g.shape[1]) * 0.95;
  state.view = { scale, x: (canvas.width - g.shape[0] * scale) / 2, y: (canvas.height - g.shape[1] * scale) / 2 };
  state.fitted = true;
}

function draw() {
  const canvas = $("map-canvas");
  const ratio = window.devicePixelRatio || 1;
  const width = Math.round(canvas.clientWidth * ratio), height = Math.round(canvas.clientHeight * ratio);
  if (canvas.width !== width || canvas.height !== height) { canvas.width = width; canvas.height = height; }
  const context = canvas.getContext("2d");
  context.setTransform(1, 0, 0, 1, 0, 0);
  context.clearRect(0, 0, canvas.width, canvas.height);
  if (!state.top || !state.top.grid.shape[0]) return;
  if (!state.fitted) fit();
  const v = state.view, g = state.top.grid;
  context.imageSmoothingEnabled = false;
  context.drawImage(state.image, v.x, v.y, g.shape[0] * v.scale, g.shape[1] * v.scale);
  // Agents: trail, position, heading (the camera's optical axis is T_W_S's third column).
  for (const agent of state.agents) {
    const c = css(agent.colour);
    const ratio = window.devicePixelRatio || 1;
    if (agent.trail_W.length > 1) {  // a dark outline under the colour: readable over any class
      context.beginPath();
      agent.trail_W.forEach((p, k) => { const [sx, sy] = toScreen(p[0], p[1]); k ? context.lineTo(sx, sy) : context.moveTo(sx, sy); });
      context.lineJoin = "round"; context.lineCap = "round";
      context.strokeStyle = "#000"; context.lineWidth = 6 * ratio; context.stroke();
      context.strokeStyle = c; context.lineWidth = 3 * ratio; context.stroke();
    }
    if (!agent.T_W_S) continue;
    const T = agent.T_W_S, [sx, sy] = toScreen(T[0][3], T[1][3]);
    const heading = Math.atan2(T[1][2], T[0][2]);
    const hx = sx + 18 * ratio * Math.cos(heading), hy = sy - 18 * ratio * Math.sin(heading);
    context.beginPath(); context.moveTo(sx, sy); context.lineTo(hx, hy);
    context.strokeStyle = "#000"; context.lineWidth = 7 * ratio; context.stroke();
    context.strokeStyle = c; context.lineWidth = 4 * ratio; context.stroke();
    context.fillStyle = c; context.strokeStyle = "#000"; context.lineWidth = 2.5 * ratio;
    context.beginPath(); context.arc(sx, sy, 7 * ratio, 0, 2 * Math.PI); context.fill(); context.stroke();
  }
  scaleBar(context);
  const chosen = state.objects.find((o) => o.object_id === state.selected);
  if (chosen) {
    const [ax, ay] = toScreen(chosen.bbox_min_W[0], chosen.bbox_max_W[1]);
    const [bx, by] = toScreen(chosen.bbox_max_W[0], chosen.bbox_min_W[1]);
    context.strokeStyle = "#fc3"; context.lineWidth = 3;
    context.strokeRect(ax - 4, ay - 4, bx - ax + 8, by - ay + 8);
  }
}

function scaleBar(context) {  // a bar of 1, 2 or 5 x 10^k m, about a tenth of the canvas wide
  const canvas = $("map-canvas"), pxPerM = state.view.scale / state.top.grid.resolution_m;
  const wanted = canvas.width / 8 / pxPerM, power = 10 ** Math.floor(Math.log10(wanted));
  const metres = [1, 2, 5, 10].map((k) => k * power).find((m) => m >= wanted) || 10 * power;
  const length = metres * pxPerM, ratio = window.devicePixelRatio || 1, x = 12 * ratio, y = canvas.height - 14 * ratio;
  context.fillStyle = "rgba(14, 15, 18, 0.7)";
  context.fillRect(x - 6 * ratio, y - 18 * ratio, length + 12 * ratio, 26 * ratio);
  context.fillStyle = "#eee";
  context.fillRect(x, y, length, 3 * ratio);
  context.font = `${11 * ratio}px system-ui, sans-serif`;
  context.fillText(metres >= 1 ? `${metres} m` : `${Math.round(metres * 100)} cm`, x, y - 5 * ratio);
  window.tcsmDashboard.scaleBar = { metres, pixels: length };
}

function toWorld(sx, sy) {  // canvas pixels to world metres (the inverse of toScreen)
  const g = state.top.grid, v = state.view;
  const px = (sx - v.x) / v.scale, py = (sy - v.y) / v.scale;
  return [g.origin_W[0] + px * g.resolution_m, g.origin_W[1] + (g.shape[1] - py) * g.resolution_m];
}

let hoverTimer = null;
function hover(sx, sy) {  // the world coordinates under the cursor, and the column's top voxel
  if (!state.top || !state.top.grid.shape[0]) return;
  const [x, y] = toWorld(sx, sy), g = state.top.grid;
  $("cursor").textContent = `x ${x.toFixed(2)} m, y ${y.toFixed(2)} m`;
  const i = Math.floor((x - g.origin_W[0]) / g.resolution_m), j = Math.floor((y - g.origin_W[1]) / g.resolution_m);
  const inside = i >= 0 && j >= 0 && i < g.shape[0] && j < g.shape[1];
  const k = inside ? state.top.topK.data[i * g.shape[1] + j] : TOP_K_NONE;
  clearTimeout(hoverTimer);
  if (k === TOP_K_NONE) { $("column").textContent = "no voxel here"; window.tcsmDashboard.hover = null; return; }
  hoverTimer = setTimeout(async () => {  // one request per pause of the cursor, not per pixel moved
    const r = g.resolution_m, ci = Math.round(g.origin_W[0] / r) + i, cj = Math.round(g.origin_W[1] / r) + j;
    const at = [(ci + 0.5) * r, (cj + 0.5) * r, (k + 0.5) * r];
    try {
      const v = await api(`/v1/maps/${encodeURIComponent(state.mapId)}/voxel?x=${at[0]}&y=${at[1]}&z=${at[2]}`);
      const confidence = v.classes[String(v.label)] || 0;
      const ago = state.top.seq - v.last_seq;
      const name = v.label === GEOMETRY ? GEOMETRY_NAME : (v.label_name || v.label);
      $("column").textContent = `${name}, confidence ${confidence.toFixed(2)}, ` +
        `top at ${v.center_W[2].toFixed(2)} m, ${v.hits} hits, last seen seq ${v.last_seq} (${ago} obs ago)`;
      window.tcsmDashboard.hover = { index: v.index, label: name, confidence, z_m: v.center_W[2], hits: v.hits,
                                     last_seq: v.last_seq };
    } catch (error) { $("column").textContent = String(error.message || error); }
  }, 80);
}

// ------------------------------------------------------------------ panels
function escape(text) {
  return String(text).replace(/[&<>"']/g, (c) => ({ "&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;", "'": "&#39;" }[c]));
}

function idOf(name) {
  if (name === GEOMETRY_NAME) return GEOMETRY;
  for (const [id, n] of Object.entries(state.names)) if (n === name) return Number(id);
  return null;
}

function legend() {  // click: hide or show a class; shift-click: that class alone (again: all)
  const rows = Object.entries(state.counts).sort((a, b) => b[1] - a[1]);
  $("legend").innerHTML = rows.map(([name, n]) => `<li data-label="${escape(name)}" ` +
    `class="${state.hidden.has(idOf(name)) ? "hidden" : ""}" title="click: hide or show; shift-click: this class alone">` +
    `<span class="swatch" style="background:${css(classColour(name))}"></span>${escape(name)}` +
    `<span class="count">${n.toLocaleString()}</span></li>`).join("");
}

function toggleClass(name, solo) {
  const id = idOf(name), ids = Object.keys(state.counts).map(idOf).filter((k) => k !== null);
  if (id === null) return;
  if (solo) {
    const alone = ids.every((k) => k === id || state.hidden.has(k)) && !state.hidden.has(id);
    state.hidden = new Set(alone ? [] : ids.filter((k) => k !== id));
  } else if (state.hidden.has(id)) state.hidden.delete(id);
  else state.hidden.add(id);
  legend(); paintImage(); draw();  // gone at once; then the server's answer shows what lies below
  refresh();
}

// An agent is up while it holds a liveliness token or was seen within AGENT_DOWN_S; the list is
// redrawn every second, so "ago" advances and an agent that stopped turns down without any event.
const AGENT_DOWN_S = 10;
function agentList() {
  nearestSources();
  const now = Date.now() / 1000;
  $("agents").innerHTML = state.agents.map((a) => {
    const up = a.online || (a.last_seen_s && now - a.last_seen_s < AGENT_DOWN_S);
    const seen = a.last_seen_s ? `${Math.max(0, now - a.last_seen_s).toFixed(0)} s ago` : "never";
    return `<li data-agent="${escape(a.agent_id)}"><span class="swatch" style="background:${css(a.colour)}"></span>` +
      `${escape(a.agent_id)} <span class="${up ? "up" : "down"}">${up ? "up" : "down"}</span>` +
      `<span class="count">${a.observations} obs, ${seen}</span></li>`;
  }).join("");
}

function healthPanel(h) {
  const ms = (v) => (v == null ? "-" : `${v.toFixed(1)} ms`);
  const rows = [["seq", h.seq], ["voxels", h.voxels.toLocaleString()], ["blocks", h.blocks.toLocaleString()],
    ["observations", h.observations.toLocaleString()], ["obs / s", h.observations_per_s.toFixed(1)],
    ["ingest p50 / p90", `${ms(h.ingest_ms_p50)} / ${ms(h.ingest_ms_p90)}`],
    ["query p50 / p90", `${ms(h.query_ms_p50)} / ${ms(h.query_ms_p90)}`], ["queue depth", h.queue_depth],
    ["live updates", window.tcsmDashboard.updates]];
  $("health").innerHTML = rows.map(([k, v]) => `<dt>${k}</dt><dd data-health="${k}">${v}</dd>`).join("");
}

function objectList() {
  const query = $("object-search").value.trim().toLowerCase();
  const now = window.tcsmDashboard.seq;
  const name = (o) => o.label_name || String(o.label);
  const shown = state.objects.filter((o) => !query || name(o).toLowerCase().includes(query));
  $("object-count").textContent = `${shown.length}`;
  // Grouped by class, the classes with most objects first; a class's objects by size.
  const groups = new Map();
  for (const o of shown) (groups.get(name(o)) || groups.set(name(o), []).get(name(o))).push(o);
  const ordered = [...groups.entries()].sort((a, b) => b[1].length - a[1].length || a[0].localeCompare(b[0]));
  let listed = 0;
  $("objects").innerHTML = ordered.map(([label, objects]) => {
    const items = objects.sort((a, b) => b.voxels - a.voxels).slice(0, Math.max(0, 300 - listed)).map((o) => {
      const size = o.bbox_max_W.map((v, k) => (v - o.bbox_min_W[k]).toFixed(2)).join(" x ");
      const ago = now != null ? `${now - o.last_seen_seq} obs ago` : `seq ${o.last_seen_seq}`;
      return `<li data-object="${o.object_id}" class="${o.object_id === state.selected ? "selected" : ""}">` +
        `<b>${escape(label)}</b> #${o.object_id} conf ${o.max_confidence.toFixed(2)}` +
        `<div class="meta">${size} m, ${o.voxels} voxels, last seen ${ago}, by ${escape(o.agents.join(", ") || "-")}</div></li>`;
    });
    listed += items.length;
    return `<li class="group" data-group="${escape(label)}"><span class="swatch" ` +
      `style="background:${css(state.colours[objects[0].label] || UNKNOWN_RGB)}"></span>${escape(label)}` +
      `<span class="count">${objects.length}</span><ul>${items.join("")}</ul></li>`;
  }).join("");
}

function pick(sx, sy) {  // the object whose box from above holds the point (the smallest, when boxes nest)
  if (!state.top || !state.top.grid.shape[0]) return;
  const [x, y] = toWorld(sx, sy);
  const under = state.objects.filter((o) => o.bbox_min_W[0] <= x && x <= o.bbox_max_W[0] &&
    o.bbox_min_W[1] <= y && y <= o.bbox_max_W[1] && !state.hidden.has(o.label));
  const area = (o) => (o.bbox_max_W[0] - o.bbox_min_W[0]) * (o.bbox_max_W[1] - o.bbox_min_W[1]);
  under.sort((a, b) => area(a) - area(b));
  state.clicked = [x, y];
  window.tcsmDashboard.clicked = { x, y, object: under.length ? under[0].object_id : null };
  if (under.length) choose(under[0].object_id, { centre: false });
  else { state.selected = null; objectList(); draw(); }
}

// "Nearest X": the server's nearest query (the one agents ask), from a chosen agent's position or
// the point last clicked on the map; by the walk where the layers have one.
function nearestSources() {
  const select = $("nearest-from"), chosen = select.value;
  const options = [`<option value="click">the point clicked on the map</option>`].concat(state.agents
    .filter((a) => a.T_W_S || a.trail_W.length)
    .map((a) => `<option value="agent:${escape(a.agent_id)}">${escape(a.agent_id)}</option>`));
  if (select.innerHTML !== options.join("")) { select.innerHTML = options.join(""); select.value = chosen || "click"; }
  if (!select.value) select.value = "click";
  $("label-names").innerHTML = Object.values(state.names).map((n) => `<option value="${escape(n)}">`).join("");
}

async function findNearest() {
  const from = $("nearest-from").value, label = $("nearest-label").value.trim();
  let at = null;
  if (from === "click") at = state.clicked;
  else {
    const agent = state.agents.find((a) => `agent:${a.agent_id}` === from);
    if (agent && agent.T_W_S) at = [agent.T_W_S[0][3], agent.T_W_S[1][3]];
    else if (agent && agent.trail_W.length) at = agent.trail_W[agent.trail_W.length - 1].slice(0, 2);
  }
  if (!at) { $("nearest").innerHTML = `<li class="meta">click a point on the map first</li>`; return; }
  try {
    const answer = await api(`/v1/maps/${encodeURIComponent(state.mapId)}/nearest?label=${encodeURIComponent(label)}` +
      `&near=${at[0]},${at[1]}`);
    window.tcsmDashboard.nearest = answer;
    state.objects = mergeObjects(state.objects, answer.objects);
    $("nearest").innerHTML = answer.objects.length ? answer.objects.map((o) =>
      `<li data-object="${o.object_id}"><b>${escape(o.label_name || o.label)}</b> #${o.object_id} ` +
      `${o.distance_m.toFixed(1)} m ${o.distance_by === "path" ? "walk" : "straight line (no walk in the layers)"}` +
      `</li>`).join("") : `<li class="meta">no ${escape(label)} the map is sure of</li>`;
  } catch (error) { $("nearest").innerHTML = `<li class="meta">${escape(error.message || error)}</li>`; }
}

function mergeObjects(known, more) {  // the nearest answer's objects can be picked like the list's
  const ids = new Set(known.map((o) => o.object_id));
  return known.concat(more.filter((o) => !ids.has(o.object_id)));
}

function choose(objectId, { centre = true } = {}) {
  state.selected = objectId;
  const o = state.objects.find((x) => x.object_id === objectId);
  if (o && centre) {  // centre it
    const canvas = $("map-canvas"), [sx, sy] = toScreen(o.centroid_W[0], o.centroid_W[1]);
    state.view.x += canvas.width / 2 - sx; state.view.y += canvas.height / 2 - sy;
  }
  objectList();
  draw();
}

// ------------------------------------------------------------------ live: the map's event stream
async function listen() {
  if (state.stream) state.stream.abort();
  const controller = new AbortController(), mapId = state.mapId;
  state.stream = controller;
  while (!controller.signal.aborted && state.mapId === mapId) {
    try {
      const headers = state.token ? { Authorization: `Bearer ${state.token}` } : {};
      const response = await fetch(`/v1/maps/${encodeURIComponent(mapId)}/events`, { headers, signal: controller.signal });
      if (response.status === 404) { status(`map '${mapId}' is gone (deleted): pick another`, true); state.mapId = null; return; }
      if (response.status === 401 || response.status === 403) {  // a token expired or was refused
        $("token-form").hidden = false;
        status(`${response.status}: the server refuses this page's token: enter one above`, true);
        return;  // the token form's submit starts the stream again
      }
      if (response.ok && state.down) { state.down = false; refresh({ objects: true }); }  // the server is back
      if (!response.ok) throw new Error(`events: ${response.status}`);
      const reader = response.body.pipeThrough(new TextDecoderStream()).getReader();
      let buffer = "";
      for (;;) {
        const { value, done } = await reader.read();
        if (done) break;
        buffer += value;
        let end;
        while ((end = buffer.indexOf("\n\n")) >= 0) {
          const message = buffer.slice(0, end);
          buffer = buffer.slice(end + 2);
          if (message.startsWith("event: change")) {
            window.tcsmDashboard.updates += 1;
            refresh();
          }
        }
      }
    } catch (error) {
      if (controller.signal.aborted) return;
      state.down = true;
      status("the server does not answer (stopped or restarting?): reconnecting", true);
    }
    await new Promise((resolve) => setTimeout(resolve, 500));
  }
}

// ------------------------------------------------------------------ interaction
function wire() {
  $("map-picker").addEventListener("change", (e) => selectMap(e.target.value));
  $("token").value = state.token;
  $("token-form").addEventListener("submit", (e) => {
    e.preventDefault();
    state.token = $("token").value.trim();
    sessionStorage.setItem("tcsm-token", state.token);
    $("token-form").hidden = true;
    state.mapId = null;
    loadMaps().catch((error) => status(String(error.message || error), true));
  });
  for (const box of document.querySelectorAll("[data-layer]")) box.addEventListener("change", () => refresh());
  for (const input of [$("z-min"), $("z-max")]) input.addEventListener("change", () => refresh());
  $("fit").addEventListener("click", () => { fit(); draw(); });
  $("min-confidence").addEventListener("change", () => refresh());
  $("legend").addEventListener("click", (e) => {
    const item = e.target.closest("[data-label]");
    if (item) toggleClass(item.dataset.label, e.shiftKey);
  });
  for (const swatch of document.querySelectorAll("[data-swatch]")) {
    const [r, g, b] = LAYER_RGBA[swatch.dataset.swatch];
    swatch.style.background = css([r, g, b]);
  }
  $("object-search").addEventListener("input", objectList);
  $("all-objects").addEventListener("change", () => loadObjects().then(draw));
  $("nearest-form").addEventListener("submit", (e) => { e.preventDefault(); findNearest(); });
  $("nearest").addEventListener("click", (e) => {
    const item = e.target.closest("[data-object]");
    if (item) choose(Number(item.dataset.object));
  });
  $("objects").addEventListener("click", (e) => {
    const item = e.target.closest("[data-object]");
    if (item) choose(Number(item.dataset.object));
  });
  const canvas = $("map-canvas");
  let drag = null;
  let pressed = null;
  canvas.addEventListener("mousedown", (e) => { drag = [e.clientX, e.clientY]; pressed = [e.clientX, e.clientY]; });
  canvas.addEventListener("click", (e) => {  // a click, not the end of a drag: pick the object there
    if (!pressed || Math.hypot(e.clientX - pressed[0], e.clientY - pressed[1]) > 4) return;
    const ratio = window.devicePixelRatio || 1;
    pick(e.offsetX * ratio, e.offsetY * ratio);
  });
  window.addEventListener("mouseup", () => { drag = null; });
  canvas.addEventListener("mousemove", (e) => {
    if (drag) return;
    const ratio = window.devicePixelRatio || 1;
    hover(e.offsetX * ratio, e.offsetY * ratio);
  });
  window.addEventListener("mousemove", (e) => {
    if (!drag) return;
    const ratio = window.devicePixelRatio || 1;
    state.view.x += (e.clientX - drag[0]) * ratio; state.view.y += (e.clientY - drag[1]) * ratio;
    drag = [e.clientX, e.clientY];
    draw();
  });
  canvas.addEventListener("wheel", (e) => {
    e.preventDefault();
    const ratio = window.devicePixelRatio || 1, factor = e.deltaY < 0 ? 1.25 : 0.8;
    const mx = e.offsetX * ratio, my = e.offsetY * ratio, v = state.view;
    v.x = mx - (mx - v.x) * factor; v.y = my - (my - v.y) * factor; v.scale *= factor;
    draw();
  }, { passive: false });
  window.addEventListener("resize", draw);
  setInterval(() => loadMaps().catch(() => {}), 5000);  // new maps appear in the picker
  setInterval(agentList, 1000);
}

wire();
loadMaps().catch((error) => status(String(error.message || error), true));
