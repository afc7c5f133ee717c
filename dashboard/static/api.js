// JSON and image requests to the service (shapes in docs/api.md), with the optional API key.
//
// The page itself opens without the key (a browser cannot add a header to a typed URL); every
// data request sends it as X-API-Key. The key is kept in sessionStorage: it lasts while the
// tab is open and is gone when it closes, instead of staying on the disk of a shared
// control-room PC as localStorage would keep it.

const KEY_STORAGE = "mmrnet.apiKey";
localStorage.removeItem(KEY_STORAGE); // where earlier versions of the dashboard kept it

export class AuthRequired extends Error {}

export class HttpError extends Error {
  constructor(status, body) {
    super(body?.error?.message || `HTTP ${status}`);
    this.status = status;
    this.code = body?.error?.code;
  }
}

export function setApiKey(key) {
  if (key) sessionStorage.setItem(KEY_STORAGE, key);
  else sessionStorage.removeItem(KEY_STORAGE);
}

export function hasApiKey() {
  return Boolean(sessionStorage.getItem(KEY_STORAGE));
}

function headers() {
  const key = sessionStorage.getItem(KEY_STORAGE);
  return key ? { "X-API-Key": key } : {};
}

async function request(path) {
  const response = await fetch(path, { headers: headers(), cache: "no-store" });
  if (response.status === 401) throw new AuthRequired();
  if (!response.ok) {
    let body = null;
    try { body = await response.json(); } catch { /* not JSON */ }
    throw new HttpError(response.status, body);
  }
  return response;
}

export async function getJson(path) {
  return (await request(path)).json();
}

export const api = {
  model: () => getJson("/v1/model"),
  requests: (limit) => getJson(`/v1/requests?limit=${encodeURIComponent(limit)}`),
  request: (id) => getJson(`/v1/requests/${encodeURIComponent(id)}`),
  /**
   * The overlay PNG as an object URL (fetched, so the API key header can be sent); view
   * "verdict" (default) or "passes" (the per-pass debug view).
   */
  overlayUrl: async (id, view = "verdict") => {
    const query = view === "verdict" ? "" : `?view=${encodeURIComponent(view)}`;
    const path = `/v1/requests/${encodeURIComponent(id)}/overlay.png${query}`;
    const blob = await (await request(path)).blob();
    return URL.createObjectURL(blob);
  },
};
