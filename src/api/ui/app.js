// The page: inputs -> POST /jobs, progress and previews from the job's event stream, the result's
// renderings, maps, files and ZIP, and the output relit in the page (render.js). Every call sends
// the API key when one is typed in, so files are fetched (not linked) and shown as blob: URLs,
// and the event stream is read with fetch, since EventSource cannot send headers.
"use strict";

const $ = (id) => document.getElementById(id);
const state = {
  defaults: null,
  files: { albedo: null, normal: null, roughness: null, specular: null, material_mask: null },
  targets: [],
  targetMasks: [],
  job: null,
  stream: null,
  blobs: [],
  relight: null,
  specEdited: false,
};

// ------------------------------------------------------------------------------------------
// API calls

function authHeaders() {
  const key = $("api-key").value.trim();
  return key ? { Authorization: `Bearer ${key}` } : {};
}

class ApiError extends Error {
  constructor(status, body) {
    super(body && body.message ? body.message : `HTTP ${status}`);
    this.status = status;
    this.body = body;
  }
}

async function api(path, opts = {}) {
  const resp = await fetch(path, { ...opts, headers: { ...authHeaders(), ...(opts.headers || {}) } });
  if (!resp.ok) {
    let body = null;
    try { body = await resp.json(); } catch (_) { /* not JSON */ }
    throw new ApiError(resp.status, body);
  }
  return resp;
}

const apiJson = async (path, opts) => (await api(path, opts)).json();

// A file of the API as a blob: URL (revoked when the next job is shown).
async function blobUrl(path) {
  const url = URL.createObjectURL(await (await api(path)).blob());
  state.blobs.push(url);
  return url;
}

function say(text, kind = "") {
  const m = $("message");
  m.textContent = text;
  m.className = `message ${kind}`;
}

function explain(e) {
  if (e instanceof ApiError) {
    if (e.status === 401) return `${e.message} (type the key at the top right)`;
    const field = e.body && e.body.field ? ` [${e.body.field}]` : "";
    const code = e.body && e.body.code ? `${e.body.code}: ` : "";
    return `${code}${e.message}${field}`;
  }
  return String(e && e.message ? e.message : e);
}

// ------------------------------------------------------------------------------------------
// Server status and defaults

async function loadServer() {
  const status = $("server-status");
  try {
    const models = await apiJson("/models");
    const m = models.models[0];
    state.defaults = m.defaults;
    const ready = await fetch("/ready", { headers: authHeaders() }).then((r) => r.json());
    const res = m.refine_resolution && m.defaults.refine_by_default ? m.refine_resolution : m.resolution;
    status.textContent = `${m.name || "bundle"} · works at ${res} px · ${ready.ready ? "ready" : ready.reason}`;
    status.className = `status ${ready.ready ? "ok" : "warn"}`;
    showPlaceholders();
    refreshSpec();
    loadJobs();
  } catch (e) {
    status.textContent = e.status === 401 ? "needs an API key" : `unreachable: ${explain(e)}`;
    status.className = "status bad";
  }
}

function showPlaceholders() {
  const d = state.defaults;
  if (!d) return;
  const prior = $("opt-prior").value || d.prior;
  $("opt-prior").options[0].textContent = `bundle default (${d.prior})`;
  $("opt-loss").options[0].textContent = `bundle default (${d.loss})`;
  $("opt-light").options[0].textContent = `bundle default (${d.light})`;
  $("opt-refine").options[0].textContent = `bundle default (${d.refine_by_default ? "on" : "off"})`;
  $("opt-transfer-iterations").placeholder = prior === "pixel" ? d.pixel.iterations : d.transfer.iterations;
  $("opt-projection-iterations").placeholder = d.projection.iterations;
  $("opt-projection-iterations").disabled = prior === "pixel";
  $("opt-refine-iterations").placeholder = d.refine.iterations;
  $("opt-preview-every").placeholder = d.preview_every;
}

// ------------------------------------------------------------------------------------------
// Inputs

function guessSlot(name) {
  const n = name.toLowerCase();
  let m = n.match(/target_?mask_?(\d*)/);
  if (m) return { slot: "target_mask", index: m[1] === "" ? null : Number(m[1]) };
  if (/(mat(erial)?_?mask|labels?)/.test(n)) return { slot: "material_mask" };
  if (/(albedo|diffuse|base_?colou?r|basecolor|colou?r)/.test(n)) return { slot: "albedo" };
  if (/(normal|nrm|norm)/.test(n)) return { slot: "normal" };
  if (/rough/.test(n)) return { slot: "roughness" };
  if (/spec/.test(n)) return { slot: "specular" };
  return { slot: "target" };
}

