// docs/page.png: the page after a job on the example material (examples/material) with the
// default bundle, as in `make demo` but with fewer iterations. Run from tests/browser after
// `cargo build`: `node docs_screenshot.mjs` (a few minutes on 2 cores).
import { spawn } from "node:child_process";
import fs from "node:fs";
import os from "node:os";
import path from "node:path";
import { fileURLToPath } from "node:url";
import { chromium } from "playwright-core";

const REPO = path.resolve(path.dirname(fileURLToPath(import.meta.url)), "../..");
const EXAMPLE = path.join(REPO, "examples/material");
const tmp = fs.mkdtempSync(path.join(os.tmpdir(), "mt-shot-"));
const server = spawn(path.join(REPO, "target/debug/material-transfer"), [
  "serve", "--bundle", path.join(REPO, "models/bundles/default"), "--data-dir", path.join(tmp, "data"),
  "--bind", "127.0.0.1:0", "--workers", "1",
], { stdio: ["ignore", "pipe", "inherit"] });
const base = await new Promise((resolve) => {
  let buf = "";
  server.stdout.on("data", (d) => {
    buf += d;
    const m = buf.match(/listening on (\S+)/);
    if (m) resolve(m[1].startsWith("http") ? m[1] : `http://${m[1]}`);
  });
});
const browser = await chromium.launch({
  executablePath: process.env.CHROMIUM || "/usr/bin/chromium",
  args: ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
    "--disable-component-update", "--disable-sync", "--no-first-run"],
});
try {
  const page = await browser.newPage({ viewport: { width: 1400, height: 1000 } });
  await page.goto(`${base}/`);
  await page.waitForSelector("#server-status.ok");
  for (const map of ["albedo", "normal", "roughness", "specular"]) {
    await page.setInputFiles(`#file-${map}`, path.join(EXAMPLE, `${map}.png`));
  }
  await page.setInputFiles("#file-targets", path.join(EXAMPLE, "target.png"));
  await page.fill("#opt-transfer-iterations", "100");
  await page.fill("#opt-refine-iterations", "25");
  await page.fill("#opt-preview-every", "25");
  await page.fill("#opt-seed", "42");
  await page.check("#opt-animation");
  await page.click("#submit");
  await page.waitForSelector("body[data-job='done']", { timeout: 900_000 });
  await page.fill("#light-azimuth", "135");
  await page.fill("#light-radius", "0.4");
  await page.fill("#light-height", "0.6");
  await page.evaluate(() => window.scrollTo(0, 0));
  await page.screenshot({ path: path.join(REPO, "docs/page.png"), fullPage: true });
} finally {
  await browser.close();
  server.kill("SIGTERM");
  fs.rmSync(tmp, { recursive: true, force: true });
}
