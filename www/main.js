// dexdeform-rs page: replay trajectories and teleoperate a Shadow hand in the browser, on the same
// Rust core as the CLI (compiled to wasm).
import init, * as dd from "./pkg/dexdeform_web.js";
import { Renderer } from "./gl.js";

const $ = (id) => document.getElementById(id);
const status = (s) => { $("status").textContent = s; };

const state = {
  mode: "idle", // "replay" | "live"
  replay: null,
  playing: false,
  frame: 0,
  live: null,
  recording: false,
  keys: new Set(),
  lastScoreStep: -1,
  stepTimes: [],
};
window.dexdeform = state; // for tests and the console

function frameData() {
  if (state.mode === "replay" && state.replay) {
    return [state.replay.positions(), state.replay.objects(), state.replay.colliders()];
  }
  if (state.mode === "live" && state.live) {
    return [state.live.positions(), state.live.objects(), state.live.colliders()];
  }
  return [new Float32Array(0), new Uint8Array(0), new Float32Array(0)];
}

function updatePanel() {
  $("mode").textContent = state.mode;
  if (state.mode === "replay" && state.replay) {
    $("step").textContent = `${state.frame} / ${state.replay.frame_count() - 1}`;
    $("timeline").value = String(state.frame);
  } else if (state.mode === "live" && state.live) {
    $("step").textContent = `${state.live.step_index()} / ${state.live.horizon()}`;
  }
  const t = state.stepTimes;
  if (t.length > 1) {
    const sps = (t.length - 1) / ((t[t.length - 1] - t[0]) / 1000);
    $("speed").textContent = `${sps.toFixed(1)} env steps/s`;
  }
}

// Device state for the live hand; the core's teleoperation mapping turns it into an action.
const mouse = { dx: 0, dy: 0, wheel: 0, left: false, right: false };
function teleopAction(dt) {
  const pad = [];
  for (const g of navigator.getGamepads ? navigator.getGamepads() : []) {
    if (!g) continue;
    const b = (i) => g.buttons[i]?.value ?? 0;
    pad.push(g.axes[0] ?? 0, g.axes[1] ?? 0, g.axes[2] ?? 0, g.axes[3] ?? 0, b(6), b(7), b(4), b(5),
      b(0), b(1), b(2), b(3), b(12));
    break;
  }
  const m = new Float32Array([mouse.dx, mouse.dy, mouse.wheel, mouse.left ? 1 : 0, mouse.right ? 1 : 0]);
  mouse.dx = mouse.dy = mouse.wheel = 0;
  return state.live.teleop_action([...state.keys], m, new Float32Array(pad), dt);
}

function tick(renderer) {
  if (state.mode === "replay" && state.replay && state.playing) {
    state.frame = (state.frame + 1) % state.replay.frame_count();
    state.replay.set_frame(state.frame);
    state.stepTimes.push(performance.now());
  } else if (state.mode === "live" && state.live && state.live.step_index() < state.live.horizon()) {
    const now = performance.now();
    const dt = Math.min(0.2, (now - (state.lastFrame ?? now)) / 1000) || 1 / 30;
    state.lastFrame = now;
    state.live.step(teleopAction(dt));
    if (state.recording) $("download").disabled = false;
    state.stepTimes.push(performance.now());
    if (state.live.step_index() - state.lastScoreStep >= 10) {
      const t0 = performance.now();
      state.lastScoreStep = state.live.step_index();
      $("score").textContent = state.replay && state.replay.task() === $("task").value
        ? `${state.live.score().toFixed(4)} (${(performance.now() - t0).toFixed(0)} ms)` : "no goal (load a trajectory of this task)";
    }
  }
  if (state.stepTimes.length > 30) state.stepTimes.shift();
  const [p, o, c] = frameData();
  renderer.draw(p, o, c);
  updatePanel();
  requestAnimationFrame(() => tick(renderer));
}

