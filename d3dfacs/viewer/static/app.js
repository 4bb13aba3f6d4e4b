// d3dfacs view: catalogue, sequence player, registered mesh, model explorer.
"use strict";

const FPS = 60;  // D3DFACS capture rate
const DEFAULT_MODEL = "default";  // d3dfacs.names.DEFAULT_MODEL: Step 6's model
const STAGE_COLOURS = {lk: [255, 0, 255], lk_tps: [0, 255, 255], aam_tps: [255, 255, 0],
                       aam_flow: [255, 128, 0], aam_dense: [160, 64, 255],
                       groundtruth: [0, 255, 0]};
// Landmark squares (px): ground truth is drawn first and smaller, so that a
// method's square on top of it stays visible and the ground truth shows round it.
const GROUNDTRUTH_SIZE = 3, METHOD_SIZE = 5;
const MISSING_RGB = [40, 40, 40];  // heat map pixels with no defined error
const PREFETCH_CONCURRENCY = 4;
const $ = id => document.getElementById(id);
const state = {seq: null, frame: 0, playing: false, cache: new Map(), landmarks: {},
               shown: [], mesh: null, model: null, scaleMm: 5};
window.viewer = state;
// Every request the page makes is counted by the Performance API (the tests
// read it to see that a cached frame is not fetched again).
performance.setResourceTimingBufferSize(100000);

async function getJSON(url) {
  const response = await fetch(url);
  const body = await response.json();
  if (!response.ok) throw new Error(body.error || response.statusText);
  return body;
}
async function getBytes(url) {
  const response = await fetch(url);
  if (!response.ok) throw new Error((await response.json()).error);
  return [await response.arrayBuffer(), response.headers];
}
const q = params => new URLSearchParams(params).toString();

// One promise per URL for the open sequence: each frame's texture, heat maps
// and mesh are fetched once, prefetched when the sequence opens.
function cached(url, load) {
  if (!state.cache.has(url)) {
    const promise = load(url);
    promise.catch(() => state.cache.delete(url));  // a failed fetch may be retried
    state.cache.set(url, promise);
  }
  return state.cache.get(url);
}

// -- catalogue ------------------------------------------------------------------
async function loadCatalogue() {
  const table = $("catalogue");
  $("query-error").textContent = "";
  const ticket = state.catalogueTicket = (state.catalogueTicket || 0) + 1;
  try {
    const data = await getJSON("/api/catalogue?" + q({aus: $("aus").value, mode: $("mode").value,
                                                      subject: $("subject").value}));
    if (ticket !== state.catalogueTicket) return;  // a newer query is on its way
    const head = document.createElement("tr");
    for (const c of data.columns) head.appendChild(element("th", c));
    table.tHead.replaceChildren(head);
    const body = table.tBodies[0];
    body.replaceChildren();
    for (const row of data.rows) {
      const tr = body.insertRow();
      tr.dataset.id = row[0];
      for (const value of row) tr.insertCell().textContent = value;
      tr.addEventListener("click", () => openSequence(row[0]));
    }
    table.dataset.count = String(data.rows.length);
  } catch (error) {
    if (ticket !== state.catalogueTicket) return;
    $("query-error").textContent = error.message;
    table.dataset.count = "error";
  }
}

// -- the player -------------------------------------------------------------------
async function openSequence(id) {
  const seq = await getJSON("/api/sequence?" + q({id}));
  Object.assign(state, {seq, frame: 0, cache: new Map(), landmarks: {}, shown: [], mesh: null});
  for (const tr of $("catalogue").tBodies[0].rows) tr.classList.toggle("selected", tr.dataset.id === id);
  $("seq-title").textContent = `${seq.id}  (${seq.combo}, ${seq.frames.length} frames)`;
  for (const name of ["texture", "overlay"]) { $(name).width = seq.cols; $(name).height = seq.rows; }
  $("frame").max = String(seq.frames.length - 1);
  $("frame").value = "0";
  const toggles = $("landmark-toggles");
  toggles.replaceChildren("landmarks: ");
  for (const stage of seq.landmarks) {
    toggles.appendChild(toggle("lm", stage, STAGE_COLOURS[stage] || [255, 255, 255],
                               on => toggleLandmarks(stage, on)));
  }
  const all = element("button", "all");
  all.type = "button"; all.id = "lm-all";
  all.addEventListener("click", showAllLandmarks);
  toggles.appendChild(all);
  const heat = $("heat-toggles");
  heat.replaceChildren();
  for (const stage of seq.dense) heat.appendChild(toggle("hm", stage, null, () => heatChanged()));
  // Two methods side by side on one scale from the start: the comparison the page is for.
  for (const box of [...heat.querySelectorAll("input.hm")].slice(0, 2)) box.checked = true;
  fillSelect($("mesh-stage"), seq.meshes);
  $("heatmaps").replaceChildren();  // the last sequence's canvases, of its size
  heatChanged(false);
  await showFrame(0);
  prefetch();
}

