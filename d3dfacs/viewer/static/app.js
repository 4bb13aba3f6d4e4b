// d3dfacs view: catalogue, sequence player, registered mesh, model explorer.
"use strict";

const FPS = 60;  // D3DFACS capture rate
const STAGE_COLOURS = {lk: [255, 0, 255], lk_tps: [0, 255, 255], aam_tps: [255, 255, 0],
                       aam_flow: [255, 128, 0], aam_dense: [160, 64, 255],
                       groundtruth: [0, 255, 0]};
const $ = id => document.getElementById(id);
const state = {seq: null, frame: 0, playing: false, textures: new Map(), landmarks: {},
               shown: new Set(), mesh: null, meshFaces: null, model: null};
window.viewer = state;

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
  Object.assign(state, {seq, frame: 0, textures: new Map(), landmarks: {}, shown: new Set()});
  for (const tr of $("catalogue").tBodies[0].rows) tr.classList.toggle("selected", tr.dataset.id === id);
  $("seq-title").textContent = `${seq.id}  (${seq.combo}, ${seq.frames.length} frames)`;
  for (const name of ["texture", "overlay", "heatmap"]) {
    $(name).width = seq.cols; $(name).height = seq.rows;
  }
  $("frame").max = String(seq.frames.length - 1);
  $("frame").value = "0";
  const toggles = $("landmark-toggles");
  toggles.replaceChildren("landmarks: ");
  for (const stage of seq.landmarks) {
    const colour = STAGE_COLOURS[stage] || [255, 255, 255];
    const box = document.createElement("input");
    Object.assign(box, {type: "checkbox", className: "lm"});
    box.dataset.stage = stage;
    box.addEventListener("change", e => toggleLandmarks(stage, e.target.checked));
    const swatch = element("span", "");
    swatch.className = "swatch";
    swatch.style.background = `rgb(${colour})`;
    const label = document.createElement("label");
    label.append(box, swatch, stage);  // text nodes: a stage name is never markup
    toggles.appendChild(label);
  }
  fillSelect($("heat-stage"), seq.dense);
  fillSelect($("mesh-stage"), seq.meshes);
  state.mesh = null;
  await showFrame(0);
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

async function texture(index) {
  if (!state.textures.has(index)) {
    state.textures.set(index, getBytes("/api/texture?" + q({id: state.seq.id, frame: index}))
      .then(([buffer]) => {
        const rgb = new Uint8Array(buffer), n = state.seq.rows * state.seq.cols;
        const image = new ImageData(state.seq.cols, state.seq.rows);
        for (let i = 0; i < n; i++) {
          image.data[4 * i] = rgb[3 * i]; image.data[4 * i + 1] = rgb[3 * i + 1];
          image.data[4 * i + 2] = rgb[3 * i + 2]; image.data[4 * i + 3] = 255;
        }
        return image;
      }));
  }
  return state.textures.get(index);
}

async function showFrame(index) {
  const seq = state.seq;
  state.frame = index;
  $("frame").value = String(index);
  $("frame-label").textContent = `frame ${seq.frames[index]}  t = ${(index / FPS).toFixed(3)} s`;
  const image = await texture(index);
  if (state.frame !== index) return;
  $("texture").getContext("2d").putImageData(image, 0, 0);
  $("texture").dataset.frame = String(index);
  drawOverlay();
  if (!state.playing) { drawMesh(); drawHeatmap(); }
  for (let k = 1; k <= 4 && index + k < seq.frames.length; k++) texture(index + k);
}

async function toggleLandmarks(stage, on) {
  if (on && !state.landmarks[stage]) {
    state.landmarks[stage] = (await getJSON("/api/landmarks?" + q({id: state.seq.id, stage}))).points;
  }
  on ? state.shown.add(stage) : state.shown.delete(stage);
  drawOverlay();
}