function addFiles(list) {
  const files = Array.from(list).sort((a, b) => a.name.localeCompare(b.name));
  for (const f of files) {
    const g = guessSlot(f.name);
    if (g.slot === "target") state.targets.push(f);
    else if (g.slot === "target_mask") {
      if (g.index === null) state.targetMasks.push(f);
      else state.targetMasks[g.index] = f;
    } else state.files[g.slot] = f;
  }
  showInputs();
}

function thumb(img, file) {
  if (img.dataset.url) URL.revokeObjectURL(img.dataset.url);
  if (file) {
    img.dataset.url = URL.createObjectURL(file);
    img.src = img.dataset.url;
  } else {
    delete img.dataset.url;
    img.removeAttribute("src");
  }
}

function showList(box, files, onRemove, prefix) {
  box.replaceChildren();
  files.forEach((f, i) => {
    const item = document.createElement("div");
    item.className = "thumb";
    const img = document.createElement("img");
    img.alt = "";
    if (f) thumb(img, f);
    const cap = document.createElement("em");
    cap.textContent = f ? `${prefix}${i}: ${f.name}` : `${prefix}${i}: —`;
    const x = document.createElement("button");
    x.type = "button";
    x.className = "clear";
    x.textContent = "×";
    x.title = "remove";
    x.addEventListener("click", () => onRemove(i));
    item.append(img, cap, x);
    box.append(item);
  });
}

function showInputs() {
  for (const slot of document.querySelectorAll(".slot")) {
    const f = state.files[slot.dataset.slot];
    thumb(slot.querySelector("img"), f);
    slot.querySelector("em").textContent = f ? f.name : "none";
    slot.classList.toggle("filled", !!f);
  }
  showList($("targets"), state.targets, (i) => { state.targets.splice(i, 1); showInputs(); }, "target");
  showList($("target-masks"), state.targetMasks, (i) => { state.targetMasks.splice(i, 1); showInputs(); }, "target_mask");
}

function wireInputs() {
  for (const slot of document.querySelectorAll(".slot")) {
    const input = slot.querySelector("input");
    input.addEventListener("change", () => {
      state.files[slot.dataset.slot] = input.files[0] || null;
      input.value = "";
      showInputs();
    });
    slot.querySelector(".clear").addEventListener("click", () => {
      state.files[slot.dataset.slot] = null;
      showInputs();
    });
  }
  $("file-targets").addEventListener("change", (e) => {
    state.targets.push(...e.target.files);
    e.target.value = "";
    showInputs();
  });
  $("file-target-masks").addEventListener("change", (e) => {
    state.targetMasks.push(...e.target.files);
    e.target.value = "";
    showInputs();
  });
  const drop = $("drop");
  for (const ev of ["dragenter", "dragover"]) {
    drop.addEventListener(ev, (e) => { e.preventDefault(); drop.classList.add("over"); });
  }
  drop.addEventListener("dragleave", () => drop.classList.remove("over"));
  drop.addEventListener("drop", (e) => {
    e.preventDefault();
    drop.classList.remove("over");
    addFiles(e.dataTransfer.files);
  });
}

// ------------------------------------------------------------------------------------------
// The spec

function num(id) {
  const v = $(id).value.trim();
  return v === "" ? undefined : Number(v);
}

function buildSpec() {
  const spec = {};
  const pick = (id) => $(id).value || undefined;
  const set = (k, v) => { if (v !== undefined) spec[k] = v; };
  set("prior", pick("opt-prior"));
  set("loss", pick("opt-loss"));
  set("light", pick("opt-light"));
  if (num("opt-transfer-iterations") !== undefined) spec.transfer = { iterations: num("opt-transfer-iterations") };
  const prior = $("opt-prior").value || (state.defaults && state.defaults.prior);
  if (prior !== "pixel" && num("opt-projection-iterations") !== undefined) {
    spec.projection = { iterations: num("opt-projection-iterations") };
  }
  const refine = $("opt-refine").value;
  if (refine === "off") spec.refine = null;
  else if (refine === "on" || num("opt-refine-iterations") !== undefined) {
    spec.refine = num("opt-refine-iterations") !== undefined ? { iterations: num("opt-refine-iterations") } : {};
  }
  set("preview_every", num("opt-preview-every"));
  set("seed", num("opt-seed"));
  if ($("opt-animation").checked) {
    spec.animation = { format: $("opt-animation-format").value };
    if (num("opt-animation-frames") !== undefined) spec.animation.frames = num("opt-animation-frames");
  }
  const rules = $("rules").value.trim();
  if (rules) {
    try { spec.rules = JSON.parse(rules); } catch (_) { spec.rules = rules; }
  }
  return spec;
}

