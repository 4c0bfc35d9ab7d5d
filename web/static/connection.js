// The page's connection to the rig server (shared).
//
//   connection.online                 true while the state socket is up (state.js drives it)
//   connection.bootId                 the server's boot id last seen (changes when it restarts)
//   onConnection(fn)                  fn(online, { restarted, reason }) on every change
//   setOnline(bootId), setOffline(reason)   called by state.js (and by api.js on a failed fetch)
//
// While offline every element marked `data-needs-server` is disabled (a <fieldset> disables
// its inputs) and the banner #offline-banner says so. Render code that enables its own
// controls should also check `connection.online`. Going online again re-enables them and
// clears the messages marked `data-stale-error` (errors that belonged to the lost connection).

import { $, $$ } from "./ui.js";

export const connection = { online: false, bootId: null, everOnline: false };
const listeners = [];

export function onConnection(fn) {
  listeners.push(fn);
}

function emit(info) {
  for (const fn of listeners) fn(connection.online, info);
}

function markControls(offline) {
  for (const node of $$("[data-needs-server]")) {
    if (offline) {
      if (!node.disabled) node.dataset.offlineDisabled = "1";
      node.disabled = true;
    } else if (node.dataset.offlineDisabled) {
      delete node.dataset.offlineDisabled;
      node.disabled = false;
    }
  }
}

export function setOnline(bootId) {
  const restarted = connection.bootId !== null && bootId !== connection.bootId;
  const wasOnline = connection.online;
  connection.bootId = bootId;
  if (wasOnline && !restarted) return;
  const reconnected = connection.everOnline;
  connection.online = true;
  connection.everOnline = true;
  document.body.dataset.connection = "online";
  $("#offline-banner").hidden = true;
  markControls(false);
  for (const node of $$("[data-stale-error]")) node.textContent = "";
  emit({ restarted, reconnected });
}

export function setOffline(reason = "the rig server does not answer") {
  if (!connection.online && document.body.dataset.connection === "offline") return;
  connection.online = false;
  document.body.dataset.connection = "offline";
  const banner = $("#offline-banner");
  $("#offline-reason").textContent = reason ? reason[0].toUpperCase() + reason.slice(1) : "";
  banner.hidden = false;
  markControls(true);
  emit({ reason });
}
