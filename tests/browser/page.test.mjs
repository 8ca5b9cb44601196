// The web page end to end, as a user drives it: the real binary on a free port with the tiny
// bundle and an API key, headless Chromium (Debian's `chromium`) through playwright-core. The
// test types the key, sets the example material and photo on the file inputs, runs a job with a
// relit animation, waits for previews from the event stream and for the result, checks the
// comparison, 2x2 tiling and animation images, compares the page's own rendering with the
// service's render_output.png, moves the light and checks the canvas changes, downloads the ZIP,
// takes a screenshot whose size and regions it checks, and checks that nothing overflows sideways at
// 420 px, before the job and with its results. Output: $MT_BROWSER_OUT (default
// target/browser-test/): page.png, result.zip, server.log.
//
// Without chromium the test is skipped, except under CI=true, where it fails.

import { test } from "node:test";
import assert from "node:assert/strict";
import { spawn } from "node:child_process";
import { createHash } from "node:crypto";
import fs from "node:fs";
import os from "node:os";
import path from "node:path";
import { fileURLToPath } from "node:url";

const REPO = path.resolve(path.dirname(fileURLToPath(import.meta.url)), "../..");
const CHROMIUM = process.env.CHROMIUM || "/usr/bin/chromium";
const BUNDLE = path.join(REPO, "models/bundles/tiny");
const EXAMPLE = path.join(REPO, "examples/material");
const OUT = process.env.MT_BROWSER_OUT || path.join(REPO, "target/browser-test");
const CI = process.env.CI === "true";
const KEY = "browser-test-key";

function binary() {
  if (process.env.MT_BIN) return process.env.MT_BIN;
  for (const profile of ["debug", "release"]) {
    const p = path.join(REPO, "target", profile, "material-transfer");
    if (fs.existsSync(p)) return p;
  }
  throw new Error("the service binary is not built: `make test` runs `cargo test` first");
}

function skipReason() {
  if (!fs.existsSync(CHROMIUM)) {
    const why = `${CHROMIUM} is missing (apt-get install chromium; .ci/run installs it)`;
    if (CI) throw new Error(why);
    return why;
  }
  if (!fs.existsSync(path.join(BUNDLE, "manifest.json"))) {
    if (CI) throw new Error("the tiny bundle is missing");
    return "the tiny bundle is not exported";
  }
  return null;
}

// `material-transfer serve` on port 0; resolves with its base URL once it listens.
function startServer(dir) {
  const keys = path.join(dir, "keys");
  const sha = createHash("sha256").update(KEY).digest("hex");
  fs.writeFileSync(keys, `browser ${sha}\n`);
  const log = fs.openSync(path.join(OUT, "server.log"), "w");
  const proc = spawn(binary(), [
    "serve", "--bundle", BUNDLE, "--data-dir", path.join(dir, "data"), "--bind", "127.0.0.1:0",
    "--workers", "1", "--intra-threads", "1", "--api-keys", keys,
  ], { stdio: ["ignore", "pipe", log], env: { ...process.env, MT_INTRA_SPINNING: "false", RUST_LOG: "info" } });
  return new Promise((resolve, reject) => {
    let buf = "";
    const timer = setTimeout(() => reject(new Error("the server did not listen within 120 s")), 120_000);
    proc.stdout.on("data", (d) => {
      buf += d;
      const m = buf.match(/listening on (\S+)/);
      if (m) {
        clearTimeout(timer);
        resolve({ proc, base: m[1].startsWith("http") ? m[1] : `http://${m[1]}` });
      }
    });
    proc.on("exit", (code) => { clearTimeout(timer); reject(new Error(`the server exited (${code}) before listening`)); });
  });
}

