// Real-page test: Debian Chromium driven by playwright-core loads the page over loopback, replays the
// bundled trajectory, checks the step counter advances and the canvas is not blank, teleoperates the
// live hand with key presses and checks it moved. Saves screenshots to www/test-artifacts/.
import { test } from "node:test";
import assert from "node:assert/strict";
import { mkdir } from "node:fs/promises";
import { chromium } from "playwright-core";
import { serve } from "../serve.mjs";

const ARTIFACTS = new URL("../test-artifacts/", import.meta.url).pathname;

test("page replays a trajectory and teleoperates a hand", { timeout: 240_000 }, async () => {
  await mkdir(ARTIFACTS, { recursive: true });
  const server = await serve(0);
  const url = `http://127.0.0.1:${server.address().port}/`;
  const browser = await chromium.launch({
    executablePath: "/usr/bin/chromium",
    args: ["--no-sandbox", "--disable-background-networking", "--disable-component-update", "--disable-sync",
      "--no-first-run", "--disable-quic", "--use-angle=swiftshader", "--enable-unsafe-swiftshader"],
  });
  try {
    const page = await browser.newPage({ viewport: { width: 1280, height: 760 } });
    const errors = [];
    page.on("pageerror", (e) => errors.push(e.message));
    await page.goto(url);
    await page.waitForFunction(() => document.getElementById("status").textContent.includes("ready"), null,
      { timeout: 60_000 });

    // Replay the bundled example for some frames.
    await page.click("#example");
    await page.waitForFunction(() => window.dexdeform.mode === "replay", null, { timeout: 30_000 });
    const f0 = await page.evaluate(() => window.dexdeform.frame);
    await page.waitForFunction((f) => window.dexdeform.frame >= f + 5, f0, { timeout: 30_000 });
    const stepText = await page.textContent("#step");
    assert.match(stepText, /^\d+ \/ \d+$/);
    // The canvas is not blank: many distinct colours, and particle colours present.
    const stats = await page.evaluate(() => {
      const c = document.getElementById("view");
      const gl = c.getContext("webgl2");
      const px = new Uint8Array(c.width * c.height * 4);
      gl.readPixels(0, 0, c.width, c.height, gl.RGBA, gl.UNSIGNED_BYTE, px);
      const colours = new Set();
      let warm = 0;
      for (let i = 0; i < px.length; i += 4) {
        colours.add((px[i] >> 3) << 10 | (px[i + 1] >> 3) << 5 | (px[i + 2] >> 3));
        if (px[i] > px[i + 2] + 40) warm++; // dough is orange
      }
      return { colours: colours.size, warm };
    });
    assert.ok(stats.colours > 20, `canvas looks blank: ${JSON.stringify(stats)}`);
    assert.ok(stats.warm > 500, `no dough pixels: ${JSON.stringify(stats)}`);
    await page.screenshot({ path: `${ARTIFACTS}replay.png` });

    // Teleoperate: go live, hold keys, the hand's colliders move.
    await page.click("#live");
    await page.waitForFunction(() => window.dexdeform.mode === "live", null, { timeout: 60_000 });
    const before = await page.evaluate(() => Array.from(window.dexdeform.live.colliders().slice(4, 7)));
    await page.focus("#view");
    // Live mode steps on its own: count the 4 steps from when the keys are down (on an idle machine it
    // had passed step 4 before the key events arrived, and the hand had not moved).
    await page.keyboard.down("KeyD");
    await page.keyboard.down("KeyE");
    const s0 = await page.evaluate(() => window.dexdeform.live.step_index());
    await page.waitForFunction((s) => window.dexdeform.live.step_index() >= s + 4, s0, { timeout: 120_000 });
    await page.keyboard.up("KeyD");
    await page.keyboard.up("KeyE");
    const after = await page.evaluate(() => Array.from(window.dexdeform.live.colliders().slice(4, 7)));
    const moved = Math.hypot(after[0] - before[0], after[1] - before[1], after[2] - before[2]);
    assert.ok(moved > 0.005, `hand did not move: ${before} -> ${after}`);
    assert.ok(after[0] > before[0], "KeyD moves the hand toward +x");
    await page.screenshot({ path: `${ARTIFACTS}teleop.png` });
    assert.deepEqual(errors, []);
  } finally {
    await browser.close();
    server.close();
  }
});