function refreshSpec() {
  if (!state.specEdited) $("spec").value = JSON.stringify(buildSpec(), null, 1);
  showPlaceholders();
}

function wireSettings() {
  for (const el of document.querySelectorAll("#settings input, #settings select, #rules")) {
    el.addEventListener("input", () => { state.specEdited = false; refreshSpec(); });
  }
  $("spec").addEventListener("input", () => { state.specEdited = true; });
}

// ------------------------------------------------------------------------------------------
// Submitting and following a job

async function submit() {
  if (state.targets.length === 0) {
    say("add at least one target photo", "bad");
    return;
  }
  const text = $("spec").value.trim();
  if (text) {
    try { JSON.parse(text); } catch (e) { say(`the spec is not JSON: ${e.message}`, "bad"); return; }
  }
  const form = new FormData();
  form.append("spec", new Blob([text || "{}"], { type: "application/json" }), "spec.json");
  for (const [k, f] of Object.entries(state.files)) if (f) form.append(k, f, f.name);
  state.targets.forEach((f, i) => form.append(`target${i}`, f, f.name));
  state.targetMasks.forEach((f, i) => { if (f) form.append(`target_mask${i}`, f, f.name); });
  $("submit").disabled = true;
  say("uploading…");
  try {
    const job = await apiJson("/jobs", { method: "POST", body: form });
    say(`job ${job.id} queued`, "ok");
    location.hash = `job=${job.id}`;
    await follow(job, true);
  } catch (e) {
    say(explain(e), "bad");
  } finally {
    $("submit").disabled = false;
  }
}

function clearJob() {
  if (state.stream) state.stream.abort();
  state.stream = null;
  for (const u of state.blobs) URL.revokeObjectURL(u);
  state.blobs = [];
  state.relight = null;
  $("preview").removeAttribute("src");
  $("preview-caption").textContent = "previews appear here";
  $("preview-strip").replaceChildren();
  $("losses").replaceChildren();
  $("result").hidden = true;
  document.body.dataset.job = "";
}

async function follow(job, submittedHere) {
  clearJob();
  state.job = job;
  state.submittedHere = submittedHere;
  $("progress").hidden = false;
  $("job-id").textContent = job.id;
  showJob(job);
  if (["succeeded", "failed", "canceled"].includes(job.state)) {
    await finish(job.id);
    return;
  }
  const ctl = new AbortController();
  state.stream = ctl;
  let after = 0;
  // Reconnects from the last event id when the connection drops before the end event.
  for (let attempt = 0; attempt < 20 && !ctl.signal.aborted; attempt++) {
    try {
      const ended = await readEvents(job.id, after, ctl.signal, (ev) => { after = ev.id; onEvent(ev); });
      if (ended) return;
    } catch (e) {
      if (ctl.signal.aborted) return;
      say(`event stream: ${explain(e)}; reconnecting`, "warn");
    }
    await new Promise((r) => setTimeout(r, 1000));
  }
}

// Server-Sent Events over fetch; resolves true after the job's end event.
async function readEvents(id, after, signal, onEv) {
  const resp = await api(`/jobs/${id}/events?after=${after}`, { signal, headers: { Accept: "text/event-stream" } });
  const reader = resp.body.pipeThrough(new TextDecoderStream()).getReader();
  let buf = "";
  for (;;) {
    const { value, done } = await reader.read();
    if (done) return false;
    buf += value.replace(/\r\n?/g, "\n");
    let cut;
    while ((cut = buf.indexOf("\n\n")) >= 0) {
      const block = buf.slice(0, cut);
      buf = buf.slice(cut + 2);
      const data = block.split("\n").filter((l) => l.startsWith("data:")).map((l) => l.slice(5).trimStart()).join("\n");
      if (!data) continue; // keep-alive comment
      const ev = JSON.parse(data);
      onEv(ev);
      if (ev.kind === "end") return true;
    }
  }
}