function loadReplay(bytes, name) {
  try {
    state.replay = dd.Replay.from_npz(new Uint8Array(bytes));
  } catch (e) {
    status(`could not load ${name}: ${e.message}`);
    return;
  }
  state.mode = "replay";
  state.frame = 0;
  state.playing = true;
  $("play").textContent = "Pause";
  $("timeline").max = String(state.replay.frame_count() - 1);
  status(`replaying ${name} (${state.replay.task()}, ${state.replay.frame_count()} frames)`);
}

async function main() {
  await init();
  const renderer = new Renderer($("view"));
  // Plain drag orbits the camera; in live mode Ctrl+drag moves the hand and right-drag turns it.
  renderer.attachOrbit($("view"), () => !(state.mode === "live" && (mouse.left || mouse.right)));
  const view0 = $("view");
  view0.addEventListener("contextmenu", (e) => e.preventDefault());
  view0.addEventListener("pointerdown", (e) => {
    if (state.mode !== "live") return;
    if (e.button === 2) mouse.right = true;
    else if (e.ctrlKey) mouse.left = true;
  });
  window.addEventListener("pointerup", () => { mouse.left = mouse.right = false; });
  view0.addEventListener("pointermove", (e) => {
    if (mouse.left || mouse.right) { mouse.dx += e.movementX; mouse.dy += e.movementY; }
  });
  for (const t of dd.task_names()) {
    const o = document.createElement("option");
    o.value = o.textContent = t;
    $("task").appendChild(o);
  }
  $("play").onclick = () => {
    state.playing = !state.playing;
    $("play").textContent = state.playing ? "Pause" : "Play";
  };
  $("timeline").oninput = (e) => {
    if (!state.replay) return;
    state.frame = Number(e.target.value);
    state.replay.set_frame(state.frame);
  };
  $("example").onclick = async () => {
    const r = await fetch("examples/example.npz");
    loadReplay(await r.arrayBuffer(), "examples/example.npz");
  };
  $("file").onchange = async (e) => {
    const f = e.target.files[0];
    if (f) loadReplay(await f.arrayBuffer(), f.name);
  };
  const view = $("view");
  view.addEventListener("dragover", (e) => e.preventDefault());
  view.addEventListener("drop", async (e) => {
    e.preventDefault();
    const f = e.dataTransfer.files[0];
    if (f) loadReplay(await f.arrayBuffer(), f.name);
  });
  const goLive = () => {
    try {
      const reduced = $("size").value === "reduced" ? 2000 : 0;
      state.live = new dd.LiveScene($("task").value, 0, reduced);
      // The goal: the final shape of the loaded trajectory when it is of the same task.
      if (state.replay && state.replay.task() === $("task").value) {
        state.live.set_goal(new Float32Array(state.replay.final_positions()));
      }
    } catch (e) {
      status(`could not start ${$("task").value}: ${e.message}`);
      return;
    }
    state.mode = "live";
    state.lastScoreStep = -1;
    status(`live: ${$("task").value} — teleoperate with the keyboard or a gamepad`);
    view.focus();
  };
  $("live").onclick = goLive;
  $("reset").onclick = goLive;
  $("record").onclick = () => {
    if (!state.live) goLive();
    state.recording = !state.recording;
    state.live.set_recording(state.recording);
    state.stepTimes = [];
    $("record").textContent = state.recording ? "Stop recording" : "Record";
  };
  $("download").onclick = () => {
    const bytes = state.live.recording_npz();
    if (!bytes.length) return;
    const url = URL.createObjectURL(new Blob([bytes], { type: "application/octet-stream" }));
    const a = document.createElement("a");
    a.href = url;
    a.download = `teleop-${$("task").value}-seed${state.live.seed()}.npz`;
    a.click();
    URL.revokeObjectURL(url);
  };
  window.addEventListener("keydown", (e) => {
    if (state.mode === "live" && e.code === "Space") e.preventDefault();
    state.keys.add(e.code);
  });
  window.addEventListener("keyup", (e) => state.keys.delete(e.code));
  status(`dexdeform-web ${dd.version()} ready`);
  requestAnimationFrame(() => tick(renderer));
}

main().catch((e) => status(`error: ${e.message}`));