// A checkbox with a colour swatch and the stage name as text.
function toggle(kind, stage, colour, onChange) {
  const box = document.createElement("input");
  Object.assign(box, {type: "checkbox", className: kind});
  box.dataset.stage = stage;
  box.addEventListener("change", e => onChange(e.target.checked));
  const label = document.createElement("label");
  if (colour) {
    const swatch = element("span", "");
    swatch.className = "swatch";
    swatch.style.background = `rgb(${colour})`;
    label.append(box, swatch, stage);  // text nodes: a stage name is never markup
  } else label.append(box, stage);
  return label;
}

function fillSelect(select, values) {
  select.replaceChildren(...values.map(v => element("option", v)));
}

// Data (names, steps, catalogue values) only ever reaches the page as text:
// never through innerHTML (issue 26: a model named <img onerror=...> ran script).
function element(tag, text) {
  const node = document.createElement(tag);
  node.textContent = String(text);
  return node;
}

function textureAt(index) {
  const seq = state.seq;
  return cached("/api/texture?" + q({id: seq.id, frame: index}), url => getBytes(url).then(([buffer]) => {
    const rgb = new Uint8Array(buffer), n = seq.rows * seq.cols;
    const image = new ImageData(seq.cols, seq.rows);
    for (let i = 0; i < n; i++) {
      image.data[4 * i] = rgb[3 * i]; image.data[4 * i + 1] = rgb[3 * i + 1];
      image.data[4 * i + 2] = rgb[3 * i + 2]; image.data[4 * i + 3] = 255;
    }
    return image;
  }));
}

function heatmapAt(stage, index) {
  return cached("/api/heatmap?" + q({id: state.seq.id, stage, frame: index}),
                url => getBytes(url).then(([buffer]) => new Float32Array(buffer)));
}

function meshAt(stage, index) {
  return cached("/api/mesh?" + q({id: state.seq.id, stage, frame: index}), getJSON);
}

const heatStages = () => [...document.querySelectorAll("input.hm:checked")].map(b => b.dataset.stage);

// Everything each frame shows, fetched ahead (a few requests at a time, the
// current frame's first); the player's data-prefetched says when all is in.
async function prefetch() {
  const seq = state.seq, stage = $("mesh-stage").value, jobs = [];
  const ticket = state.prefetchTicket = (state.prefetchTicket || 0) + 1;
  $("player").dataset.prefetched = "no";
  for (let i = 0; i < seq.frames.length; i++) {
    jobs.push(() => textureAt(i));
    for (const s of heatStages()) jobs.push(() => heatmapAt(s, i));
    if (stage) jobs.push(() => meshAt(stage, i));
  }
  const worker = async () => {
    while (jobs.length && state.seq === seq) await jobs.shift()().catch(() => null);
  };
  await Promise.all(Array.from({length: PREFETCH_CONCURRENCY}, worker));
  if (ticket === state.prefetchTicket) $("player").dataset.prefetched = "yes";
}
state.prefetch = prefetch;

// Show frame ``index`` on every canvas once its data is in; resolves when drawn.
async function showFrame(index) {
  const seq = state.seq;
  state.frame = index;
  $("frame").value = String(index);
  $("frame-label").textContent = `frame ${seq.frames[index]}  t = ${(index / FPS).toFixed(3)} s`;
  const stages = heatStages(), meshStage = $("mesh-stage").value;
  const [image, maps, mesh] = await Promise.all([
    textureAt(index), Promise.all(stages.map(s => heatmapAt(s, index).catch(() => null))),
    meshStage ? meshAt(meshStage, index).catch(() => null) : null]);
  if (state.frame !== index || state.seq !== seq) return;
  $("texture").getContext("2d").putImageData(image, 0, 0);
  $("texture").dataset.frame = String(index);
  drawOverlay();
  stages.forEach((stage, k) => maps[k] && drawHeatmap(stage, maps[k], index));
  if (mesh) drawMesh(meshStage, mesh, index);
}
state.showFrame = showFrame;

async function toggleLandmarks(stage, on) {
  if (on && !state.landmarks[stage]) {
    state.landmarks[stage] = (await getJSON("/api/landmarks?" + q({id: state.seq.id, stage}))).points;
  }
  state.shown = state.shown.filter(s => s !== stage);
  if (on) state.shown.push(stage);
  drawOverlay();
}