function onEvent(ev) {
  const job = state.job;
  if (ev.kind === "state") {
    job.state = ev.state;
    if (ev.phase) job.phase = ev.phase;
  } else if (ev.kind === "progress") {
    job.phase = ev.phase;
    job.progress = { iteration: ev.iteration, total: ev.total, fraction: ev.total ? ev.iteration / ev.total : 0 };
    job.losses = ev.losses || {};
    job.eta_seconds = ev.eta_seconds;
  } else if (ev.kind === "preview") {
    showPreview(ev);
  } else if (ev.kind === "end") {
    job.state = ev.state;
    job.error = ev.error || null;
    showJob(job);
    finish(job.id);
    return;
  }
  showJob(job);
}

async function showPreview(ev) {
  try {
    const url = await blobUrl(ev.url);
    $("preview").src = url;
    $("preview-caption").textContent = ev.file;
    const img = document.createElement("img");
    img.src = url;
    img.alt = ev.file;
    img.title = ev.file;
    img.addEventListener("click", () => { $("preview").src = url; $("preview-caption").textContent = ev.file; });
    const strip = $("preview-strip");
    strip.append(img);
    while (strip.children.length > 24) strip.firstChild.remove();
    document.body.dataset.previews = String(Number(document.body.dataset.previews || 0) + 1);
  } catch (_) {
    // A preview can be gone already (job deleted); the next one will do.
  }
}

function showJob(job) {
  const pill = $("job-state");
  pill.textContent = job.state;
  pill.className = `pill ${job.state}`;
  $("job-phase").textContent = job.phase || "";
  const p = job.progress || { iteration: 0, total: 0, fraction: 0 };
  $("job-bar").value = job.state === "succeeded" ? 1 : p.fraction || 0;
  $("job-iter").textContent = p.total ? `${p.iteration} / ${p.total}` : "";
  $("job-eta").textContent = job.state === "running" && job.eta_seconds != null ? `about ${Math.ceil(job.eta_seconds)} s left` : "";
  const losses = $("losses");
  losses.replaceChildren();
  for (const [k, v] of Object.entries(job.losses || {})) {
    const s = document.createElement("span");
    s.textContent = `${k} ${Number(v).toPrecision(4)}`;
    losses.append(s);
  }
  if (job.error) {
    const s = document.createElement("span");
    s.className = "bad";
    s.textContent = `${job.error.code}: ${job.error.message}`;
    losses.append(s);
  }
  $("cancel").disabled = !["queued", "running"].includes(job.state);
  document.body.dataset.state = job.state;
}

async function cancel() {
  if (!state.job) return;
  try {
    showJob(await apiJson(`/jobs/${state.job.id}/cancel`, { method: "POST" }));
  } catch (e) {
    say(explain(e), "bad");
  }
}

// ------------------------------------------------------------------------------------------
// The result

