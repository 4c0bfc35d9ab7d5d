// HTTP client for docs/API.md: JSON in and out, the instructor token from sessionStorage.

const TOKEN_KEY = "sinusim.instructorToken";

/** An HTTP error with the status and FastAPI's `detail`. */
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
  const response = await fetch(path, {
    method,
    headers,
    body: body === undefined ? undefined : JSON.stringify(body),
  });
  const data = response.status === 204 ? null : await response.json().catch(() => null);
  if (!response.ok) throw new ApiError(response.status, data?.detail ?? response.statusText);
  return data;
}

/** A one-line message for an error from `api`. */
export function errorText(error) {
  if (!(error instanceof ApiError)) return String(error.message ?? error);
  if (Array.isArray(error.detail)) return error.detail.map((d) => `${(d.loc ?? []).join(".")}: ${d.msg}`).join("; ");
  return `${error.status}: ${error.message}`;
}

/** The query string of the non-empty entries of `params`. */
export function query(params) {
  const q = new URLSearchParams(Object.entries(params).filter(([, v]) => v !== "" && v != null));
  return q.toString() ? `?${q}` : "";
}
