// WS /ws/telemetry: a rolling window of frames, redrawn at most once per animation frame.

const WINDOW_S = 10;
const MAX_FPS = 30;
const RECONNECT_MS = 1000;

/** Column buffers of the last WINDOW_S seconds of frames. */
class RollingWindow {
  constructor() {
    this.clear();
  }

  clear() {
    this.t = [];
    this.force = [];
    this.u = [];
    this.ref = [];
    this.pos = [];
    this.felt = [];
    this.trialId = undefined;
    this.fractureT = null; // trial time of the fracture [s], from the frames' fracture_t
    this.fracturePos = null; // tool position at the fracture [mm]
  }

  /** Append a frame (x: trial time when in a trial); a new trial or a clock that went back starts a new window. */
  push(frame) {
    const t = frame.trial_t ?? frame.t;
    const last = this.t[this.t.length - 1];
    if (frame.trial_id !== this.trialId || (last !== undefined && t < last)) {
      this.clear();
      this.trialId = frame.trial_id;
    }
    this.t.push(t);
    this.force.push(frame.force_n);
    this.u.push(frame.u_n);
    this.ref.push(frame.reference_m == null ? null : frame.reference_m * 1000);
    this.pos.push(frame.position_m == null ? null : frame.position_m * 1000);
    this.felt.push(frame.tissue_force_n);
    if (frame.fracture_t != null && this.fractureT == null) {
      this.fractureT = frame.fracture_t;
      this.fracturePos = frame.orbit_m == null ? null : frame.orbit_m * 1000;
    }
  }

  /** Drop the frames older than WINDOW_S before the newest. */
  trim() {
    const cutoff = this.t[this.t.length - 1] - WINDOW_S;
    let n = 0;
    while (n < this.t.length && this.t[n] < cutoff) n += 1;
    if (n) for (const key of ["t", "force", "u", "ref", "pos", "felt"]) this[key].splice(0, n);
  }
}

/**
 * Connect to the telemetry socket; `onFrame(frame)` for every frame,
 * `draw(window)` at most MAX_FPS times a second while frames arrive,
 * `onStatus(text)` on connection changes. Reconnects on close.
 */
export function startTelemetry({ onFrame, draw, onStatus }) {
  const win = new RollingWindow();
  let dirty = false;
  let lastDraw = 0;

  const tick = (now) => {
    if (dirty && now - lastDraw >= 1000 / MAX_FPS - 1) {
      win.trim();
      draw(win);
      dirty = false;
      lastDraw = now;
    }
    requestAnimationFrame(tick);
  };
  requestAnimationFrame(tick);

  const connect = () => {
    const scheme = location.protocol === "https:" ? "wss" : "ws";
    const ws = new WebSocket(`${scheme}://${location.host}/ws/telemetry`);
    ws.onopen = () => onStatus("connected");
    ws.onmessage = (event) => {
      const msg = JSON.parse(event.data);
      if (msg.type !== "frame") return;
      win.push(msg);
      onFrame(msg);
      dirty = true;
    };
    ws.onclose = () => {
      onStatus("reconnecting");
      setTimeout(connect, RECONNECT_MS);
    };
  };
  connect();
}