async function finish(id) {
  const job = await apiJson(`/jobs/${id}`);
  state.job = job;
  showJob(job);
  if (job.state !== "succeeded") {
    say(job.state === "failed" ? `the job failed: ${job.error ? job.error.message : ""}` : `the job was ${job.state}`, "bad");
    loadJobs();
    return;
  }
  const result = await apiJson(`/jobs/${id}/result`);
  const byName = Object.fromEntries(result.files.map((f) => [f.name, f]));
  const show = async (imgId, name) => {
    const f = byName[name];
    if (f) $(imgId).src = await blobUrl(f.url);
    return !!f;
  };
  await Promise.all([
    show("render-input", "render_input.png"),
    show("render-output", "render_output.png"),
    show("render-tiled", "render_tiled.png"),
  ]);
  const anim = result.files.find((f) => f.kind === "animation");
  $("animation-figure").hidden = !anim;
  if (anim) $("render-orbit").src = await blobUrl(anim.url);

  const maps = $("maps");
  maps.replaceChildren();
  for (const name of ["albedo.png", "normal.png", "roughness.png", "specular.png"]) {
    if (!byName[name]) continue;
    const fig = document.createElement("figure");
    const img = document.createElement("img");
    img.alt = name;
    img.src = await blobUrl(byName[name].url);
    const cap = document.createElement("figcaption");
    cap.textContent = name;
    fig.append(img, cap);
    maps.append(fig);
  }

  const list = $("files");
  list.replaceChildren();
  for (const f of result.files) {
    if (f.kind === "frame" || f.kind === "preview") continue;
    const li = document.createElement("li");
    const a = document.createElement("a");
    a.href = "#";
    a.textContent = f.name;
    a.addEventListener("click", (e) => { e.preventDefault(); download(f.url, f.name.replaceAll("/", "_")); });
    const meta = document.createElement("small");
    meta.textContent = ` ${f.kind}, ${f.bytes != null ? `${Math.round(f.bytes / 1024)} KiB` : ""}`;
    li.append(a, meta);
    list.append(li);
  }
  const frames = result.files.filter((f) => f.kind === "frame").length;
  const previews = result.files.filter((f) => f.kind === "preview").length;
  const s = result.summary || {};
  const parts = [`${result.files.length} files`];
  if (frames) parts.push(`${frames} animation frames`);
  if (previews) parts.push(`${previews} previews`);
  if (s.resolution) {
    const working = s.working_resolution && s.working_resolution !== s.resolution ? ` (worked at ${s.working_resolution} px)` : "";
    parts.push(`maps ${s.resolution} px${working}`);
  }
  if (s.seam_z && s.seam_z.maps != null) parts.push(`seam z ${Number(s.seam_z.maps).toFixed(2)}`);
  if (s.wall_seconds != null) parts.push(`${Number(s.wall_seconds).toFixed(1)} s`);
  $("summary").textContent = parts.join(" · ");
  $("zip-link").dataset.url = result.zip;
  $("zip-link").dataset.name = `${id}.zip`;
  $("result").hidden = false;
  await setupRelight(job, byName);
  say(`job ${id} succeeded`, "ok");
  document.body.dataset.job = "done";
  loadJobs();
}

async function download(url, name) {
  try {
    const blob = await (await api(url)).blob();
    const a = document.createElement("a");
    a.href = URL.createObjectURL(blob);
    a.download = name;
    document.body.append(a);
    a.click();
    a.remove();
    setTimeout(() => URL.revokeObjectURL(a.href), 60000);
  } catch (e) {
    say(explain(e), "bad");
  }
}

// ------------------------------------------------------------------------------------------
// Relighting in the page

// RGBA bytes of an image blob at `res` x `res` (resampled when its size differs; its own size
// when `res` is not given), with its size.
async function pixels(blob, res) {
  const bmp = await createImageBitmap(blob, { colorSpaceConversion: "none", premultiplyAlpha: "none" });
  const w = res || bmp.width;
  const c = new OffscreenCanvas(w, w);
  const g = c.getContext("2d");
  g.imageSmoothingQuality = "high";
  g.drawImage(bmp, 0, 0, w, w);
  return { data: g.getImageData(0, 0, w, w).data, res: w };
}

function flat(res, rgb) {
  const a = new Uint8ClampedArray(res * res * 4);
  for (let i = 0; i < res * res; i++) a.set([...rgb, 255], 4 * i);
  return a;
}

async function setupRelight(job, byName) {
  const blob = async (name) => (await api(byName[name].url)).blob();
  // Relit at the working resolution, as the service's renderings are: full-size maps (up to
  // 4096 px) would cost the page seconds per move of the light.
  const albedo = await pixels(await blob("albedo.png"), job.spec.working_resolution || undefined);
  const res = albedo.res;
  const out = { albedo: albedo.data };
  for (const k of ["normal", "roughness", "specular"]) out[k] = (await pixels(await blob(`${k}.png`), res)).data;
  const r = {
    res,
    light: job.spec.light,
    output: MTRender.prepareMaps(out, res, res, job.spec.normals.output === "directx"),
    input: null,
  };
  // The maps uploaded from this page, as they are (the service's render_input.png shows them
  // after its preparation: made tileable, colour matched).
  if (state.submittedHere) {
    const f = state.files;
    const load = async (file, rgb) => (file ? (await pixels(file, res)).data : flat(res, rgb));
    try {
      const inp = {
        albedo: await load(f.albedo, [128, 128, 128]),
        normal: await load(f.normal, [128, 128, 255]),
        roughness: await load(f.roughness, [128, 128, 128]),
        specular: await load(f.specular, [10, 10, 10]),
      };
      r.input = MTRender.prepareMaps(inp, res, res, job.spec.normals.input === "directx");
    } catch (_) {
      r.input = null; // e.g. an EXR upload, which the browser cannot decode
    }
  }
  $("relight-input-figure").hidden = !r.input;
  state.relight = r;
  resetLight();
}

