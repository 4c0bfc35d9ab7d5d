// HTTP client for docs/API.md (shared).
//
//   api(path, { method, body, auth, authToken })   JSON in and out; throws ApiError
//   ApiError { status, detail }                    status 0: the server could not be reached
//   errorText(error)                               one line for people
//   query(params)                                  "?a=1&b=2" of the non-empty entries
//   token.get() / set(v) / clear()                 the instructor token (sessionStorage)
//
// A request that cannot reach the server puts the page offline (connection.js), so every
// control that needs the server is disabled at once, not after the next failed click.

import { setOffline } from "./connection.js";

const TOKEN_KEY = "sinusim.instructorToken";

/** An HTTP error with the status and FastAPI's `detail` (status 0: no connection). */
export class ApiError extends Error {
  constructor(status, detail) {
    super(typeof detail === "string" ? detail : `HTTP ${status}`);
    this.status = status;
    this.detail = detail;
  }
}

export const token = {
  get: () => sessionStorage.getItem(TOKEN_KEY),
  set: (value) => sessionStorage.setItem(TOKEN_KEY, value),
  clear: () => sessionStorage.removeItem(TOKEN_KEY),
};

/** Fetch `path`; `body` is sent as JSON; returns the parsed JSON (null for 204). */
export async function api(path, { method = "GET", body, auth = false, authToken } = {}) {
  const headers = {};
  if (body !== undefined) headers["Content-Type"] = "application/json";
  const bearer = authToken ?? (auth ? token.get() : null);
  if (bearer) headers.Authorization = `Bearer ${bearer}`;
  let response;
  try {
    response = await fetch(path, { method, headers, body: body === undefined ? undefined : JSON.stringify(body) });
  } catch {
    setOffline("the rig server does not answer");
    throw new ApiError(0, "No connection to the rig server; the page reconnects by itself.");
  }
  const data = response.status === 204 ? null : await response.json().catch(() => null);
  if (!response.ok) throw new ApiError(response.status, data?.detail ?? response.statusText);
  return data;
}

const HTTP_TEXT = {
  400: "The request was not accepted", 401: "Sign in again: the instructor token was not accepted",
  403: "Not allowed", 404: "Not found (it may have been deleted)", 405: "That action is not possible",
  409: "Not possible now", 413: "Too large", 422: "Some values are not valid", 429: "Too many requests; try again in a moment",
};

function sentence(text) {
  const s = String(text ?? "").trim();
  return s ? s[0].toUpperCase() + s.slice(1) : s;
}

/** Pydantic's rule text in people's words, a bound converted to the unit shown: value_shown = value_stored * factor.
 *   "Input should be less than or equal to 10000" (factor 0.0098, "N/mm") -> "must be at most 98.07 N/mm" */
export function humanMsg(msg, { factor = 1, unit = "" } = {}) {
  const text = String(msg ?? "").replace(/^Value error,\s*/, "").replace(/^Assertion failed,\s*/, "");
  const u = unit && unit !== "-" ? ` ${unit}` : "";
  const bound = (n) => `${Number((Number(n) * factor).toPrecision(4))}${u}`;
  const rules = [
    [/^Input should be less than or equal to (\S+)$/, (m) => `must be at most ${bound(m[1])}`],
    [/^Input should be greater than or equal to (\S+)$/, (m) => `must be at least ${bound(m[1])}`],
    [/^Input should be less than (\S+)$/, (m) => `must be below ${bound(m[1])}`],
    [/^Input should be greater than (\S+)$/, (m) => `must be above ${bound(m[1])}`],
    [/^Field required$/, () => "required"],
    [/^Input should be a finite number$/, () => "must be a finite number"],
    [/^Input should be a valid (number|integer).*$/, (m) => (m[1] === "integer" ? "must be a whole number" : "must be a number")],
    [/^String should have at least (\d+) characters?$/, (m) => (m[1] === "1" ? "required" : `needs at least ${m[1]} characters`)],
    [/^String should have at most (\d+) characters?$/, (m) => `at most ${m[1]} characters`],
    [/^String should match pattern .*$/, () => "uses characters that are not allowed"],
    [/^Input should be (.*)$/, (m) => `must be ${m[1]}`],
  ];
  for (const [re, fn] of rules) {
    const m = text.match(re);
    if (m) return fn(m);
  }
  return text;
}

/** A 422 `loc` as a field name for people: the last named part, "_" as spaces, or `labels[name]`. */
function locLabel(loc, labels) {
  const parts = (loc ?? []).map(String).filter((p) => p !== "body" && p !== "query" && p !== "path");
  const key = parts.join(".");
  if (labels[key]) return labels[key];
  const last = parts.filter((p) => !/^\d+$/.test(p)).at(-1);
  return last ? labels[last] ?? sentence(last.replace(/_/g, " ")) : "";
}

/** A one-line message for an error from `api`, for people: labels maps API field names to their labels. */
export function errorText(error, labels = {}) {
  if (!(error instanceof ApiError)) return String(error.message ?? error);
  if (error.status === 0) return error.message;
  if (Array.isArray(error.detail)) {
    return error.detail.map((d) => {
      const name = locLabel(d.loc, labels);
      const msg = humanMsg(d.msg);
      return name ? `${name}: ${msg}` : sentence(msg);
    }).join("; ") + ".";
  }
  const detail = typeof error.detail === "string" && error.detail && error.detail !== error.message ? error.detail : error.message;
  const generic = HTTP_TEXT[error.status] ?? (error.status >= 500 ? "The rig server had an error" : `The request failed (HTTP ${error.status})`);
  // The server's own sentence when it wrote one; its status word alone ("Method Not Allowed") says nothing.
  const own = detail && !/^HTTP \d+$/.test(detail) && detail.toLowerCase() !== String(STATUS_WORDS[error.status] ?? "").toLowerCase();
  return own ? `${sentence(detail)}${/[.!?]$/.test(detail) ? "" : "."}` : `${generic}.`;
}

const STATUS_WORDS = { 400: "Bad Request", 401: "Unauthorized", 403: "Forbidden", 404: "Not Found", 405: "Method Not Allowed",
  409: "Conflict", 422: "Unprocessable Entity", 500: "Internal Server Error", 502: "Bad Gateway", 503: "Service Unavailable" };

/** The query string of the non-empty entries of `params`. */
export function query(params) {
  const q = new URLSearchParams(Object.entries(params).filter(([, v]) => v !== "" && v != null));
  return q.toString() ? `?${q}` : "";
}