// The page's zip link saved as a file: its entry names from the central directory.
function zipNames(buf) {
  const names = [];
  for (let i = buf.length - 22; i >= 0; i--) {
    if (buf.readUInt32LE(i) !== 0x06054b50) continue;
    const count = buf.readUInt16LE(i + 10);
    let at = buf.readUInt32LE(i + 16);
    for (let n = 0; n < count; n++) {
      assert.equal(buf.readUInt32LE(at), 0x02014b50, "a central directory entry");
      const len = buf.readUInt16LE(at + 28), extra = buf.readUInt16LE(at + 30), comment = buf.readUInt16LE(at + 32);
      names.push(buf.toString("utf8", at + 46, at + 46 + len));
      at += 46 + len + extra + comment;
    }
    return names;
  }
  throw new Error("no end of central directory: not a ZIP");
}

// At a phone's width nothing may stick out sideways: the page's scroll width is the viewport's.
// The elements that reach past the right edge name the culprits.
async function assertFitsAt(page, width, when) {
  const size = page.viewportSize();
  await page.setViewportSize({ width, height: 900 });
  const fit = await page.evaluate(() => {
    const vw = window.innerWidth;
    const over = [...document.querySelectorAll("body *")]
      .filter((e) => !e.closest("[hidden]") && e.getBoundingClientRect().right > vw + 0.5)
      .map((e) => `${e.tagName.toLowerCase()}${e.id ? "#" + e.id : ""}${e.className && typeof e.className === "string" ? "." + e.className.split(" ").join(".") : ""} (right ${Math.round(e.getBoundingClientRect().right)})`);
    return { scrollWidth: document.documentElement.scrollWidth, innerWidth: vw, over: over.slice(0, 12) };
  });
  assert.ok(fit.scrollWidth <= fit.innerWidth,
    `${when} at ${width} px: the page is ${fit.scrollWidth} px wide; past the edge: ${fit.over.join(", ")}`);
  await page.setViewportSize(size);
}

