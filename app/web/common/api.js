// The REST client both pages use: the same routes a native app calls (docs/api.md).
// Every failure becomes an ApiError carrying the service's own words ({"error", "detail"}),
// never a stack trace; a 503 or 429 with Retry-After is retried after that wait, and the
// page is told (onWait) so it can say so.

export class ApiError extends Error {
  constructor(status, code, detail, body) {
    super(detail || code || `HTTP ${status}`);
    this.name = 'ApiError';
    this.status = status; // 0 when the server could not be reached
    this.code = code; // the service's "error" field, e.g. "not_found", "invalid_request"
    this.detail = detail; // the service's sentence, to show and speak as it is
    this.body = body;
  }
}

const MAX_RETRIES = 3;
const MAX_WAIT_S = 30;

function sleep(ms) {
  return new Promise((resolve) => setTimeout(resolve, ms));
}

async function readBody(response) {
  const text = await response.text();
  if (!text) return null;
  try {
    return JSON.parse(text);
  } catch (e) {
    return { error: 'http_error', detail: text.slice(0, 300) };
  }
}

// fetch + JSON. options: {method, json, form (FormData), token, onWait(seconds, attempt),
// onProgress(fraction) (uploads: uses XMLHttpRequest), signal}.
export async function request(path, options = {}) {
  for (let attempt = 0; ; attempt += 1) {
    const { status, headers, body } = await send(path, options);
    if (status >= 200 && status < 300) return body;
    const retryAfter = Number(headers.get('Retry-After'));
    if ((status === 503 || status === 429) && Number.isFinite(retryAfter) && attempt < MAX_RETRIES) {
      const wait = Math.min(Math.max(retryAfter, 1), MAX_WAIT_S);
      if (options.onWait) options.onWait(wait, attempt + 1);
      await sleep(wait * 1000);
      continue;
    }
    throw new ApiError(status, body && body.error, body && body.detail, body);
  }
}

function headersOf(options) {
  const headers = {};
  if (options.token) headers.Authorization = `Bearer ${options.token}`;
  if (options.json !== undefined) headers['Content-Type'] = 'application/json';
  return headers;
}

async function send(path, options) {
  const method = options.method || (options.json !== undefined || options.form ? 'POST' : 'GET');
  const payload = options.json !== undefined ? JSON.stringify(options.json) : options.form;
  if (options.onProgress && payload) return sendWithProgress(path, method, payload, options);
  let response;
  try {
    response = await fetch(path, { method, headers: headersOf(options), body: payload, signal: options.signal });
  } catch (e) {
    throw new ApiError(0, 'unreachable', 'The Wayfinder server cannot be reached. Check the connection and try again.');
  }
  return { status: response.status, headers: response.headers, body: await readBody(response) };
}

function sendWithProgress(path, method, payload, options) {
  return new Promise((resolve, reject) => {
    const xhr = new XMLHttpRequest();
    xhr.open(method, path);
    for (const [name, value] of Object.entries(headersOf(options))) xhr.setRequestHeader(name, value);
    xhr.upload.onprogress = (event) => {
      if (event.lengthComputable) options.onProgress(event.loaded / event.total);
    };
    xhr.onload = () => {
      let body = null;
      try {
        body = xhr.responseText ? JSON.parse(xhr.responseText) : null;
      } catch (e) {
        body = { error: 'http_error', detail: xhr.responseText.slice(0, 300) };
      }
      const headers = new Headers();
      const retryAfter = xhr.getResponseHeader('Retry-After');
      if (retryAfter !== null) headers.set('Retry-After', retryAfter);
      resolve({ status: xhr.status, headers, body });
    };
    xhr.onerror = () =>
      reject(new ApiError(0, 'unreachable', 'The Wayfinder server cannot be reached. Check the connection and try again.'));
    xhr.send(payload);
  });
}

// The message to show or speak for any error a request raised.
export function describeError(error) {
  if (error instanceof ApiError) return error.detail || `The server answered ${error.status}.`;
  return 'Something went wrong in this page. Reload it and try again.';
}
