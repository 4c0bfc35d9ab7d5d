// The server's state, mirrored (shared). The page shows what the server says, never its own guess.
//
//   serverState.current               the last StatePublic (docs/API.md "State"), or null
//   onState(fn)                       fn(state, previous) on every state message (previous null after a reconnect)
//   startState()                      open WS /ws/state; reconnects with a short backoff
//
// The socket sends the state at once and again on every change, so a reload, a second tab
// and a restarted server all converge on the same document. Its connection is the page's
// connection (connection.js): closed means offline.

import { setOffline, setOnline } from "./connection.js";

const RETRY_MIN_MS = 250;
const RETRY_MAX_MS = 2000;

export const serverState = { current: null };
const listeners = [];

export function onState(fn) {
  listeners.push(fn);
  if (serverState.current) fn(serverState.current, null);
}

export function startState() {
  let retryMs = RETRY_MIN_MS;
  let fresh = true; // the next message is the first of a connection
  const connect = () => {
    const scheme = location.protocol === "https:" ? "wss" : "ws";
    const ws = new WebSocket(`${scheme}://${location.host}/ws/state`);
    ws.onmessage = (event) => {
      const state = JSON.parse(event.data);
      if (state.type !== "state") return;
      retryMs = RETRY_MIN_MS;
      const previous = fresh ? null : serverState.current;
      fresh = false;
      serverState.current = state;
      setOnline(state.boot_id); // re-enables the controls in the same task as the render below
      for (const fn of listeners) fn(state, previous);
    };
    ws.onclose = () => {
      fresh = true;
      setOffline("the connection to the rig server was lost");
      setTimeout(connect, retryMs);
      retryMs = Math.min(retryMs * 2, RETRY_MAX_MS);
    };
  };
  connect();
}