test("the page runs a job, shows its progress and results, relights them and downloads the ZIP", { timeout: 600_000 }, async (t) => {
  const why = skipReason();
  if (why) { t.skip(why); return; }
  fs.mkdirSync(OUT, { recursive: true });
  const { chromium } = await import("playwright-core");
  const tmp = fs.mkdtempSync(path.join(os.tmpdir(), "mt-browser-"));
  const { proc, base } = await startServer(tmp);
  let browser;
  try {
    // The page's own files: public (no key), with their types and the CSP; the API needs the key.
    for (const [p, type] of [["/", "text/html"], ["/ui/app.js", "text/javascript"], ["/ui/render.js", "text/javascript"], ["/ui/app.css", "text/css"]]) {
      const r = await fetch(base + p);
      assert.equal(r.status, 200, p);
      assert.ok(r.headers.get("content-type").startsWith(type), `${p}: ${r.headers.get("content-type")}`);
      assert.match(r.headers.get("content-security-policy"), /default-src 'none'; script-src 'self'/);
      assert.equal(r.headers.get("x-content-type-options"), "nosniff");
    }
    assert.equal((await fetch(`${base}/jobs`)).status, 401);

    browser = await chromium.launch({
      executablePath: CHROMIUM,
      args: ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
        "--disable-component-update", "--disable-sync", "--no-first-run"],
    });
    const context = await browser.newContext({ viewport: { width: 1400, height: 1000 }, acceptDownloads: true });
    const page = await context.newPage();
    const problems = [];
    page.on("pageerror", (e) => problems.push(`page error: ${e.message}`));
    // Failed loads are checked by their responses; Chromium also logs each one to the console.
    page.on("console", (m) => {
      if (m.type() === "error" && !m.text().startsWith("Failed to load resource")) problems.push(`console: ${m.text()}`);
    });
    let keyTyped = false;
    page.on("response", (r) => {
      // Before the key is typed the page's calls get 401, which it shows as "needs an API key".
      if (r.status() >= 400 && (keyTyped || r.status() !== 401)) problems.push(`${r.status()} from ${r.url()}`);
    });
    page.on("request", (r) => {
      const u = r.url();
      if (!u.startsWith(base) && !u.startsWith("blob:") && !u.startsWith("data:")) problems.push(`request to ${u}`);
    });

    await page.goto(`${base}/`);
    await page.waitForSelector("#server-status.bad");
    keyTyped = true;
    await page.fill("#api-key", KEY);
    await page.dispatchEvent("#api-key", "change");
    await page.waitForSelector("#server-status.ok");
    await assertFitsAt(page, 420, "the empty page");

    for (const map of ["albedo", "normal", "roughness", "specular"]) {
      await page.setInputFiles(`#file-${map}`, path.join(EXAMPLE, `${map}.png`));
    }
    await page.setInputFiles("#file-targets", path.join(EXAMPLE, "target.png"));
    await page.selectOption("#opt-prior", "gan");
    await page.selectOption("#opt-loss", "cramer");
    await page.selectOption("#opt-light", "point");
    await page.fill("#opt-transfer-iterations", "30");
    await page.fill("#opt-projection-iterations", "10");
    await page.fill("#opt-refine-iterations", "10");
    await page.fill("#opt-preview-every", "5");
    await page.fill("#opt-seed", "7");
    await page.check("#opt-animation");
    await page.fill("#opt-animation-frames", "8");
    const spec = JSON.parse(await page.inputValue("#spec"));
    assert.deepEqual(spec, {
      prior: "gan", loss: "cramer", light: "point", transfer: { iterations: 30 }, projection: { iterations: 10 },
      refine: { iterations: 10 }, preview_every: 5, seed: 7, animation: { format: "apng", frames: 8 },
    });

    await page.click("#submit");
    // Previews arrive as `preview` events over the stream and are shown while the job runs.
    await page.waitForSelector("body[data-previews]", { timeout: 300_000 });
    await page.waitForSelector("#preview[src^='blob:']");
    await page.waitForSelector("body[data-job='done']", { timeout: 300_000 });
    assert.equal(await page.textContent("#job-state"), "succeeded");
    const previews = await page.$$eval("#preview-strip img", (l) => l.length);
    assert.ok(previews >= 2, `previews shown: ${previews}`);

    // Input and output side by side, the 2x2 tiling at twice the size, the animation.
    const sizes = await page.evaluate(() => Object.fromEntries(
      ["render-input", "render-output", "render-tiled", "render-orbit"].map((id) => {
        const img = document.getElementById(id);
        return [id, [img.naturalWidth, img.naturalHeight, !img.closest("[hidden]")]];
      })));
    const res = sizes["render-output"][0];
    assert.ok(res > 0, JSON.stringify(sizes));
    assert.deepEqual(sizes["render-input"], [res, res, true]);
    assert.deepEqual(sizes["render-tiled"], [2 * res, 2 * res, true]);
    assert.deepEqual(sizes["render-orbit"], [res, res, true]);
    // The maps come back at the size they were uploaded (the example's 256 px), the renderings
    // at the working resolution.
    const mapSizes = await page.$$eval("#maps img", (l) => l.map((i) => i.naturalWidth));
    assert.deepEqual(mapSizes, [256, 256, 256, 256]);
    assert.ok(res < 256, `renderings at the working resolution: ${res}`);

    // The page's renderer at the job's light against the service's rendering of the same maps
    // (which it renders from float maps, the page from the 8-bit PNGs).
    const jobId = await page.textContent("#job-id");
    const pixelsOf = async (selector) => page.evaluate(async ([sel, id, key]) => {
      const c = document.querySelector(sel);
      const d = c.getContext("2d").getImageData(0, 0, c.width, c.height).data;
      let ref = null;
      if (id) {
        const r = await fetch(`/jobs/${id}/files/render_output.png`, { headers: { Authorization: `Bearer ${key}` } });
        const bmp = await createImageBitmap(await r.blob(), { colorSpaceConversion: "none" });
        const o = new OffscreenCanvas(bmp.width, bmp.height).getContext("2d");
        o.drawImage(bmp, 0, 0);
        ref = Array.from(o.getImageData(0, 0, bmp.width, bmp.height).data);
      }
      return { data: Array.from(d), width: c.width, ref };
    }, [selector, jobId, KEY]);
    const meanDiff = (a, b) => {
      let s = 0, n = 0;
      for (let i = 0; i < a.length; i++) if (i % 4 !== 3) { s += Math.abs(a[i] - b[i]); n++; }
      return s / n / 255;
    };
    const before = await pixelsOf("#relight");
    assert.equal(before.width, res);
    const vsService = meanDiff(before.data, before.ref);
    console.log(`page rendering vs render_output.png: mean |diff| ${vsService.toFixed(4)}`);
    assert.ok(vsService < 0.02, `the page's renderer differs from the service's: ${vsService}`);
    assert.ok(await page.isVisible("#relight-input"), "the uploaded maps are relit too");

    // Move the light: the canvas changes.
    await page.fill("#light-azimuth", "90");
    await page.fill("#light-radius", "0.6");
    await page.fill("#light-height", "0.5");
    const moved = await pixelsOf("#relight");
    const change = meanDiff(before.data, moved.data);
    assert.ok(change > 0.01, `moving the light changed the canvas by only ${change}`);
    await page.check("#relight-tile");
    assert.equal((await pixelsOf("#relight")).width, 2 * res);

    // The ZIP link downloads the archive with every output.
    const [download] = await Promise.all([page.waitForEvent("download"), page.click("#zip-link")]);
    assert.equal(download.suggestedFilename(), `${jobId}.zip`);
    const zipPath = path.join(OUT, "result.zip");
    await download.saveAs(zipPath);
    const names = zipNames(fs.readFileSync(zipPath));
    for (const n of ["albedo.png", "normal.png", "render_output.png", "render_tiled.png", "render_orbit.png", "orbit/frame_007.png", "report.json"]) {
      assert.ok(names.includes(n), `${n} in the ZIP: ${names.join(", ")}`);
    }

    // The screenshot: full size, and the comparison and relight regions show images, not blank.
    await page.evaluate(() => window.scrollTo(0, 0));
    const shotPath = path.join(OUT, "page.png");
    const shot = await page.screenshot({ path: shotPath, fullPage: true });
    // Regions in page coordinates (the full-page screenshot's).
    const regions = await page.evaluate((ids) => Object.fromEntries(ids.map((id) => {
      const b = document.getElementById(id).getBoundingClientRect();
      return [id, [b.x + window.scrollX, b.y + window.scrollY, b.width, b.height].map(Math.round)];
    })), ["render-input", "render-output", "render-tiled", "relight", "inputs", "progress"]);
    const stats = await page.evaluate(async ([b64, regs]) => {
      const bytes = Uint8Array.from(atob(b64), (c) => c.charCodeAt(0));
      const bmp = await createImageBitmap(new Blob([bytes], { type: "image/png" }));
      const g = new OffscreenCanvas(bmp.width, bmp.height).getContext("2d");
      g.drawImage(bmp, 0, 0);
      const spread = ([x, y, w, h]) => {
        const d = g.getImageData(x, y, w, h).data;
        let s = 0, s2 = 0, n = 0;
        for (let i = 0; i < d.length; i += 4) { const v = (d[i] + d[i + 1] + d[i + 2]) / 3; s += v; s2 += v * v; n++; }
        return Math.sqrt(Math.max(s2 / n - (s / n) ** 2, 0));
      };
      const out = { width: bmp.width, height: bmp.height, whole: spread([0, 0, bmp.width, bmp.height]) };
      for (const [k, r] of Object.entries(regs)) out[k] = spread(r);
      return out;
    }, [shot.toString("base64"), regions]);
    console.log(`screenshot ${shotPath}: ${JSON.stringify(stats)}`);
    assert.ok(stats.width >= 1400 && stats.height >= 1000, `screenshot size ${stats.width}x${stats.height}`);
    for (const [k, v] of Object.entries(stats)) {
      if (k !== "width" && k !== "height") assert.ok(v > 3, `screenshot region ${k} is uniform (std ${v})`);
    }
    // A job's progress, results and relighting at a phone's width (the 2x2 relight included).
    await assertFitsAt(page, 420, "the page with a job's results");
    assert.deepEqual(problems, [], "no page errors, console errors or requests elsewhere");
  } finally {
    if (browser) await browser.close();
    proc.kill("SIGTERM");
    await new Promise((r) => proc.once("exit", r));
    fs.rmSync(tmp, { recursive: true, force: true });
  }
});
