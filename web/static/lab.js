// The lab card: every station of the store (GET /api/stations), online by heartbeat, with its trainee,
// its trial's state and a link to its dashboard. Self-contained: initLab(card) renders into `card`
// and polls while the card is visible.

import { api, errorText } from "./api.js";

const POLL_MS = 3000;

function cell(row, text, className) {
  const td = row.insertCell();
  td.textContent = text;
  if (className) td.className = className;
  return td;
}

function render(card, data) {
  const body = card.querySelector("tbody");
  body.replaceChildren();
  for (const s of data.items) {
    const row = body.insertRow();
    row.dataset.station = s.name;
    const name = cell(row, s.name + (s.this ? " (this station)" : ""));
    name.title = s.host;
    const state = row.insertCell();
    const chip = document.createElement("span");
    chip.className = `chip${s.online ? " ok" : ""}`;
    chip.textContent = s.online ? "online" : "offline";
    chip.title = `heartbeat ${Math.round(s.heartbeat_age_s)} s ago`;
    state.append(chip);
    cell(row, s.trial?.subject || "–");
    cell(row, s.trial ? `${s.trial.state} (#${s.trial.id})` : "–");
    const link = row.insertCell();
    if (s.url && !s.this) {
      const a = document.createElement("a");
      a.href = s.url;
      a.target = "_blank";
      a.rel = "noopener";
      a.textContent = "dashboard";
      link.append(a);
    } else {
      link.textContent = s.this ? "here" : "–";
    }
  }
  const online = data.items.filter((s) => s.online).length;
  card.querySelector(".lab-msg").textContent = `${online} of ${data.items.length} stations online`;
}

/** Render the lab card into `card` (an <article> with a table and a .lab-msg) and keep it current. */
export function initLab(card) {
  if (!card) return;
  let timer = null;
  const refresh = async () => {
    try {
      render(card, await api("/api/stations"));
    } catch (error) {
      card.querySelector(".lab-msg").textContent = `stations: ${errorText(error)}`;
    }
  };
  const visible = () => card.offsetParent !== null && !document.hidden;
  const tick = () => {
    if (visible()) refresh();
  };
  refresh();
  timer = setInterval(tick, POLL_MS);
  document.addEventListener("visibilitychange", tick);
  return () => clearInterval(timer);
}