async function showAllLandmarks() {
  const boxes = [...document.querySelectorAll("input.lm")];
  for (const box of boxes) box.checked = true;
  await Promise.all(boxes.map(box => toggleLandmarks(box.dataset.stage, true)));
}

function drawOverlay() {
  const canvas = $("overlay"), context = canvas.getContext("2d");
  context.clearRect(0, 0, canvas.width, canvas.height);
  // Ground truth first (and smaller): the methods drawn after it stay visible.
  const order = [...state.shown].sort((a, b) => (b === "groundtruth") - (a === "groundtruth"));
  for (const stage of order) {
    const points = (state.landmarks[stage] || [])[state.frame];
    if (!points) continue;
    const size = stage === "groundtruth" ? GROUNDTRUTH_SIZE : METHOD_SIZE, half = (size - 1) / 2;
    context.fillStyle = `rgb(${STAGE_COLOURS[stage] || [255, 255, 255]})`;
    for (const [x, y] of points) context.fillRect(Math.round(x) - half, Math.round(y) - half, size, size);
  }
  canvas.dataset.shown = [...state.shown].sort().join(",");
  canvas.dataset.order = order.join(",");
  canvas.dataset.frame = String(state.frame);
}

// -- the dense error on one fixed mm scale -------------------------------------------
// The colour map (documented in d3dfacs/viewer/__init__.py): t = clamp(e / scale, 0, 1),
// rgb = 255 * (min(1, 2t), 1 - |2t - 1|, max(0, 1 - 2t)): blue 0 mm, green scale/2,
// red at and above the scale; grey where the error is undefined (NaN).
function colourOf(e, scale) {
  if (!Number.isFinite(e)) return MISSING_RGB;
  const t = Math.min(1, Math.max(0, e / scale));
  return [255 * Math.min(1, 2 * t), 255 * (1 - Math.abs(2 * t - 1)), 255 * Math.max(0, 1 - 2 * t)];
}

function heatCanvas(stage) {
  return [...document.querySelectorAll("#heatmaps canvas.heatmap")].find(c => c.dataset.stage === stage);
}

// The checked methods' canvases (one each, in the list's order), redrawn.
function heatChanged(redraw = true) {
  const box = $("heatmaps"), seq = state.seq;
  const figures = heatStages().map(stage => {
    const canvas = heatCanvas(stage) || document.createElement("canvas");
    if (!canvas.dataset.stage) {
      Object.assign(canvas, {className: "heatmap", width: seq.cols, height: seq.rows});
      canvas.dataset.stage = stage;
    }
    const figure = document.createElement("figure");
    figure.append(canvas, element("figcaption", stage));
    return figure;
  });
  box.replaceChildren(...figures);
  if (redraw) { showFrame(state.frame); prefetch(); }
}

function drawHeatmap(stage, error, index) {
  const canvas = heatCanvas(stage);
  if (!canvas) return;
  const image = new ImageData(canvas.width, canvas.height), scale = state.scaleMm;
  for (let i = 0; i < error.length; i++) {
    const rgb = colourOf(error[i], scale);
    image.data[4 * i] = rgb[0]; image.data[4 * i + 1] = rgb[1];
    image.data[4 * i + 2] = rgb[2]; image.data[4 * i + 3] = 255;
  }
  canvas.getContext("2d").putImageData(image, 0, 0);
  canvas.dataset.frame = String(index);
  canvas.dataset.scale = String(scale);
}

const LEGEND_TICKS = 5;
// The legend: the colour map from 0 to the scale, left to right, and its numbers (mm).
function drawLegend() {
  const canvas = $("legend"), context = canvas.getContext("2d"), scale = state.scaleMm;
  const image = context.createImageData(canvas.width, canvas.height);
  for (let x = 0; x < canvas.width; x++) {
    const rgb = colourOf(scale * x / (canvas.width - 1), scale);
    for (let y = 0; y < canvas.height; y++) image.data.set([rgb[0], rgb[1], rgb[2], 255], 4 * (y * canvas.width + x));
  }
  context.putImageData(image, 0, 0);
  const ticks = [];
  for (let k = 0; k < LEGEND_TICKS; k++) {
    const value = scale * k / (LEGEND_TICKS - 1);
    const tick = element("span", k === LEGEND_TICKS - 1 ? `≥ ${+value.toFixed(3)} mm` : +value.toFixed(3));
    tick.dataset.mm = String(value);
    ticks.push(tick);
  }
  $("legend-ticks").replaceChildren(...ticks);
  canvas.dataset.scale = String(scale);
}

function setScale() {
  const value = Number($("heat-scale").value);
  if (!(value > 0) || !Number.isFinite(value)) {
    $("heat-scale-error").textContent = "the scale is a positive number of mm";
    return;
  }
  $("heat-scale-error").textContent = "";
  state.scaleMm = value;
  drawLegend();
  if (state.seq) showFrame(state.frame);
}

