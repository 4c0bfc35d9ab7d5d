// WS /ws/telemetry (shared): one socket, a rolling window, any number of subscribers.
//
//   onFrame(fn)            fn(frame) for every frame (docs/API.md "Telemetry")
//   onWindow(fn)           fn(win) at most MAX_FPS times a second while frames arrive;
//                          win.view(s): column arrays t, force, u, tissue, ref, pos (mm), phase of
//                          the last s seconds, with trialId, fractureT, fracturePos;
//                          win.trialId: the running trial (or null); win.ended: the last trial that
//                          ended, whole (same shape as a view), or null
//   onTelemetryStatus(fn)  fn("connected" | "reconnecting", framesPerSecond), the frames of the last whole
//                          second since the socket opened (null until one has passed)
//   startTelemetry()       connect (reconnects by itself)
//
// The x of the window is the trial's time while a trial runs, else the server's clock; a new
// trial or a clock that went back starts a new window. A running trial is kept whole (up to
// MAX_TRIAL_S), so that once it ends the page can show the whole trial, not the idle seconds since.

export const WINDOW_S = 10;
const MAX_TRIAL_S = 300;
const MAX_FPS = 30;
const RETRY_MIN_MS = 250;
const RETRY_MAX_MS = 2000;
const COLUMNS = ["t", "force", "u", "tissue", "ref", "pos", "phase"];

/** Column buffers of the last WINDOW_S seconds of frames. */
class RollingWindow {
  constructor() {
    this.clear();
    this.ended = null;
  }

  clear() {
    for (const key of COLUMNS) this[key] = [];
    this.trialId = undefined;
    this.fractureT = null; // trial time of the fracture [s] (frame.fracture_t), for the plots' marker
    this.fracturePos = null; // where it broke [mm]
  }

  push(frame) {
    const t = frame.trial_t ?? frame.t;
    const last = this.t[this.t.length - 1];
    if (frame.trial_id !== this.trialId || (last !== undefined && t < last)) {
      if (this.trialId != null && this.t.length) this.ended = this.view(Infinity);
      this.clear();
      this.trialId = frame.trial_id;
    }
    const mm = (m) => (m == null ? null : m * 1000);
    this.t.push(t);
    this.force.push(frame.force_n);
    this.u.push(frame.u_n);
    this.tissue.push(frame.tissue_force_n ?? null);
    this.ref.push(mm(frame.reference_m));
    this.pos.push(mm(frame.position_m));
    this.phase.push(frame.fracture ? "fractured" : frame.phase);
    if (frame.fracture_t != null && this.fractureT == null) {
      this.fractureT = frame.fracture_t;
      this.fracturePos = mm(frame.orbit_m);
    }
  }

  /** Index of the first frame of the last `seconds` (t only grows within a window: a binary search, since a
   * running trial keeps up to MAX_TRIAL_S of frames and the live view asks for its last WINDOW_S every draw). */
  since(seconds) {
    const cutoff = this.t[this.t.length - 1] - seconds;
    let lo = 0;
    let hi = this.t.length;
    while (lo < hi) {
      const mid = (lo + hi) >> 1;
      if (this.t[mid] < cutoff) lo = mid + 1;
      else hi = mid;
    }
    return lo;
  }

  trim() {
    const n = this.since(this.trialId == null ? WINDOW_S : MAX_TRIAL_S);
    if (n) for (const key of COLUMNS) this[key].splice(0, n);
  }

  /** The last `seconds` as a view of its own (copies, so later frames do not change it). */
  view(seconds) {
    const n = this.since(seconds);
    const out = { trialId: this.trialId, fractureT: this.fractureT, fracturePos: this.fracturePos };
    for (const key of COLUMNS) out[key] = this[key].slice(n);
    return out;
  }
}

const frameFns = [];
const windowFns = [];
const statusFns = [];

export const onFrame = (fn) => frameFns.push(fn);
export const onWindow = (fn) => windowFns.push(fn);
export const onTelemetryStatus = (fn) => statusFns.push(fn);

export function startTelemetry() {
  const win = new RollingWindow();
  let dirty = false;
  let lastDraw = 0;
  let frames = 0;
  let counted = false; // a whole second has been counted since the socket opened
  let connected = false;
  let retryMs = RETRY_MIN_MS;

  const status = (text) => {
    for (const fn of statusFns) fn(text, counted ? frames : null);
  };
  setInterval(() => {
    if (connected) {
      status("connected");
      counted = true;
    }
    frames = 0;
  }, 1000);

  const tick = (now) => {
    if (dirty && now - lastDraw >= 1000 / MAX_FPS - 1) {
      win.trim();
      for (const fn of windowFns) fn(win);
      dirty = false;
      lastDraw = now;
    }
    requestAnimationFrame(tick);
  };
  requestAnimationFrame(tick);

  const connect = () => {
    const scheme = location.protocol === "https:" ? "wss" : "ws";
    const ws = new WebSocket(`${scheme}://${location.host}/ws/telemetry`);
    ws.onopen = () => {
      connected = true;
      counted = false;
      retryMs = RETRY_MIN_MS;
      status("connected");
    };
    ws.onmessage = (event) => {
      const msg = JSON.parse(event.data);
      if (msg.type !== "frame") return;
      frames += 1;
      win.push(msg);
      for (const fn of frameFns) fn(msg);
      dirty = true;
    };
    ws.onclose = () => {
      connected = false;
      status("reconnecting");
      setTimeout(connect, retryMs);
      retryMs = Math.min(retryMs * 2, RETRY_MAX_MS);
    };
  };
  connect();
}
