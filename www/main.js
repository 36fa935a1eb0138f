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

// Action for the live hand from keyboard and gamepad, through the core's teleoperation mapping.
function teleopInput() {
  const k = (c) => (state.keys.has(c) ? 1 : 0);
  const axes = new Float32Array([
    k("KeyD") - k("KeyA"), k("KeyR") - k("KeyF"), k("KeyW") - k("KeyS"), 0, k("KeyE") - k("KeyQ"), 0,
  ]);
  const syn = new Float32Array([k("Digit1") - k("Digit2"), k("Digit3"), k("Digit4"), k("Digit5")]);
  for (const pad of navigator.getGamepads ? navigator.getGamepads() : []) {
    if (!pad) continue;
    const dz = (v) => (Math.abs(v) > 0.15 ? v : 0);
    axes[0] += dz(pad.axes[0] ?? 0); axes[2] -= dz(pad.axes[1] ?? 0);
    axes[1] -= dz(pad.axes[3] ?? 0); axes[4] += dz(pad.axes[2] ?? 0);
    syn[0] += (pad.buttons[7]?.value ?? 0) - (pad.buttons[6]?.value ?? 0);
    syn[1] += pad.buttons[0]?.value ?? 0; syn[2] += pad.buttons[1]?.value ?? 0; syn[3] += pad.buttons[2]?.value ?? 0;
  }
  return [axes, syn];
}

function tick(renderer) {
  if (state.mode === "replay" && state.replay && state.playing) {
    state.frame = (state.frame + 1) % state.replay.frame_count();
    state.replay.set_frame(state.frame);
    state.stepTimes.push(performance.now());
  } else if (state.mode === "live" && state.live && state.live.step_index() < state.live.horizon()) {
    const [axes, syn] = teleopInput();
    const action = state.live.teleop_action(axes, syn);
    state.live.step(action);
    if (state.recording) $("download").disabled = false;
    state.stepTimes.push(performance.now());
    if (state.live.step_index() - state.lastScoreStep >= 10) {
      state.lastScoreStep = state.live.step_index();
      $("score").textContent = state.live.score().toFixed(4);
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
  renderer.attachOrbit($("view"));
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
      state.live = new dd.LiveScene($("task").value, 0);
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
    $("record").textContent = state.recording ? "Stop recording" : "Record";
  };
  $("download").onclick = () => {
    const bytes = state.live.recording_npz();
    const url = URL.createObjectURL(new Blob([bytes], { type: "application/octet-stream" }));
    const a = document.createElement("a");
    a.href = url;
    a.download = `teleop-${$("task").value}-${Date.now()}.npz`;
    a.click();
    URL.revokeObjectURL(url);
  };
  window.addEventListener("keydown", (e) => state.keys.add(e.code));
  window.addEventListener("keyup", (e) => state.keys.delete(e.code));
  status(`dexdeform-web ${dd.version()} ready`);
  requestAnimationFrame(() => tick(renderer));
}

main().catch((e) => status(`error: ${e.message}`));
