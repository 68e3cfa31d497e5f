// The draw server's JSON API (README, "Drawing patterns"), with the page's token.

export const token = new URLSearchParams(location.search).get("token") || "";

export class ApiError extends Error {}

export async function api(method, path, body) {
  const options = { method, headers: { Authorization: `Bearer ${token}` } };
  if (body !== undefined) {
    options.headers["Content-Type"] = "application/json";
    options.body = JSON.stringify(body);
  }
  const response = await fetch(path, options);
  const data = await response.json().catch(() => ({}));
  if (!response.ok) throw new ApiError(data.error || `${method} ${path}: HTTP ${response.status}`);
  return data;
}

export function imageUrl(name, version, quality) {
  const q = new URLSearchParams({ token, v: String(version ?? 0) });
  if (quality) q.set("quality", quality);
  return `/api/images/${name}.png?${q}`;
}

export function loadImage(url) {
  return new Promise((resolve, reject) => {
    const img = new Image();
    img.onload = () => resolve(img);
    img.onerror = () => reject(new ApiError(`cannot load ${url.split("?")[0]}`));
    img.src = url;
  });
}

export function events(handlers) {
  const source = new EventSource(`/api/events?token=${encodeURIComponent(token)}`);
  for (const [name, fn] of Object.entries(handlers)) {
    source.addEventListener(name, (e) => fn(JSON.parse(e.data)));
  }
  return source;
}