function tick(time) {
  if (!state.playing) return;
  const elapsed = (time - state.playStart) / 1000;
  const index = (state.playFrom + Math.floor(elapsed * FPS)) % state.seq.frames.length;
  if (index !== state.frame) showFrame(index);
  requestAnimationFrame(tick);
}

function setPlaying(on) {
  state.playing = on && !!state.seq;
  $("play").textContent = state.playing ? "pause" : "play";
  if (state.playing) {
    state.playStart = performance.now(); state.playFrom = state.frame;
    requestAnimationFrame(tick);
  }
}

// -- 3D -------------------------------------------------------------------------------
let meshView = null, modelView = null;
function drawMesh(stage, mesh, index) {
  meshView = meshView || new MeshView($("mesh3d"));
  const key = state.seq.id + stage;
  if (state.mesh !== key) { meshView.setMesh(mesh.vertices, mesh.faces, mesh.colours); state.mesh = key; }
  else { meshView.setColours(mesh.colours, mesh.vertices.length / 3); meshView.setVertices(mesh.vertices, false); }
  $("mesh3d").dataset.frame = String(index);
  $("mesh3d").dataset.stage = stage;
}

async function loadModels() {
  const names = await getJSON("/api/models");
  fillSelect($("model-name"), names);
  if (!names.length) return;
  const first = names.includes(DEFAULT_MODEL) ? DEFAULT_MODEL : names[0];
  $("model-name").value = first;
  await openModel(first);
}

async function openModel(name) {
  const info = await getJSON("/api/model?" + q({name}));
  state.model = info;
  const sliders = $("mode-sliders");
  sliders.replaceChildren();
  for (let k = 0; k < info.modes; k++) {
    const slider = document.createElement("input");
    Object.assign(slider, {type: "range", className: "mode", min: "-3", max: "3", step: "0.1",
                           value: "0"});
    slider.addEventListener("input", () => { $("au-synth").value = ""; synthesise(); });
    const label = document.createElement("label");
    label.append(`mode ${k + 1} `, slider, " ");
    sliders.appendChild(label);
  }
  $("model-status").textContent = info.has_au_basis ? `AUs: ${info.au_codes.join(", ")}` : "no AU basis";
  // The texture model's mean UV image, mapped through the model's uv_grid.
  info.image = null;
  if (info.texture) {
    const [buffer] = await getBytes("/api/model_texture?" + q({name}));
    const [rows, cols] = info.texture, rgb = new Uint8Array(buffer);
    info.image = new ImageData(cols, rows);
    for (let i = 0; i < rows * cols; i++) {
      info.image.data.set([rgb[3 * i], rgb[3 * i + 1], rgb[3 * i + 2], 255], 4 * i);
    }
  }
  await synthesise(true);
}

async function synthesise(first) {
  const info = state.model, facs = $("au-synth").value.trim();
  const b = [...document.querySelectorAll(".mode")].map(s => s.value).join(",");
  try {
    const mesh = await getJSON("/api/model_mesh?" + q(facs ? {name: info.name, facs} : {name: info.name, b}));
    modelView = modelView || new MeshView($("model3d"));
    if (first === true) {
      modelView.setTexture(info.image, info.uv);
      modelView.setMesh(mesh.vertices, info.faces, info.colours);
    } else modelView.setVertices(mesh.vertices, false);
    $("model3d").dataset.query = facs || b;
    $("model3d").dataset.model = info.name;
    $("model3d").dataset.textured = String(!!info.image);
    $("model-status").textContent = facs ? `synthesised ${facs}` : `b = (${b}) sd`;
  } catch (error) { $("model-status").textContent = error.message; }
}

// -- wiring ------------------------------------------------------------------------------
$("query").addEventListener("submit", e => { e.preventDefault(); loadCatalogue(); });
$("aus").addEventListener("input", () => loadCatalogue());
$("play").addEventListener("click", () => setPlaying(!state.playing));
$("frame").addEventListener("input", e => { setPlaying(false); showFrame(Number(e.target.value)); });
$("heat-scale").addEventListener("change", setScale);
$("mesh-stage").addEventListener("change", () => { state.mesh = null; showFrame(state.frame); prefetch(); });
$("model-name").addEventListener("change", e => openModel(e.target.value));
$("synth-form").addEventListener("submit", e => { e.preventDefault(); synthesise(); });
$("heat-scale").value = String(state.scaleMm);
drawLegend();
loadCatalogue();
loadModels().catch(error => { $("model-status").textContent = error.message; });