function drawOverlay() {
  const canvas = $("overlay"), context = canvas.getContext("2d");
  context.clearRect(0, 0, canvas.width, canvas.height);
  for (const stage of state.shown) {
    const points = (state.landmarks[stage] || [])[state.frame];
    if (!points) continue;
    context.fillStyle = `rgb(${STAGE_COLOURS[stage] || [255, 255, 255]})`;
    for (const [x, y] of points) context.fillRect(Math.round(x) - 2, Math.round(y) - 2, 5, 5);
  }
  canvas.dataset.shown = [...state.shown].sort().join(",");
  canvas.dataset.frame = String(state.frame);
}

async function drawHeatmap() {
  const stage = $("heat-stage").value, canvas = $("heatmap");
  if (!stage) { canvas.getContext("2d").clearRect(0, 0, canvas.width, canvas.height); return; }
  const index = state.frame;
  const [buffer, headers] = await getBytes("/api/heatmap?" + q({id: state.seq.id, stage, frame: index}));
  if (index !== state.frame) return;
  const error = new Float32Array(buffer), top = Number(headers.get("X-Max-mm")) || 1;
  const image = new ImageData(canvas.width, canvas.height);
  for (let i = 0; i < error.length; i++) {
    const e = error[i], t = Math.min(1, e / top);
    const rgb = Number.isFinite(e) ? [255 * Math.min(1, 2 * t), 255 * (1 - Math.abs(2 * t - 1)), 255 * Math.max(0, 1 - 2 * t)] : [40, 40, 40];
    image.data.set([rgb[0], rgb[1], rgb[2], 255], 4 * i);
  }
  canvas.getContext("2d").putImageData(image, 0, 0);
  $("heat-max").textContent = `0 (blue) .. ${top.toFixed(2)} mm (red)`;
  canvas.dataset.frame = String(index);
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
  } else if (state.seq) { drawMesh(); drawHeatmap(); }
}

// -- 3D -------------------------------------------------------------------------------
let meshView = null, modelView = null;
async function drawMesh() {
  const stage = $("mesh-stage").value;
  if (!stage || !state.seq) return;
  const index = state.frame;
  const mesh = await getJSON("/api/mesh?" + q({id: state.seq.id, stage, frame: index}));
  if (index !== state.frame) return;
  meshView = meshView || new MeshView($("mesh3d"));
  const key = state.seq.id + stage;
  if (state.mesh !== key) { meshView.setMesh(mesh.vertices, mesh.faces, mesh.colours); state.mesh = key; }
  else { meshView.setColours(mesh.colours, mesh.vertices.length / 3); meshView.setVertices(mesh.vertices, false); }
  $("mesh3d").dataset.frame = String(index);
}

async function loadModels() {
  const names = await getJSON("/api/models");
  fillSelect($("model-name"), names);
  if (names.length) await openModel(names[0]);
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
  await synthesise(true);
}

async function synthesise(first) {
  const info = state.model, facs = $("au-synth").value.trim();
  const b = [...document.querySelectorAll(".mode")].map(s => s.value).join(",");
  try {
    const mesh = await getJSON("/api/model_mesh?" + q(facs ? {name: info.name, facs} : {name: info.name, b}));
    modelView = modelView || new MeshView($("model3d"));
    if (first === true) modelView.setMesh(mesh.vertices, info.faces, info.colours);
    else modelView.setVertices(mesh.vertices, false);
    $("model3d").dataset.query = facs || b;
    $("model-status").textContent = facs ? `synthesised ${facs}` : `b = (${b}) sd`;
  } catch (error) { $("model-status").textContent = error.message; }
}

// -- wiring ------------------------------------------------------------------------------
$("query").addEventListener("submit", e => { e.preventDefault(); loadCatalogue(); });
$("aus").addEventListener("input", () => loadCatalogue());
$("play").addEventListener("click", () => setPlaying(!state.playing));
$("frame").addEventListener("input", e => { setPlaying(false); showFrame(Number(e.target.value)); });
$("heat-stage").addEventListener("change", drawHeatmap);
$("mesh-stage").addEventListener("change", () => { state.mesh = null; drawMesh(); });
$("model-name").addEventListener("change", e => openModel(e.target.value));
$("synth-form").addEventListener("submit", e => { e.preventDefault(); synthesise(); });
loadCatalogue();
loadModels().catch(error => { $("model-status").textContent = error.message; });
