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

/** A one-line message for an error from `api`. */
export function errorText(error) {
  if (!(error instanceof ApiError)) return String(error.message ?? error);
  if (error.status === 0) return error.message;
  if (Array.isArray(error.detail)) return error.detail.map((d) => `${(d.loc ?? []).join(".")}: ${d.msg}`).join("; ");
  return `${error.status}: ${error.message}`;
}

/** The query string of the non-empty entries of `params`. */
export function query(params) {
  const q = new URLSearchParams(Object.entries(params).filter(([, v]) => v !== "" && v != null));
  return q.toString() ? `?${q}` : "";
}