function resetLight() {
  const r = state.relight;
  if (!r) return;
  const [x, y, z] = r.light.position;
  const size = r.light.kind === "dir" ? 1 : r.light.size;
  let az = (Math.atan2(y, x) * 180) / Math.PI;
  if (az < 0) az += 360;
  $("light-azimuth").value = az;
  $("light-radius").value = Math.hypot(x, y) / size;
  $("light-height").value = z / size;
  $("light-power").value = 0;
  drawRelight();
}

function currentLight() {
  const r = state.relight;
  const size = r.light.kind === "dir" ? 1 : r.light.size;
  const az = (Number($("light-azimuth").value) * Math.PI) / 180;
  const rad = Number($("light-radius").value) * size;
  const h = Number($("light-height").value) * size;
  const gain = Math.pow(2, Number($("light-power").value));
  $("light-azimuth-value").textContent = `${Math.round(Number($("light-azimuth").value))}°`;
  $("light-radius-value").textContent = rad.toFixed(2);
  $("light-height-value").textContent = h.toFixed(2);
  $("light-power-value").textContent = `×${gain.toFixed(2)}`;
  return { ...r.light, position: [rad * Math.cos(az), rad * Math.sin(az), h], power: r.light.power.map((p) => p * gain) };
}

function paint(canvas, maps, light, tile) {
  const { res } = state.relight;
  const img = new ImageData(res, res);
  MTRender.render(maps, light, img.data);
  const n = tile ? 2 : 1;
  if (canvas.width !== res * n) { canvas.width = res * n; canvas.height = res * n; }
  const g = canvas.getContext("2d");
  for (let i = 0; i < n; i++) for (let j = 0; j < n; j++) g.putImageData(img, i * res, j * res);
}

function drawRelight() {
  const r = state.relight;
  if (!r) return;
  const light = currentLight();
  const tile = $("relight-tile").checked;
  paint($("relight"), r.output, light, tile);
  if (r.input) paint($("relight-input"), r.input, light, tile);
  document.body.dataset.relit = String(Number(document.body.dataset.relit || 0) + 1);
}

// ------------------------------------------------------------------------------------------
// Recent jobs

async function loadJobs() {
  const list = $("job-list");
  try {
    const page = await apiJson("/jobs?limit=10");
    list.replaceChildren();
    for (const j of page.jobs) {
      const li = document.createElement("li");
      const a = document.createElement("a");
      a.href = `#job=${j.id}`;
      a.textContent = j.id.slice(0, 8);
      a.title = j.id;
      const meta = document.createElement("span");
      meta.className = `pill ${j.state}`;
      meta.textContent = j.state;
      const when = document.createElement("small");
      when.textContent = ` ${new Date(j.created_at).toLocaleString()} · ${j.spec.prior} · ${j.spec.loss}`;
      li.append(a, " ", meta, when);
      list.append(li);
    }
    if (!page.jobs.length) list.textContent = "none yet";
  } catch (e) {
    list.textContent = explain(e);
  }
}

async function openFromHash() {
  const m = location.hash.match(/job=([\w-]+)/);
  if (!m || (state.job && state.job.id === m[1])) return;
  try {
    await follow(await apiJson(`/jobs/${m[1]}`), false);
  } catch (e) {
    say(explain(e), "bad");
  }
}

// ------------------------------------------------------------------------------------------

function main() {
  $("api-key").value = sessionStorage.getItem("mt-api-key") || "";
  $("api-key").addEventListener("change", () => {
    sessionStorage.setItem("mt-api-key", $("api-key").value.trim());
    loadServer().then(openFromHash);
  });
  wireInputs();
  wireSettings();
  showInputs();
  $("submit").addEventListener("click", submit);
  $("cancel").addEventListener("click", cancel);
  $("jobs-refresh").addEventListener("click", loadJobs);
  $("zip-link").addEventListener("click", (e) => {
    e.preventDefault();
    if (e.currentTarget.dataset.url) download(e.currentTarget.dataset.url, e.currentTarget.dataset.name);
  });
  for (const id of ["light-azimuth", "light-radius", "light-height", "light-power", "relight-tile"]) {
    $(id).addEventListener("input", drawRelight);
  }
  $("light-reset").addEventListener("click", resetLight);
  window.addEventListener("hashchange", openFromHash);
  refreshSpec();
  loadServer().then(openFromHash);
}

main();
