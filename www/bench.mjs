// Browser speed benchmark (not a test): live-scene environment steps per second in headless
// Debian Chromium, full-size and reduced Folding, one JSON object per case on stdout — the browser
// side of `dexdeform bench env --json --threads 1`. Usage: node www/bench.mjs [steps]
import { chromium } from "playwright-core";
import { serve } from "./serve.mjs";

const steps = Number(process.argv[2] ?? 10);
const server = await serve(0);
const browser = await chromium.launch({
  executablePath: "/usr/bin/chromium",
  args: ["--no-sandbox", "--disable-background-networking", "--disable-component-update", "--disable-sync"],
});
try {
  const page = await browser.newPage();
  await page.goto(`http://127.0.0.1:${server.address().port}/`);
  await page.waitForFunction(() => document.getElementById("status").textContent.includes("ready"));
  for (const [scene, perObject] of [["full", 0], ["reduced", 2000]]) {
    const r = await page.evaluate(async ([perObject, steps]) => {
      const dd = await import("./pkg/dexdeform_web.js");
      const s = new dd.LiveScene("folding", 0, perObject);
      const a = new Float32Array(s.action_dim());
      a[a.length - 5] = -0.5;
      s.step(a); s.step(a);
      const t0 = performance.now();
      for (let i = 0; i < steps; i++) s.step(a);
      const ms = (performance.now() - t0) / steps;
      return { particles: s.particle_count(), ms };
    }, [perObject, steps]);
    console.log(JSON.stringify({ bench: "env", target: "wasm32 (Chromium)", task: "folding", scene,
      particles: r.particles, threads: 1, ms_per_env_step: r.ms, ms_per_substep: r.ms / 40, env_steps_per_s: 1000 / r.ms }));
  }
} finally {
  await browser.close();
  server.close();
}
